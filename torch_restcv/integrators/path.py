"""Unidirectional path tracer with next-event estimation and MIS (``method: pt``).

It is the reference every reuse method is checked against, so it follows Mitsuba 3's ``path``
integrator semantics exactly:

* ``max_depth`` counts path vertices: 1 = emitters seen directly, 2 = direct light, -1 = unbounded;
* emitter sampling (NEE) at every non-delta vertex, combined with BSDF sampling by the balance
  heuristic, w_l = p_l / (p_l + p_b) with both densities in solid angle;
* Russian roulette from vertex ``rr_depth`` on, survival q = min(max(beta) * eta^2, 0.95);
* BSDFs evaluated in the shading frame, emitters emit on their winding side.

The loop is a wavefront: all live paths advance one vertex per iteration, and finished paths are
compacted away. Random numbers come from the counter-based sampler keyed by (pixel, sample, vertex).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ..accel import EmbreeIntersector, Hit, offset_ray_origin
from ..materials import MaterialTable
from ..numerics import GuardStats, finite_or_zero
from ..sampling import Dim, EmitterSampler, Sampler, coordinate_system, to_local, to_world
from ..sampling.lights import connect_to_light
from .surface import SceneGeometry, SurfaceInteraction

__all__ = ["RenderContext", "PathTracer", "PathOutput"]


@dataclass
class RenderContext:
    """Everything the integrators need about a scene, built once per Renderer on its device."""

    geometry: SceneGeometry
    materials: MaterialTable
    emitters: EmitterSampler
    intersector: EmbreeIntersector
    env_radiance: torch.Tensor | None
    device: torch.device
    timings: dict[str, float] = field(default_factory=dict)

    def timed(self, stage: str, t0: float) -> None:
        self.timings[stage] = self.timings.get(stage, 0.0) + (time.perf_counter() - t0)


@dataclass
class PathOutput:
    """Result of tracing N paths: ``radiance`` (N, 3)."""

    radiance: torch.Tensor


class PathTracer:
    """Wavefront path tracer.

    Args:
        ctx: the scene context.
        max_depth: Mitsuba's max_depth (-1: unbounded; a hard cap of 1024 vertices applies).
        rr_depth: first vertex count at which Russian roulette applies.
        russian_roulette: enable RR.
    """

    HARD_MAX_DEPTH = 1024

    def __init__(self, ctx: RenderContext, max_depth: int, rr_depth: int = 5, russian_roulette: bool = True):
        self.ctx = ctx
        self.max_depth = self.HARD_MAX_DEPTH if max_depth < 0 else int(max_depth)
        self.rr_depth = int(rr_depth)
        self.russian_roulette = bool(russian_roulette)

    # ------------------------------------------------------------------------------------------
    def trace(self, o: torch.Tensor, d: torch.Tensor, hit: Hit, pixel: torch.Tensor, sample,
              sampler: Sampler, guards: GuardStats) -> PathOutput:
        """Trace paths whose first segment (o, d) has already been intersected (``hit``).

        Args:
            o, d: (N, 3) camera ray origins and unit directions.
            hit: closest hits of those rays (the V-buffer).
            pixel: (N,) int64 linear pixel index (RNG key).  sample: int or (N,) sample index (RNG key).
        """
        ctx = self.ctx
        dev = o.device
        n = o.shape[0]
        L = torch.zeros(n, 3, device=dev)
        if n == 0 or self.max_depth == 0:
            return PathOutput(L)
        # ---- Loop state, one row per live path --------------------------------------------------
        lane = torch.arange(n, device=dev)                 # row of L this path writes to
        key = sampler.key(pixel, sample)                   # RNG stream of the path
        beta = torch.ones(n, 3, device=dev)                # path throughput
        eta = torch.ones(n, device=dev)                    # accumulated relative IOR (for RR)
        prev_pdf = torch.ones(n, device=dev)               # solid-angle pdf of the last BSDF sample
        prev_delta = torch.ones(n, dtype=torch.bool, device=dev)  # camera ray counts as delta (MIS w = 1)
        uniform = sampler.uniform
        depth = 0
        while True:
            # ---- Environment on misses (no environment sampling yet: BSDF sampling only, w = 1) ----
            if ctx.env_radiance is not None:
                miss = ~hit.valid
                L.index_add_(0, lane[miss], beta[miss] * ctx.env_radiance)
            # Compaction with one index vector (boolean masks would redo a nonzero per tensor).
            keep = torch.nonzero(hit.valid).flatten()
            if keep.numel() == 0:
                break
            lane, key, beta, eta, prev_pdf, prev_delta, d = (x[keep] for x in (lane, key, beta, eta, prev_pdf, prev_delta, d))
            si = ctx.geometry.interaction(Hit(t=hit.t[keep], prim=hit.prim[keep], bary=hit.bary[keep], valid=None))

            # ---- Emission of the hit surface, MIS-weighted against emitter sampling --------------
            if ctx.geometry.has_emitters:
                cos_l = -(si.ng * d).sum(-1)
                emits = (cos_l > 0) & (si.emission.amax(-1) > 0)
                pdf_l = ctx.emitters.pdf_area(si.prim) * si.t * si.t / cos_l.clamp_min(1e-12)
                w = torch.where(prev_delta, torch.ones_like(pdf_l), prev_pdf / (prev_pdf + pdf_l))
                w = torch.where(emits, w, torch.zeros_like(w))
                contrib = finite_or_zero(beta * si.emission * w.unsqueeze(-1), guards, "pt.emission")
                L.index_add_(0, lane, contrib)

            if depth + 1 >= self.max_depth:
                break

            # ---- Shading frame and BSDF --------------------------------------------------------
            s, t = coordinate_system(si.ns)
            wo = to_local(-d, s, t, si.ns)
            bsdf = ctx.materials.gather(si.material, si.uv)

            # ---- Emitter sampling (NEE) --------------------------------------------------------
            if ctx.emitters.num_emitters > 0:
                L_nee = self._nee(si, wo, s, t, bsdf, key, depth, guards)
                L.index_add_(0, lane, beta * L_nee)

            # ---- BSDF sampling -----------------------------------------------------------------
            u = uniform(key, depth, Dim.BSDF_LOBE, 3)
            bs = bsdf.sample(wo, u[:, 0], u[:, 1:3])
            beta = finite_or_zero(beta * bs.weight, guards, "pt.bsdf_weight")
            d_new = to_world(bs.wi, s, t, si.ns)
            d_new = d_new / torch.linalg.norm(d_new, dim=-1, keepdim=True).clamp_min(1e-12)
            o_new = offset_ray_origin(si.p, si.ng, d_new)
            prev_pdf, prev_delta = bs.pdf, bs.delta
            eta = eta * bs.eta
            depth += 1
            alive = bs.valid & (beta.amax(-1) > 0)

            # ---- Russian roulette (Mitsuba: from depth >= rr_depth, q = min(max(beta) eta^2, .95)) ----
            if self.russian_roulette and depth >= self.rr_depth:
                q = torch.clamp(beta.amax(-1) * eta * eta, max=0.95)
                survive = uniform(key, depth, Dim.RR, 1)[:, 0] < q
                beta = beta / torch.where(survive, q, torch.ones_like(q)).unsqueeze(-1)
                alive = alive & survive

            idx = torch.nonzero(alive).flatten()
            if idx.numel() == 0:
                break
            lane, key, beta, eta, prev_pdf, prev_delta = (x[idx] for x in (lane, key, beta, eta, prev_pdf, prev_delta))
            o, d = o_new[idx], d_new[idx]
            t0 = time.perf_counter()
            hit = ctx.intersector.intersect(o, d)
            ctx.timed("pt.intersect", t0)
        return PathOutput(L)

    # ------------------------------------------------------------------------------------------
    def _nee(self, si: SurfaceInteraction, wo, s, t, bsdf, key, depth: int, guards: GuardStats) -> torch.Tensor:
        """Emitter-sampled estimate (N, 3) of the direct light at ``si`` (throughput excluded), MIS-weighted."""
        ctx = self.ctx
        n = si.p.shape[0]
        out = torch.zeros(n, 3, device=si.p.device)
        smooth = ~bsdf.is_delta()
        if not bool(smooth.any()):
            return out
        u = Sampler.uniform(key, depth, Dim.LIGHT_SELECT, 3)
        ls = ctx.emitters.sample(u[:, 0], u[:, 1:3])
        wi, dist2, cos_l, pdf_l = connect_to_light(ls, si.p)
        ok = smooth & (cos_l > 0) & (dist2 > 0)
        wi_local = to_local(wi, s, t, si.ns)
        f, pdf_b = bsdf.eval_pdf(wo, wi_local)
        ok = ok & (f.amax(-1) > 0)
        # Visibility only where the unshadowed contribution is non-zero.
        idx = torch.nonzero(ok).flatten()
        if idx.numel() == 0:
            return out
        t0 = time.perf_counter()
        vis = ctx.intersector.visible(si.p[idx], si.ng[idx], ls.p[idx], ls.n[idx])
        ctx.timed("pt.shadow", t0)
        idx = idx[vis]
        w = pdf_l[idx] / (pdf_l[idx] + pdf_b[idx])  # balance heuristic
        contrib = f[idx] * ls.radiance[idx] * (w / pdf_l[idx]).unsqueeze(-1)
        out[idx] = finite_or_zero(contrib, guards, "pt.nee")
        return out
