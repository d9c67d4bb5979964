"""Row-wise 3-vector arithmetic: dot products, lengths, largest components, unit vectors, the
twosided z flip, and row gathers. Shapes ``(*, 3) -> (*,)`` unless said otherwise.

One home for the small vector helpers every stage needs (pbrt-v4's ``util/vecmath``); the numerical
guards (``safe_div``, ``safe_sqrt``, ``finite_or_zero``, ...) are :mod:`torch_restcv.numerics`'. They are written
over the three components rather than as a reduction over the last axis because torch's CPU kernels
reduce a trailing axis of length 3 very slowly: ``(a * b).sum(-1)`` on 65k rows costs about 2.5x
``a0 b0 + a1 b1 + a2 b2`` with fused multiply-adds, ``v.amax(-1)`` about 1.7x two ``maximum``
calls. The component form costs more kernel calls, which only pays from a few thousand rows on
(measured crossovers: ~1.5k rows for ``dot``, ~4k for ``max_component``), so small batches and CUDA
(one kernel instead of three to five) keep the reduction. Results agree to float32 rounding.
"""
from __future__ import annotations

from typing import Optional

import torch

__all__ = ["dot", "length_squared", "length", "unit", "normalize", "max_component", "to_local", "flip_z", "take", "put_",
           "add_rows_", "lerp"]

_COMPONENT_WISE_MIN = 3 * 4096   # elements from which the component form is cheaper on CPU


def _component_wise(v: torch.Tensor) -> bool:
    # Compiled stages (RenderConfig.compile) take the reduction form: inductor fuses it, and the size
    # test would specialise the graph on the batch size.
    return not torch.compiler.is_compiling() and v.device.type == "cpu" and v.numel() >= _COMPONENT_WISE_MIN


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum_k a_k b_k``: ``(*, 3), (*, 3) -> (*,)`` (broadcasting like ``a * b``)."""
    if not (_component_wise(a) or _component_wise(b)):
        return (a * b).sum(-1)
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.addcmul(torch.addcmul(a0 * b0, a1, b1), a2, b2)


def length_squared(v: torch.Tensor) -> torch.Tensor:
    """``|v|^2``: ``(*, 3) -> (*,)``."""
    return dot(v, v)


def length(v: torch.Tensor) -> torch.Tensor:
    """``|v|``: ``(*, 3) -> (*,)`` (no overflow guard; see ``numerics.safe_normalize`` for one)."""
    return torch.sqrt(dot(v, v))


def unit(v: torch.Tensor, min_length: float = 1e-12) -> torch.Tensor:
    """``v / max(|v|, min_length)``: ``(*, 3) -> (*, 3)``; renormalises directions that are unit up to
    rounding (sampled, rotated) and maps zero vectors to zero. Overflow-safe scaling for arbitrary
    magnitudes is :func:`normalize` / ``numerics.safe_normalize``."""
    return v / length(v).clamp_min(min_length).unsqueeze(-1)


def normalize(v: torch.Tensor) -> torch.Tensor:
    """Unit vectors ``(*, 3) -> (*, 3)``; zero vectors stay zero instead of becoming NaN.

    The vector is first scaled by its largest component so that huge inputs (e.g. microfacet
    normals built from steep slopes) do not overflow when squared. (The BSDF code's normalisation;
    ``numerics.safe_normalize`` also returns which rows were valid.)
    """
    eps = torch.finfo(v.dtype).tiny
    s = torch.clamp(max_component(v.abs()), min=eps).unsqueeze(-1)
    v = v / s
    n = length(v).unsqueeze(-1)
    return v / torch.clamp(n, min=eps)


def max_component(v: torch.Tensor) -> torch.Tensor:
    """``max_k v_k``: ``(*, 3) -> (*,)`` (NaN propagates, like ``amax``)."""
    if not _component_wise(v):
        return v.amax(-1)
    v0, v1, v2 = v.unbind(-1)
    return torch.maximum(torch.maximum(v0, v1), v2)


def to_local(v: torch.Tensor, s: torch.Tensor, t: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """World vector (*, 3) -> coordinates (*, 3) in the orthonormal frame (s, t, n)."""
    if not _component_wise(v):
        return torch.stack([(v * s).sum(-1), (v * t).sum(-1), (v * n).sum(-1)], dim=-1)
    shape = torch.broadcast_shapes(v.shape, s.shape, t.shape, n.shape)
    out = torch.empty(shape, dtype=torch.result_type(v, s), device=v.device)
    # Written column by column: cheaper on CPU than stacking three (*,) results.
    for k, axis in enumerate((s, t, n)):
        out.select(-1, k).copy_(dot(v, axis))
    return out


def flip_z(v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Negate the z component of ``v (*, 3)`` where ``mask (*,)`` is set (twosided frame flip)."""
    sign = 1.0 - 2.0 * mask.to(v.dtype)   # arithmetic, not where(): exact (+-1) and cheaper
    return torch.cat([v[..., :2], (v[..., 2] * sign)[..., None]], dim=-1)


def take(t: torch.Tensor, idx) -> torch.Tensor:
    """Rows ``t[idx]`` of a per-lane tensor; ``index_select`` for an int64 index vector (several times
    cheaper on CPU than advanced indexing), plain indexing for masks and slices."""
    if isinstance(idx, torch.Tensor) and idx.dtype == torch.int64 and idx.dim() == 1:
        return t.index_select(0, idx)
    return t[idx]


def put_(dst: torch.Tensor, idx, src: torch.Tensor) -> None:
    """In place ``dst[idx] = src`` (rows; ``src`` cast to ``dst``'s dtype, as indexing casts): ``index_copy_``
    for an int64 index vector (several times cheaper on CPU than ``index_put_``), plain indexing otherwise."""
    if isinstance(idx, torch.Tensor) and idx.dtype == torch.int64 and idx.dim() == 1:
        dst.index_copy_(0, idx, src.to(dst.dtype))
    else:
        dst[idx] = src


def add_rows_(dst: torch.Tensor, idx: torch.Tensor, src: torch.Tensor, groups: Optional[list] = None) -> None:
    """In place ``dst[idx] += src`` for an int64 index vector ``idx`` (K,) that may repeat a row, the rows added in
    the order of ``idx``: the sums of the reuse passes' pairs, which must not depend on the device's choice of
    order. On the CPU one ``index_add_`` (it adds its rows one after the other, in index order). On another
    device ``index_add_`` adds the rows of one destination in any order (atomics), so with ``groups`` (the row
    counts of consecutive groups of ``idx`` in which no row repeats, e.g. a spatial round's slots) it runs once per
    group: the same order, and the same bits from run to run."""
    if dst.device.type == "cpu" or groups is None:
        dst.index_add_(0, idx, src.to(dst.dtype))
        return
    start = 0
    for count in groups:
        if count:
            dst.index_add_(0, idx[start:start + count], src[start:start + count].to(dst.dtype))
        start += count


def lerp(a: torch.Tensor, b: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``a + (b - a) t`` (broadcasting)."""
    return a + (b - a) * t
