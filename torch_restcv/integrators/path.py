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

Performance notes (CPU, eager torch; ``scripts/profile_frame.py`` shows where a frame goes): the
loop state is packed into two matrices (ints: lane, key; floats: throughput, eta, pdf, delta,
direction, position, normal) so that compaction is two ``index_select`` row gathers instead of one
advanced-indexing gather per variable (several times cheaper); emission and NEE contributions are
computed on the few lanes that have one and added with ``index_add_``; masked selections use
arithmetic where the operands are finite (torch's boolean kernels are not vectorised on CPU).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from ..accel import Hit, offset_ray_origin
from ..materials._math import take
from ..numerics import GuardStats, finite_or_zero
from ..sampling import Dim, Sampler, coordinate_system, to_local, to_world
from ..sampling.lights import connect_to_light
from .context import RenderContext
from .surface import SurfaceInteraction
from ..vecmath import dot, max_component, unit

__all__ = ["RenderContext", "PathTracer", "PathOutput"]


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
        env = ctx.env_radiance
        # ---- Loop state, one row per live path (packed: compaction = two row gathers) -------------
        # ints (N, 2):  [lane (row of L this path writes to), key (RNG stream of the path)]
        # fl   (N, 9):  [beta (3) path throughput, eta (accumulated relative IOR, for RR),
        #                prev_pdf (solid-angle pdf of the last BSDF sample), prev_delta (1: delta; the
        #                camera ray counts as delta, MIS w = 1), d (3) current ray direction]
        ints = torch.stack([torch.arange(n, device=dev), sampler.key(pixel, sample).expand(n)], dim=1)
        fl = torch.cat([torch.ones(n, 6, device=dev), d.to(torch.float32)], dim=1)
        uniform = sampler.uniform
        depth = 0
        while True:
            valid = hit.valid
            # ---- Environment on misses (no environment sampling yet: BSDF sampling only, w = 1) ----
            if env is not None:
                # Masked by multiplication: valid lanes add exact zeros (beta is finite, guarded).
                miss = (~valid).to(fl.dtype).unsqueeze(-1)
                L.index_add_(0, ints[:, 0], fl[:, 0:3] * env * miss)
            keep = torch.nonzero(valid).flatten()
            m = keep.numel()
            if m == 0:
                break
            if m != ints.shape[0]:
                ints, fl = ints.index_select(0, keep), fl.index_select(0, keep)
                hit = Hit(t=hit.t.index_select(0, keep), prim=hit.prim.index_select(0, keep),
                          bary=hit.bary.index_select(0, keep), valid=None)
            si = ctx.geometry.interaction(Hit(t=hit.t, prim=hit.prim, bary=hit.bary, valid=None))
            lane, key = ints[:, 0], ints[:, 1]
            beta, d = fl[:, 0:3], fl[:, 6:9]

            # ---- Emission of the hit surface, MIS-weighted against emitter sampling --------------
            if ctx.geometry.has_emitters:
                cos_l = -dot(si.ng, d)
                e = torch.nonzero((cos_l > 0) & (max_component(si.emission) > 0)).flatten()
                if e.numel() > 0:
                    fe = fl.index_select(0, e)
                    te = si.t.index_select(0, e)
                    pdf_l = ctx.emitters.pdf_area(si.prim.index_select(0, e)) * te * te / cos_l.index_select(0, e).clamp_min(1e-12)
                    prev_pdf = fe[:, 4]
                    w = torch.where(fe[:, 5] > 0, torch.ones_like(pdf_l), prev_pdf / (prev_pdf + pdf_l).clamp_min(1e-30))  # 0/0 -> 0
                    contrib = finite_or_zero(fe[:, 0:3] * si.emission.index_select(0, e) * w.unsqueeze(-1), guards,
                                             "pt.emission")
                    L.index_add_(0, lane.index_select(0, e), contrib)

            if depth + 1 >= self.max_depth:
                break

            # ---- Shading frame and BSDF --------------------------------------------------------
            s, t = coordinate_system(si.ns)
            wo = to_local(-d, s, t, si.ns)
            bsdf = ctx.materials.gather(si.material, si.uv, in_range=True)

            # ---- Emitter sampling (NEE) --------------------------------------------------------
            if ctx.emitters.num_emitters > 0:
                self._nee(si, wo, s, t, bsdf, key, depth, guards, L, lane, beta)

            # ---- BSDF sampling -----------------------------------------------------------------
            u = uniform(key, depth, Dim.BSDF_LOBE, 3)
            bs = bsdf.sample(wo, u[:, 0], u[:, 1:3])
            beta = finite_or_zero(beta * bs.weight, guards, "pt.bsdf_weight")
            d_new = to_world(bs.wi, s, t, si.ns)
            d_new = unit(d_new)
            eta = fl[:, 3] * bs.eta
            depth += 1
            alive = bs.valid & (max_component(beta) > 0)

            # ---- Russian roulette (Mitsuba: from depth >= rr_depth, q = min(max(beta) eta^2, .95)) ----
            if self.russian_roulette and depth >= self.rr_depth:
                q = torch.clamp(max_component(beta) * eta * eta, max=0.95)
                survive = uniform(key, depth, Dim.RR, 1)[:, 0] < q
                beta = beta / torch.where(survive, q, torch.ones_like(q)).unsqueeze(-1)
                alive = alive & survive

            idx = torch.nonzero(alive).flatten()
            if idx.numel() == 0:
                break
            # Next state plus the spawn point (p, ng), compacted together: (m', 15) -> state + ray.
            nxt = torch.cat([beta, eta.unsqueeze(-1), bs.pdf.unsqueeze(-1), bs.delta.to(fl.dtype).unsqueeze(-1),
                             d_new, si.p, si.ng], dim=1)
            if idx.numel() != m:
                ints, nxt = ints.index_select(0, idx), nxt.index_select(0, idx)
            fl, d = nxt[:, 0:9], nxt[:, 6:9]
            o = offset_ray_origin(nxt[:, 9:12], nxt[:, 12:15], d)
            t0 = time.perf_counter()
            hit = ctx.intersector.intersect(o, d)
            ctx.timed("pt.intersect", t0)
        return PathOutput(L)

    # ------------------------------------------------------------------------------------------
    def _nee(self, si: SurfaceInteraction, wo, s, t, bsdf, key, depth: int, guards: GuardStats, L: torch.Tensor,
             lane: torch.Tensor, beta: torch.Tensor) -> None:
        """Add the emitter-sampled direct light at ``si`` (MIS-weighted, times ``beta``) to rows ``lane`` of ``L``."""
        ctx = self.ctx
        u = Sampler.uniform(key, depth, Dim.LIGHT_SELECT, 3)
        ls = ctx.emitters.sample(u[:, 0], u[:, 1:3])
        wi, dist2, cos_l, pdf_l = connect_to_light(ls, si.p)
        ok = (cos_l > 0) & (dist2 > 0)
        if bsdf.may_have_delta:   # scene.features: no delta lobes -> no delta mask
            ok = ok & ~bsdf.is_delta()
        wi_local = to_local(wi, s, t, si.ns)
        f, pdf_b = bsdf.eval_pdf(wo, wi_local)
        ok = ok & (max_component(f) > 0)
        # Visibility only where the unshadowed contribution is non-zero.
        idx = torch.nonzero(ok).flatten()
        if idx.numel() == 0:
            return
        t0 = time.perf_counter()
        vis = ctx.intersector.visible(take(si.p, idx), take(si.ng, idx), take(ls.p, idx), take(ls.n, idx))
        ctx.timed("pt.shadow", t0)
        idx = idx[vis]
        pl, pb = take(pdf_l, idx), take(pdf_b, idx)
        w = pl / (pl + pb)  # balance heuristic
        contrib = take(f, idx) * take(ls.radiance, idx) * (w / pl).unsqueeze(-1)
        L.index_add_(0, take(lane, idx), take(beta, idx) * finite_or_zero(contrib, guards, "pt.nee"))
