"""Unidirectional path tracer with next-event estimation and MIS (``method: pt``).

It is the reference every reuse method is checked against, so it follows Mitsuba 3's ``path``
integrator semantics exactly:

* ``max_depth`` counts path vertices: 1 = emitters seen directly, 2 = direct light, -1 = unbounded;
* emitter sampling (NEE) at every non-delta vertex, combined with BSDF sampling by the balance
  heuristic, w_l = p_l / (p_l + p_b) with both densities in solid angle;
* Russian roulette from vertex ``rr_depth`` on, survival q = min(max(beta) * eta^2, 0.95);
* BSDFs evaluated in the shading frame, emitters emit on their winding side.

The loop is :class:`~torch_restcv.tracing.bounce.BounceEngine`'s wavefront (shared with ReSTIR
PT's candidates, the shift's replay and ``diff.trace_paths``): all live paths advance one vertex per
iteration, emission / NEE / misses are fixed-shape masked stages summed with ``index_add_``, and the
paths that survive are compacted once per bounce. Random numbers come from the counter-based
sampler keyed by (pixel, sample, vertex).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..accel import Hit
from ..numerics import GuardStats, finite_or_zero, finite_rows
from ..sampling import Sampler
from ..tracing import bounce as _bounce
from ..tracing.bounce import BounceEngine, FusedVertex, Lanes, Recorder, env_select_prob, environment_hit
from .context import RenderContext

__all__ = ["RenderContext", "PathTracer", "PathOutput", "radiance_vertex"]


@dataclass
class PathOutput:
    """Result of tracing N paths: ``radiance`` (N, 3)."""

    radiance: torch.Tensor


def radiance_vertex(ctx, prim, bary, d, prev_p, prev_pdf, prev_delta, beta, eta, key, depth, p_env: float = 0.0,
                    emission: bool = True, nee: bool = True, rr: bool = False, last: bool = False,
                    scene_id: int | None = None) -> FusedVertex:
    """One vertex x_m (m = ``depth`` + 1) of the ``pt`` estimator for N lanes, from its hit (``prim`` (N,),
    ``bary`` (N, 2)) to the next ray's hit: the emitter hit and NEE with its shadow ray, summed and times
    ``beta`` (the :class:`_Radiance` recorder's value of the vertex), then BSDF sampling, the
    throughput update, Russian roulette (``rr``, at vertex count m + 1) and the continuation ray; ``last``: the
    vertex at max_depth (its emission only). The arithmetic of :class:`~torch_restcv.tracing.bounce.BounceEngine`'s
    step-by-step body with this recorder, in the same order. Scenes with delta lights take that body instead
    (the engine's choice: the delta lights' NEE looks up their textures and projectors per light, data-dependent
    row selections that no graph holds).

    The ``radiance_vertex`` stage of ``ctx.stages`` (integrators/compiled.py): compiled, the whole vertex is one
    graph, with Embree's queries inside as the ``torch_restcv::occluded`` / ``intersect`` ops on the intersector
    ``scene_id`` (only the compaction between vertices and the radiance scatter stay eager). Eager (``scene_id``
    None) it calls the bounce module and the intersector directly."""
    st = _bounce
    caught = {}
    lit = st.vertex_lighting(ctx, prim, bary, d, prev_p, prev_pdf, prev_delta, key, depth, p_env, emission, nee, last,
                             scene_id)
    acc = None
    if lit.ev is not None:
        acc, caught["pt.emission"] = _emitted(lit.ev)
    if lit.es is not None:
        c, caught["pt.nee"] = _nee_value(lit.es, lit.vis)
        acc = c if acc is None else acc + c
    value = beta * acc if acc is not None else torch.zeros_like(beta)
    if last:
        return FusedVertex(value=value, caught=caught)
    nxt = st.continue_path(ctx, lit.v, key, beta, eta, depth, rr, scene_id=scene_id)
    caught["pt.bsdf_weight"] = nxt.caught
    return FusedVertex(value=value, caught=caught, beta=nxt.beta, eta=nxt.eta, pdf=nxt.bs.pdf, delta=nxt.bs.delta,
                       p=lit.si.p, d=nxt.d, alive=nxt.alive, hit=nxt.hit)


def _emitted(ev):
    """The pt value of an emitter hit (N, 3), guarded, and the rows the guard replaced (0-d count)."""
    c, good = finite_rows(ev.Le * ev.w.unsqueeze(-1))
    return c, (~good).sum()


def _nee_value(es, visible):
    """The pt value of an NEE sample (N, 3) on lanes ``visible``, guarded before the visibility mask multiplies
    (lanes without a light sample may hold inf), and the rows the guard replaced (0-d count)."""
    c, good = finite_rows(es.value())
    return c * visible.to(es.f.dtype).unsqueeze(-1), (~good).sum()


class _Radiance(Recorder):
    """The pt estimator: a vertex's events (environment, emitter hit, NEE), summed per lane, times
    the path throughput, go to rows ``lane`` of ``L`` (N, 3) in one scatter per vertex. With compiled
    stages the vertex is one graph, :func:`radiance_vertex`."""

    fused_stage = "radiance_vertex"

    def __init__(self, L: torch.Tensor, ctx, env_select: float, guards: GuardStats):
        self.L, self.ctx, self.env_select, self.guards = L, ctx, env_select, guards
        self.acc = None                                  # (N, 3) this vertex's events, before beta

    def _add(self, c: torch.Tensor) -> None:
        self.acc = c if self.acc is None else self.acc + c

    def miss(self, lanes, miss, m):
        # Environment, MIS-weighted against environment NEE (w = 1 where it is not sampled). Masked
        # by multiplication: hit lanes add exact zeros. Called before the lanes are compacted.
        Le, w = environment_hit(self.ctx, lanes.d, lanes.prev_pdf, lanes.prev_delta, self.env_select)
        c = finite_or_zero(Le * (w * miss.to(self.L.dtype)).unsqueeze(-1), self.guards, "pt.environment")
        self._scatter(lanes, lanes.beta * c)

    def _scatter(self, lanes, c: torch.Tensor) -> None:
        if len(lanes) == self.L.shape[0]:   # nothing compacted yet: row i is lane i
            self.L.add_(c)
        else:
            self.L.index_add_(0, lanes.lane, c)

    def _book(self, site, n):
        if self.guards is not None and self.guards.count:
            self.guards.add(site, n)

    def emission(self, lanes, si, m, ev):
        c, n = _emitted(ev)
        self._book("pt.emission", n)
        self._add(c)

    def nee(self, lanes, v, m, es, visible):
        c, n = _nee_value(es, visible)
        self._book("pt.nee", n)
        self._add(c)

    def end_vertex(self, lanes, m):
        if self.acc is None:
            return
        c, self.acc = lanes.beta * self.acc, None
        self._scatter(lanes, c)

    def fused_vertex(self, lanes, m, out):
        for site, n in out.caught.items():
            self._book(site, n)
        self._scatter(lanes, out.value)

    def delta_nee(self, lanes, v, m, es, visible):
        c = es.f * es.ls.radiance / es.pdf_l.unsqueeze(-1)       # delta light: no MIS
        self._add(finite_or_zero(c, self.guards, "pt.delta_nee") * visible.to(es.f.dtype).unsqueeze(-1))


class PathTracer:
    """Wavefront path tracer (the :class:`~torch_restcv.tracing.bounce.BounceEngine` summing radiance).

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
        self.engine = BounceEngine(ctx, self.max_depth, self.rr_depth if self.russian_roulette else None,
                                   env_nee=True, delta_nee=True)

    def trace(self, o: torch.Tensor, d: torch.Tensor, hit: Hit, pixel: torch.Tensor, sample,
              sampler: Sampler, guards: GuardStats) -> PathOutput:
        """Trace paths whose first segment (o, d) has already been intersected (``hit``).

        Args:
            o, d: (N, 3) camera ray origins and unit directions.
            hit: closest hits of those rays (the V-buffer).
            pixel: (N,) int64 linear pixel index (RNG key).  sample: int or (N,) sample index (RNG key).
        """
        n = o.shape[0]
        L = torch.zeros(n, 3, device=o.device)
        if n == 0 or self.max_depth == 0:
            return PathOutput(L)
        lanes = Lanes(key=sampler.key(pixel, sample).expand(n), d=d.to(torch.float32), prev_p=o.to(torch.float32))
        rec = _Radiance(L, self.ctx, env_select_prob(self.ctx, self.engine.env_nee), guards)
        self.engine.run(lanes, hit, rec, guards)
        return PathOutput(L)
