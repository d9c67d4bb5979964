"""Phase functions: Mitsuba's ``isotropic`` and ``hg`` (Henyey-Greenstein), batched per lane.

Directions follow Mitsuba's convention: ``wi`` (N, 3) points back along the incoming ray (towards
where the light goes, ``-ray.d``), ``wo`` (N, 3) is the scattered direction. Henyey-Greenstein with
asymmetry g in (-1, 1), as Mitsuba evaluates it,

    p(wi, wo) = (1 - g^2) / (4 pi (1 + g^2 + 2 g cos)^(3/2)),   cos = wi . wo,

so g > 0 scatters forward (wo near -wi, cos near -1). Sampling inverts the CDF of cos: with
s = (1 - g^2) / (1 - g + 2 g u1), cos_t = (1 + g^2 - s^2) / (2 g) (uniform 1 - 2 u1 for |g| < eps),
wo = (sin_t cos phi, sin_t sin phi, -cos_t) in the frame of wi (``coordinate_system(wi)``),
phi = 2 pi u2. ``isotropic`` is 1 / (4 pi), sampled in world space as Mitsuba's ``square_to_uniform_sphere``
(z = 1 - 2 u2, phi = 2 pi u1). The sampling weight is 1 in both cases (eval = pdf).
"""
from __future__ import annotations

import math

import torch

from ..sampling.warps import coordinate_system

__all__ = ["hg_pdf", "sample_phase", "phase_pdf", "HG_EPS"]

HG_EPS = 2.0 ** -24 * 2   # Mitsuba's float Epsilon (|g| below it: the uniform fallback)
INV_FOUR_PI = 1.0 / (4.0 * math.pi)


def hg_pdf(cos: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """(N,) HG density of the cosine ``cos`` = wi . wo with asymmetry ``g`` (N,)."""
    tmp = 1.0 + g * g + 2.0 * g * cos
    return INV_FOUR_PI * (1.0 - g * g) / (tmp * torch.sqrt(tmp.clamp_min(1e-30)))


def phase_pdf(wi: torch.Tensor, wo: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """(N,) phase function value (= its sampling density) of ``wo`` at lanes with asymmetry ``g``
    (isotropic lanes carry g = 0, where HG is exactly 1 / (4 pi))."""
    return hg_pdf((wi * wo).sum(-1), g)


def sample_phase(wi: torch.Tensor, g: torch.Tensor, isotropic: torch.Tensor, u: torch.Tensor):
    """Sample ``wo`` for lanes with asymmetry ``g`` (N,); ``isotropic`` (N,) bool lanes use Mitsuba's
    uniform-sphere warp. ``u``: (N, 2) uniforms. Returns ``(wo (N, 3), pdf (N,))``."""
    u1, u2 = u[:, 0], u[:, 1]
    small = g.abs() < HG_EPS
    g_safe = torch.where(small, torch.full_like(g, 0.5), g)
    s = (1.0 - g_safe * g_safe) / (1.0 - g_safe + 2.0 * g_safe * u1)
    cos_t = torch.where(small, 1.0 - 2.0 * u1, (1.0 + g_safe * g_safe - s * s) / (2.0 * g_safe))
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp_min(0.0))
    phi = 2.0 * math.pi * u2
    sn, tn = coordinate_system(wi)
    local_z = -cos_t
    wo_hg = sn * (sin_t * torch.cos(phi)).unsqueeze(-1) + tn * (sin_t * torch.sin(phi)).unsqueeze(-1) \
        + wi * local_z.unsqueeze(-1)
    # Mitsuba's square_to_uniform_sphere: z = 1 - 2 u2, phi' = 2 pi u1, (r cos phi', r sin phi', z)
    z = 1.0 - 2.0 * u2
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi_iso = 2.0 * math.pi * u1
    wo_iso = torch.stack([r * torch.cos(phi_iso), r * torch.sin(phi_iso), z], dim=-1)
    wo = torch.where(isotropic.unsqueeze(-1), wo_iso, wo_hg)
    pdf = torch.where(isotropic, torch.full_like(g, INV_FOUR_PI), hg_pdf(-cos_t, g))
    return wo, pdf
