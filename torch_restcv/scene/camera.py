"""Mitsuba's projective sensors: primary rays and projection back to the film (motion vectors, reprojection).

Film coordinates ``(x, y)`` are in pixels, x to the right and y down, with pixel (i, j) covering
[i, i+1) x [j, j+1). Camera space is Mitsuba's: +Z forward, +Y up, +X *left*. With s = x / width,
t = y / height the three sensor types (``Camera.type``) map the film as Mitsuba 3 does:

* ``perspective``: the ray from the camera origin through the point
  ((1 - 2s) tan_x, (1 - 2t) tan_y, 1) (:func:`tan_half_fov`), started on the plane z = near_clip;
  a ``principal_point`` offset (x, y) replaces (s, t) by (s + x, t + y) (Mitsuba's
  ``principal_point_offset_x`` / ``_y``; :func:`project_to_film` subtracts it).
* ``thinlens``: a lens of radius R at z = 0 focused at z = F (``focus_distance``). The film point
  gives the focus point q = F ((1 - 2s) tan_x, (1 - 2t) tan_y, 1); a uniform aperture sample
  (concentric disk) gives the lens point a = R (u_x, u_y, 0); the ray runs from a towards q and
  starts where it crosses z = near_clip. The lens centre (u = 0) gives the perspective ray, so
  the pixel-centre V-buffer of a thin lens is its chief rays.
* ``orthographic``: rays along +z from the near-plane point (1 - 2s, (1 - 2t) / aspect, near_clip),
  all in camera space before ``to_world`` (whose scale hence sets the view extent).
"""
from __future__ import annotations

import math

import torch

from ..errors import ConfigError
from ..sampling.warps import square_to_uniform_disk_concentric
from ..vecmath import length
from .scene import CAMERA_TYPES, Camera

__all__ = ["tan_half_fov", "film_position", "generate_rays", "project_to_film", "camera_distance"]


def film_position(pixel: torch.Tensor, width: int, height: int, offset=0.5) -> torch.Tensor:
    """(N, 2) film positions of linear pixel indices ``pixel`` (N,) int64, ``i = y * width + x``.

    ``offset``: a float (0.5: the pixel centres) or (N, 2) sub-pixel positions in [0, 1)^2. Rows
    past ``height`` are replica bands of the same view (``RenderConfig.replicas``): row y maps to
    y mod height.
    """
    x = (pixel % width).to(torch.float32)
    y = ((pixel // width) % height).to(torch.float32)
    return torch.stack([x, y], dim=-1) + offset


def tan_half_fov(camera: Camera, width: int, height: int) -> tuple[float, float]:
    """tan of the half field of view along camera x and y, following ``fov_axis`` like Mitsuba."""
    aspect = width / height
    axis = camera.fov_axis
    if axis == "smaller":
        axis = "y" if aspect > 1 else "x"
    elif axis == "larger":
        axis = "x" if aspect > 1 else "y"
    t = math.tan(math.radians(camera.fov) * 0.5)
    if axis == "x":
        return t, t / aspect
    if axis == "y":
        return t * aspect, t
    if axis == "diagonal":
        diag = math.hypot(width, height)
        return t * width / diag, t * height / diag
    raise ValueError(f"camera: fov_axis must be x, y, diagonal, smaller or larger, got {camera.fov_axis!r}")


def _check_type(camera: Camera) -> str:
    if camera.type not in CAMERA_TYPES:
        raise ConfigError(f"camera: type must be one of {CAMERA_TYPES}, got {camera.type!r}")
    return camera.type


def generate_rays(camera: Camera, film_xy: torch.Tensor, width: int, height: int,
                  aperture: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space rays through film positions.

    Args:
        film_xy: (N, 2) film positions in pixels (pixel centres are ``i + 0.5``).
        aperture: (N, 2) aperture samples in [0, 1)^2 of a ``thinlens`` camera (Mitsuba's
            ``aperture_sample``); None: the lens centre (chief rays). Ignored by the other types.

    Returns:
        origins (N, 3) on the near plane and unit directions (N, 3), float32, on ``film_xy``'s device.
    """
    kind = _check_type(camera)
    if kind == "orthographic":
        return _orthographic_rays(camera, film_xy, width, height)
    if kind == "thinlens" and aperture is not None:
        return _thin_lens_rays(camera, film_xy, width, height, aperture)
    return _perspective_rays(camera, film_xy, width, height)


def _perspective_rays(camera: Camera, film_xy: torch.Tensor, width: int,
                      height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole rays (also a thin lens' chief rays): the module docstring's ``perspective``."""
    tx, ty = tan_half_fov(camera, width, height)
    px, py = camera.principal_point
    sx = film_xy[:, 0] / width + px
    sy = film_xy[:, 1] / height + py
    local = torch.stack([(1.0 - 2.0 * sx) * tx, (1.0 - 2.0 * sy) * ty, torch.ones_like(sx)], dim=-1)
    m = camera.to_world.to(film_xy.device, torch.float64)
    d = (local.to(torch.float64) @ m[:3, :3].T)
    norm = torch.linalg.norm(d, dim=-1, keepdim=True)
    d = d / norm
    # Start on the near plane (Mitsuba: o + d * near_clip / cos(angle to the optical axis)); the
    # local direction has z = 1, so that distance is near_clip * |local|.
    o = m[:3, 3] + d * (camera.near_clip * torch.linalg.norm(local.to(torch.float64), dim=-1, keepdim=True))
    return o.to(torch.float32).contiguous(), d.to(torch.float32)


def _thin_lens_rays(camera: Camera, film_xy: torch.Tensor, width: int, height: int,
                    aperture: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from the lens point R disk(u) towards the film point's focus point (module docstring)."""
    tx, ty = tan_half_fov(camera, width, height)
    sx = film_xy[:, 0].to(torch.float64) / width
    sy = film_xy[:, 1].to(torch.float64) / height
    F = float(camera.focus_distance)
    focus = torch.stack([(1.0 - 2.0 * sx) * (tx * F), (1.0 - 2.0 * sy) * (ty * F), torch.full_like(sx, F)], dim=-1)
    disk = square_to_uniform_disk_concentric(aperture.to(torch.float64)) * float(camera.aperture_radius)
    lens = torch.cat([disk, torch.zeros_like(disk[:, :1])], dim=-1)                      # (N, 3), z = 0
    d_local = focus - lens
    d_local = d_local / torch.linalg.norm(d_local, dim=-1, keepdim=True)
    # The near plane z = near_clip is crossed at t = near_clip / d_z along the unit local direction.
    o_local = lens + d_local * (camera.near_clip / d_local[:, 2:3])
    m = camera.to_world.to(film_xy.device, torch.float64)
    o = o_local @ m[:3, :3].T + m[:3, 3]
    d = d_local @ m[:3, :3].T   # rigid: stays unit length
    d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
    return o.to(torch.float32).contiguous(), d.to(torch.float32)


def _orthographic_rays(camera: Camera, film_xy: torch.Tensor, width: int,
                       height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Parallel rays along camera +z from the near plane (module docstring); extent from ``to_world``."""
    aspect = width / height
    sx = film_xy[:, 0].to(torch.float64) / width
    sy = film_xy[:, 1].to(torch.float64) / height
    o_local = torch.stack([1.0 - 2.0 * sx, (1.0 - 2.0 * sy) / aspect, torch.full_like(sx, camera.near_clip)], dim=-1)
    m = camera.to_world.to(film_xy.device, torch.float64)
    o = o_local @ m[:3, :3].T + m[:3, 3]
    axis = m[:3, 2] / torch.linalg.norm(m[:3, 2])
    d = axis.expand_as(o)
    return o.to(torch.float32).contiguous(), d.to(torch.float32).contiguous()


def project_to_film(camera: Camera, p: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Film position (N, 2) in pixels of world points ``p`` (N, 3), and (N,) bool "in front of the camera".

    The inverse of :func:`generate_rays`' pixel-centre rays: a ``thinlens`` camera projects through
    its lens centre (its chief rays, a pinhole's); an ``orthographic`` one along its axis, "in
    front" meaning past the near plane, where its rays start.
    """
    if _check_type(camera) == "orthographic":
        return _project_orthographic(camera, p, width, height)
    return _project_perspective(camera, p, width, height)


def _project_orthographic(camera: Camera, p: torch.Tensor, width: int,
                          height: int) -> tuple[torch.Tensor, torch.Tensor]:
    aspect = width / height
    m = camera.to_world.to(p.device, torch.float64)
    inv = torch.linalg.inv(m)
    q = p.to(torch.float64) @ inv[:3, :3].T + inv[:3, 3]
    # x_cam = 1 - 2 s, y_cam = (1 - 2 t) / aspect  =>  s = (1 - x_cam) / 2, t = (1 - aspect y_cam) / 2
    sx = (1.0 - q[:, 0]) * 0.5
    sy = (1.0 - aspect * q[:, 1]) * 0.5
    xy = torch.stack([sx * width, sy * height], dim=-1).to(torch.float32)
    return xy, q[:, 2] >= camera.near_clip


def _project_perspective(camera: Camera, p: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    tx, ty = tan_half_fov(camera, width, height)
    m = camera.to_world.to(p.device, torch.float64)
    inv = torch.linalg.inv(m)
    q = p.to(torch.float64) @ inv[:3, :3].T + inv[:3, 3]
    z = q[:, 2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    px, py = camera.principal_point
    sx = (1.0 - q[:, 0] / (zs * tx)) * 0.5 - px
    sy = (1.0 - q[:, 1] / (zs * ty)) * 0.5 - py
    xy = torch.stack([sx * width, sy * height], dim=-1).to(torch.float32)
    return xy, front


def camera_distance(camera: Camera, p: torch.Tensor) -> torch.Tensor:
    """(N,) distance of world points ``p`` (N, 3) from the camera: the depth that reuse's similarity
    test compares (:func:`~torch_restcv.integrators.screen.similar`) with a primary hit's t.

    Perspective / thin lens: to the camera position (t differs by the short way to the near plane).
    Orthographic: the ray parameter t itself, the way along the axis from the near plane,
    (z_cam - near_clip) |M e_z| (rays are parallel: the distance to one point would grow across the film
    and, with a long near clip, not match t).
    """
    cam_pos = camera.to_world[:3, 3].to(p)
    if camera.type != "orthographic":
        return length(p - cam_pos)
    m = camera.to_world.to(p.device, torch.float64)
    inv_row = torch.linalg.inv(m)[2]                          # z_cam = inv_row . (p, 1)
    z = p.to(torch.float64) @ inv_row[:3] + inv_row[3]
    return ((z - camera.near_clip) * torch.linalg.norm(m[:3, 2])).to(p.dtype)
