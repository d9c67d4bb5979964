"""The V-buffer: :class:`~torch_restcv.shift.PrimaryHits` of the pixel-centre camera rays, built here
for every method (ReSTIR PT's reuse reads it as it is; ReSTIR DI shades it,
:class:`~torch_restcv.integrators.di.DIShading`).

Reprojection is the shared :func:`torch_restcv.integrators.screen.reproject`.
"""
from __future__ import annotations

import torch

from ..accel import Hit
from ..shift import PrimaryHits
from ..tracing.surface import SurfaceInteraction
from ..vecmath import length, put_, take

__all__ = ["primary_hits", "primary_interaction"]


def primary_interaction(ctx, hit: Hit, o: torch.Tensor,
                        d: torch.Tensor) -> tuple[PrimaryHits, SurfaceInteraction, torch.Tensor]:
    """The V-buffer of camera rays (o, d) (P pixels) and their closest hits ``hit``, with what it was
    built from: ``(PrimaryHits, the SurfaceInteraction of the hit lanes, idx (H,) those lanes)``.

    Shading a V-buffer (ReSTIR DI's material, emission and BSDF) starts from the interaction; the
    V-buffer alone is :func:`primary_hits`.
    """
    P = d.shape[0]
    dev = d.device
    valid = hit.valid.clone()
    idx = torch.nonzero(valid).flatten()
    p = torch.zeros(P, 3, device=dev)
    ng, ns = torch.zeros(P, 3, device=dev), torch.zeros(P, 3, device=dev)
    ng[:, 2] = 1.0
    ns[:, 2] = 1.0
    bary = torch.zeros(P, 2, device=dev)
    prim = torch.zeros(P, dtype=torch.int64, device=dev)
    t = torch.zeros(P, device=dev)
    bary_hit = take(hit.bary, idx)
    si = ctx.geometry.interaction(Hit(t=take(hit.t, idx), prim=take(hit.prim, idx), bary=bary_hit, valid=None))
    for dst, src in ((p, si.p), (ng, si.ng), (ns, si.ns), (prim, si.prim), (bary, bary_hit), (t, si.t)):
        put_(dst, idx, src)
    depth = torch.where(valid, length(p - o), torch.zeros(P, device=dev))
    return PrimaryHits(valid=valid, p=p, ng=ng, ns=ns, wo=-d, prim=prim, bary=bary, depth=depth, t=t), si, idx


def primary_hits(ctx, hit: Hit, o: torch.Tensor, d: torch.Tensor) -> PrimaryHits:
    """The V-buffer (:class:`PrimaryHits`, P pixels) of camera rays (o, d) and their closest hits ``hit``."""
    return primary_interaction(ctx, hit, o, d)[0]
