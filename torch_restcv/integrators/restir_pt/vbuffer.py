"""V-buffer helpers: :class:`~torch_restcv.shift.PrimaryHits` from camera hits, the albedo there.

Reprojection is the shared :func:`torch_restcv.integrators.screen.reproject`.
"""
from __future__ import annotations

import torch

from ...accel import Hit
from ...sampling import coordinate_system, to_local
from ...shift import PrimaryHits
from ...vecmath import length

__all__ = ["primary_hits", "primary_albedo"]


def primary_hits(ctx, hit: Hit, o: torch.Tensor, d: torch.Tensor) -> PrimaryHits:
    """PrimaryHits (P pixels) of camera rays (o, d) and their closest hits ``hit``."""
    P = d.shape[0]
    dev = d.device
    valid = hit.valid.clone()
    idx = torch.nonzero(valid).flatten()
    p, ng, ns = (torch.zeros(P, 3, device=dev) for _ in range(3))
    bary = torch.zeros(P, 2, device=dev)
    prim = torch.zeros(P, dtype=torch.int64, device=dev)
    if idx.numel() > 0:
        si = ctx.geometry.interaction(Hit(t=hit.t[idx], prim=hit.prim[idx], bary=hit.bary[idx], valid=None))
        p[idx], ng[idx], ns[idx], prim[idx], bary[idx] = si.p, si.ng, si.ns, si.prim, hit.bary[idx]
    depth = torch.where(valid, length(p - o), torch.zeros(P, device=dev))
    return PrimaryHits(valid=valid, p=p, ng=ng, ns=ns, wo=-d, prim=prim, bary=bary, depth=depth)


def primary_albedo(ctx, prim: PrimaryHits) -> torch.Tensor:
    """(P, 3) ``SurfaceBSDF.albedo`` at the primary hits (0 where invalid): ρ of the CV ratio (docs/algorithm.md 4.4)."""
    out = torch.zeros(prim.p.shape[0], 3, device=prim.p.device)
    idx = torch.nonzero(prim.valid).flatten()
    if idx.numel() > 0:
        si = ctx.geometry.interaction(Hit(t=torch.zeros_like(prim.depth[idx]), prim=prim.prim[idx], bary=prim.bary[idx],
                                          valid=None))
        s, t = coordinate_system(si.ns)
        out[idx] = ctx.materials.at(si, in_range=True).albedo(to_local(prim.wo[idx], s, t, si.ns)).to(out.dtype)
    return out
