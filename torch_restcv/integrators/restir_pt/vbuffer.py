"""ReSTIR PT at the V-buffer (:func:`~torch_restcv.integrators.vbuffer.primary_hits`): the albedo there.

Reprojection is the shared :func:`torch_restcv.integrators.screen.reproject`.
"""
from __future__ import annotations

import torch

from ...accel import Hit
from ...sampling import coordinate_system, to_local
from ...shift import PrimaryHits
from ...vecmath import put_, take
from ..vbuffer import primary_hits

__all__ = ["primary_hits", "primary_albedo"]


def primary_albedo(ctx, prim: PrimaryHits) -> torch.Tensor:
    """(P, 3) ``SurfaceBSDF.albedo`` at the primary hits (0 where invalid): ρ of the CV ratio (docs/algorithm.md 4.4)."""
    out = torch.zeros(prim.p.shape[0], 3, device=prim.p.device)
    idx = torch.nonzero(prim.valid).flatten()
    if idx.numel() > 0:
        si = ctx.geometry.interaction(Hit(t=torch.zeros_like(take(prim.depth, idx)), prim=take(prim.prim, idx),
                                          bary=take(prim.bary, idx), valid=None))
        s, t = coordinate_system(si.ns)
        put_(out, idx, ctx.materials.at(si, in_range=True).albedo(to_local(take(prim.wo, idx), s, t, si.ns)))
    return out
