"""``method: pt``: the path tracer (``path.PathTracer``) behind the :class:`~.base.Integrator` interface."""
from __future__ import annotations

import torch

from ..numerics import finite_or_zero
from ..sampling import Dim, Sampler
from ..sampling.rng import Stream
from ..scene.camera import film_position, generate_rays
from .base import FrameInputs, FrameOutput, Integrator, register_integrator
from .context import RenderContext
from .path import PathTracer

__all__ = ["PathTracing", "sample_chunks", "PATHS_PER_CHUNK"]

#: Paths traced together by ``pt`` (a chunk is a whole number of samples per pixel; bounded memory).
PATHS_PER_CHUNK = 1 << 18   # 2^18 paths: 9.7 s vs 10.8 s (2^20) per warm 64-spp 256x256 frame, 2 cores; a quarter of the memory


def sample_chunks(ctx: RenderContext, camera, jitter: bool, sampler: Sampler, o_c: torch.Tensor, d_c: torch.Tensor,
                  hit_c, spp: int, width: int, height: int, replicas: int = 1):
    """The primary rays of ``spp`` samples per pixel, in chunks of about 2^20 paths (bounded memory).

    Yields ``(o, d, hit, pixel, sample)`` per chunk of k samples: (k P, 3) rays, their hits and
    (k P,) int64 pixel / sample indices (sample-major). Without jitter the pixel-centre V-buffer
    ``o_c, d_c, hit_c`` (P rays) is repeated; with jitter each sample gets its own sub-pixel ray.
    A ``thinlens`` camera always traces a ray per sample: its V-buffer holds the chief rays, and
    each sample takes its own lens point (through the pixel centre without jitter).
    ``height`` is the view's; P = width x height x ``replicas`` (row bands of the same view).
    """
    npix = width * height * replicas
    dev = o_c.device
    thin_lens = camera.type == "thinlens"
    pixel = torch.arange(npix, device=dev, dtype=torch.int64)
    per_chunk = max(1, PATHS_PER_CHUNK // max(npix, 1))
    for s0 in range(0, spp, per_chunk):
        k = min(per_chunk, spp - s0)
        pix = pixel.repeat(k)
        smp = torch.arange(s0, s0 + k, device=dev, dtype=torch.int64).repeat_interleave(npix)
        if jitter or thin_lens:
            u = sampler.get(pix, smp, 0, Dim.CAMERA_X, 2) if jitter else 0.5
            xy = film_position(pix, width, height, u)
            # The lens point has its own stream (Stream.APERTURE): the film sample and every
            # path dimension are those of the same sample with a pinhole.
            lens = sampler.get(pix, smp + int(Stream.APERTURE), 0, Dim.CAMERA_X, 2) if thin_lens else None
            o, d = generate_rays(camera, xy, width, height, lens)
            hit = ctx.intersector.intersect(o, d)
        else:
            o, d = o_c.repeat(k, 1), d_c.repeat(k, 1)
            hit = type(hit_c)(t=hit_c.t.repeat(k), prim=hit_c.prim.repeat(k), bary=hit_c.bary.repeat(k, 1),
                              valid=hit_c.valid.repeat(k))
        yield o, d, hit, pix, smp


@register_integrator("pt")
class PathTracing(Integrator):
    """Independent path-traced samples per pixel, ``spp`` per frame (no state across frames)."""

    vbuffer_only = False
    stage = "paths"

    def __init__(self, ctx: RenderContext, tracer: PathTracer, jitter: bool):
        self.ctx = ctx
        self.tracer = tracer
        self.jitter = bool(jitter)

    @classmethod
    def from_config(cls, method, ctx, cfg, max_depth):
        media = ctx.media
        if media is None:
            return cls(ctx, PathTracer(ctx, max_depth, cfg.rr_depth, cfg.russian_roulette), cfg.jitter)
        # Participating media: the volumetric path tracer; the file's volpath rr_depth / hide_emitters
        # apply unless the config sets rr_depth itself.
        from .volpath import VolPathTracer

        sm = media.scene_media
        rr = cfg.rr_depth if ("rr_depth" in cfg.model_fields_set or sm.rr_depth is None) else sm.rr_depth
        return cls(ctx, VolPathTracer(ctx, max_depth, rr, cfg.russian_roulette, sm.hide_emitters), cfg.jitter)

    def render(self, frame: FrameInputs, state=None) -> FrameOutput:
        npix = frame.width * frame.height
        vh = frame.view_height or frame.height
        color = torch.zeros(npix, 3, device=frame.d.device)
        for o, d, hit, pix, smp in sample_chunks(self.ctx, frame.camera, self.jitter, frame.sampler, frame.o, frame.d,
                                                 frame.hit, frame.spp, frame.width, vh, frame.height // vh):
            L = self.tracer.trace(o, d, hit, pix, smp, frame.sampler, frame.guards).radiance
            color += L.view(-1, npix, 3).sum(0)
        color /= frame.spp
        # Guard: the sum over events and samples can overflow where each event was finite.
        return FrameOutput(finite_or_zero(color, frame.guards, "pt.color"))
