"""Sample warps used by the BSDFs (each next to its density).

These reproduce the mappings of Mitsuba's ``warp`` namespace (Shirley-Chiu concentric disk,
Malley's method), so that for the same ``u`` our samples land where Mitsuba's do. The
project-wide warps live in ``torch_restcv.sampling.warps``; this copy keeps the material module
self-contained.
"""
from __future__ import annotations

import math

import torch

from ..numerics import safe_sqrt

__all__ = ["square_to_uniform_disk_concentric", "square_to_cosine_hemisphere",
           "square_to_cosine_hemisphere_pdf"]


def square_to_uniform_disk_concentric(u: torch.Tensor) -> torch.Tensor:
    """Shirley-Chiu concentric map of the unit square onto the unit disk.

    Args:
        u: (N, 2) uniform samples in [0, 1)^2.

    Returns:
        (N, 2) points on the unit disk (area-preserving).
    """
    r1 = 2.0 * u[..., 0] - 1.0
    r2 = 2.0 * u[..., 1] - 1.0
    # Pick the wedge: |r1| < |r2| -> quadrants 2/4 of Shirley-Chiu ("vertical" wedges)
    vertical = r1.abs() < r2.abs()
    r = torch.where(vertical, r2, r1)
    rp = torch.where(vertical, r1, r2)
    r_safe = torch.where(r == 0, torch.ones_like(r), r)
    phi = (0.25 * math.pi) * rp / r_safe
    phi = torch.where(vertical, 0.5 * math.pi - phi, phi)
    phi = torch.where(r == 0, torch.zeros_like(phi), phi)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi)], dim=-1)


def square_to_cosine_hemisphere(u: torch.Tensor) -> torch.Tensor:
    """Cosine-weighted hemisphere sample (Malley's method on the concentric disk).

    Args:
        u: (N, 2) uniform samples.

    Returns:
        (N, 3) unit directions with z >= 0, density ``cos(theta) / pi``.
    """
    p = square_to_uniform_disk_concentric(u)
    z = safe_sqrt(1.0 - (p * p).sum(-1))
    return torch.cat([p, z[..., None]], dim=-1)


def square_to_cosine_hemisphere_pdf(v: torch.Tensor) -> torch.Tensor:
    """Solid-angle density of :func:`square_to_cosine_hemisphere`: ``max(z, 0) / pi``, (N, 3) -> (N,)."""
    return torch.clamp(v[..., 2], min=0.0) * (1.0 / math.pi)
