"""Numerical guards and small vector helpers used by the BSDF code.

Everything here follows the input's device and dtype and never produces NaN/Inf for finite
inputs. The project will later get a shared numerics module; until then this file is
self-contained (see docs/algorithm.md §7 for the guards these mirror).

Shapes: ``(*,)`` for scalars per lane, ``(*, 3)`` for vectors.
"""
from __future__ import annotations

import torch

from ..numerics import safe_div  # noqa: F401  (one home for the guard; re-exported here)
from ..vecmath import dot, length, max_component  # noqa: F401  (one home for 3-vector reductions)

__all__ = [
    "ALPHA_MIN", "tiny", "safe_div", "safe_rcp", "safe_sqrt", "finite_or_zero", "dot",
    "normalize", "flip_z", "lerp", "take",
]

#: Roughness floor, as Mitsuba's ``MicrofacetDistribution::configure`` (alpha clamped to 1e-4).
ALPHA_MIN = 1e-4


def tiny(x: torch.Tensor) -> float:
    """Smallest positive normal number of ``x``'s dtype (kornia's ``safe_zero_division`` eps)."""
    return torch.finfo(x.dtype).tiny


def safe_rcp(x: torch.Tensor) -> torch.Tensor:
    """``1 / x`` where finite, 0 elsewhere (``x == 0`` gives 0)."""
    return safe_div(torch.ones_like(x), x)


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(x, 0))`` (Dr.Jit's ``safe_sqrt``)."""
    return torch.sqrt(torch.clamp(x, min=0.0))


def finite_or_zero(x: torch.Tensor) -> torch.Tensor:
    """Replace NaN/Inf entries by 0 (last-resort guard on returned values).

    ``nan_to_num`` is one fused pass; ``where(isfinite(x), x, 0)`` costs about 10x more on CPU
    (torch's boolean kernels are not vectorised).
    """
    return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def normalize(v: torch.Tensor) -> torch.Tensor:
    """Unit vectors ``(*, 3) -> (*, 3)``; zero vectors stay zero instead of becoming NaN.

    The vector is first scaled by its largest component so that huge inputs (e.g. microfacet
    normals built from steep slopes) do not overflow when squared.
    """
    s = torch.clamp(max_component(v.abs()), min=tiny(v)).unsqueeze(-1)
    v = v / s
    n = length(v).unsqueeze(-1)
    return v / torch.clamp(n, min=tiny(v))


def flip_z(v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Negate the z component of ``v (*, 3)`` where ``mask (*,)`` is set (twosided frame flip)."""
    sign = 1.0 - 2.0 * mask.to(v.dtype)   # arithmetic, not where(): exact (+-1) and cheaper
    return torch.cat([v[..., :2], (v[..., 2] * sign)[..., None]], dim=-1)


def take(t: torch.Tensor, idx) -> torch.Tensor:
    """Rows ``t[idx]``; ``index_select`` for an int64 index vector (several times cheaper on CPU
    than advanced indexing), plain indexing for masks and slices."""
    if isinstance(idx, torch.Tensor) and idx.dtype == torch.int64 and idx.dim() == 1:
        return t.index_select(0, idx)
    return t[idx]


def lerp(a: torch.Tensor, b: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``a + (b - a) t``."""
    return a + (b - a) * t
