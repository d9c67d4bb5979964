"""Warps from the unit square and local shading frames. Shapes: ``*`` is any batch shape."""
from __future__ import annotations

import torch

from ..vecmath import to_local  # noqa: F401  (re-exported: the frame transforms live together here)

__all__ = [
    "coordinate_system", "to_local", "to_world", "square_to_uniform_triangle", "stratified_triangle_points",
    "uniform_triangle_to_square", "square_to_uniform_sphere", "uniform_sphere_pdf", "square_to_uniform_disk_concentric",
]


def coordinate_system(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Orthonormal tangents (s, t) for unit normals ``n`` (*, 3).

    Branchless construction of Duff et al. 2017, "Building an Orthonormal Basis, Revisited" (JCGT 6(1)),
    listing 3; the sign is taken with ``copysign`` so that n.z = -0 is handled.
    """
    sign = torch.copysign(torch.ones_like(n[..., 2]), n[..., 2])
    a = -1.0 / (sign + n[..., 2])
    b = n[..., 0] * n[..., 1] * a
    s = torch.stack([1.0 + sign * n[..., 0] * n[..., 0] * a, sign * b, -sign * n[..., 0]], dim=-1)
    t = torch.stack([b, sign + n[..., 1] * n[..., 1] * a, -n[..., 1]], dim=-1)
    return s, t


def to_world(v: torch.Tensor, s: torch.Tensor, t: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Frame coordinates (*, 3) -> world vector (*, 3)."""
    return v[..., 0:1] * s + v[..., 1:2] * t + v[..., 2:3] * n


def square_to_uniform_triangle(u: torch.Tensor) -> torch.Tensor:
    """Uniform barycentrics (b1, b2) (*, 2) on a triangle from ``u`` (*, 2); density 1/area.

    Square-root parameterisation (Shirley & Chiu): b1 = 1 - sqrt(u0), b2 = u1 sqrt(u0).
    """
    su = torch.sqrt(u[..., 0])
    return torch.stack([1.0 - su, u[..., 1] * su], dim=-1)


def stratified_triangle_points(n: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """(n^2, 2) barycentrics (b1, b2) of the cell centres of an n x n grid on the unit square mapped by
    :func:`square_to_uniform_triangle`: a uniform, stratified set of points on any triangle."""
    c = (torch.arange(n, dtype=dtype, device=device) + 0.5) / n
    return square_to_uniform_triangle(torch.stack(torch.meshgrid(c, c, indexing="ij"), -1).reshape(-1, 2))


def uniform_triangle_to_square(b: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`square_to_uniform_triangle`."""
    su = 1.0 - b[..., 0]
    u0 = su * su
    u1 = torch.where(su > 0, b[..., 1] / su.clamp_min(torch.finfo(b.dtype).tiny), torch.zeros_like(su))
    return torch.stack([u0, u1], dim=-1)


def square_to_uniform_sphere(u: torch.Tensor) -> torch.Tensor:
    """Uniform direction on the unit sphere (*, 3) from ``u`` (*, 2); density 1/(4 pi)."""
    z = 1.0 - 2.0 * u[..., 0]
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi = 2.0 * torch.pi * u[..., 1]
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


def uniform_sphere_pdf(d: torch.Tensor) -> torch.Tensor:
    return torch.full_like(d[..., 0], 1.0 / (4.0 * torch.pi))


def square_to_uniform_disk_concentric(u: torch.Tensor) -> torch.Tensor:
    """Point in the unit disk (*, 2) from ``u`` (*, 2), uniform (density 1/pi), by Shirley and Chiu's
    concentric map (the one Mitsuba's thin lens uses, so that the same aperture sample gives the same
    lens point): a = 2u - 1 in [-1, 1]^2; the square ring max(|a_x|, |a_y|) = r goes to the circle of
    radius r, the angle growing linearly along the ring, phi = pi/4 a_y / a_x where |a_x| >= |a_y|,
    else phi = pi/2 - pi/4 a_x / a_y.
    """
    a = 2.0 * u - 1.0
    ax, ay = a[..., 0], a[..., 1]
    steep = ax.abs() < ay.abs()            # the ring's top / bottom sides
    r = torch.where(steep, ay, ax)         # signed: its sign turns phi by pi
    other = torch.where(steep, ax, ay)
    safe_r = torch.where(r == 0, torch.ones_like(r), r)   # the centre: phi is irrelevant (r = 0)
    phi = (0.25 * torch.pi) * other / safe_r
    phi = torch.where(steep, 0.5 * torch.pi - phi, phi)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi)], dim=-1)
