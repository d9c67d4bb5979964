"""The V-buffer: :class:`~torch_restcv.shift.PrimaryHits` of the pixel-centre camera rays, built here
for every method (ReSTIR PT's reuse reads it as it is; ReSTIR DI shades it,
:class:`~torch_restcv.integrators.di.DIShading`).

Reprojection is the shared :func:`torch_restcv.integrators.screen.reproject`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ..accel import Hit
from ..scene.camera import film_position, generate_rays
from ..shift import PrimaryHits
from ..tracing.surface import SurfaceInteraction
from ..vecmath import length, put_, take

__all__ = ["primary_hits", "primary_interaction", "CompactVBuffer"]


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


@dataclass
class CompactVBuffer:
    """Last frame's V-buffer as kept with ``compact_reservoirs`` (ReSTIR PT) and ``di.compact_vbuffer``
    (ReSTIR DI): 12 B per pixel instead of 73 B (ReSTIR PT's V-buffer) or about 290 B (ReSTIR DI's shaded one).

    ``prim`` (P,) int32 the primary triangle (-1: no hit), ``bary`` (P, 2) float32 its barycentrics.
    :meth:`decode` recomputes what :func:`primary_hits` computed from them and the pixel-centre rays of the
    camera that rendered the frame: the same functions of the same inputs, so the decoded V-buffer is bit for
    bit the original (``tests/test_compact_reservoirs.py``), except its ray distance ``t``: Embree's value is
    not recomputable, so ``t`` is the recomputed ``depth`` |p - o|. No reuse pass reads last frame's ``t``
    (the temporal rejection measures last frame's points from the current camera), so the frames are those
    of the full V-buffer, bit for bit where the rest of the state is exact (ReSTIR DI's).
    """

    prim: torch.Tensor
    bary: torch.Tensor

    @staticmethod
    def encode(prim: PrimaryHits) -> "CompactVBuffer":
        return CompactVBuffer(prim=torch.where(prim.valid, prim.prim, -1).to(torch.int32), bary=prim.bary)

    def __len__(self) -> int:
        return self.prim.shape[0]

    def interaction(self, ctx, camera, width: int, view_height: int):
        """What :func:`primary_interaction` returned for the frame, recomputed in the scene ``ctx`` that
        rendered it, seen by its ``camera``: ``(o, d, hit, (PrimaryHits, SurfaceInteraction, idx))``, with
        the camera rays (o, d) (P, 3) and the hits (``t`` = |p - o|, see the class docstring).

        Computed once for the same arguments: ReSTIR PT's path history and ReSTIR DI's previous surface decode
        one shared CompactVBuffer in the same temporal pass (the result lives as long as this object, which is
        one frame's state)."""
        key = (id(ctx), id(camera), width, view_height)
        kept = self.__dict__.get("_decoded")
        if kept is not None and kept[0] == key:
            return kept[1]
        P = self.prim.shape[0]
        pixel = torch.arange(P, device=self.prim.device, dtype=torch.int64)
        o, d = generate_rays(camera, film_position(pixel, width, view_height, 0.5), width, view_height)
        valid = self.prim >= 0
        hit = Hit(t=torch.zeros(P, device=self.bary.device), prim=self.prim.to(torch.int64).clamp_min(0),
                  bary=self.bary, valid=valid)
        v, si, idx = primary_interaction(ctx, hit, o, d)
        v.t = v.depth
        si = dataclasses.replace(si, t=take(v.depth, idx))
        out = (o, d, dataclasses.replace(hit, t=v.depth), (v, si, idx))
        self.__dict__["_decoded"] = (key, out)
        return out

    def decode(self, ctx, camera, width: int, view_height: int) -> PrimaryHits:
        """The V-buffer, in the scene ``ctx`` of the frame that rendered it, seen by its ``camera``."""
        return self.interaction(ctx, camera, width, view_height)[3][0]
