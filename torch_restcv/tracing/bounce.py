"""The bounce engine: one home for the NEE + MIS + BSDF-sampling step of every path tracer.

``method: pt`` (:class:`~torch_restcv.integrators.PathTracer`), ReSTIR PT's candidate generation
(:func:`~torch_restcv.integrators.restir_pt.generate_candidates`), the hybrid shift's prefix replay
and path ends (:mod:`torch_restcv.shift.hybrid`) and the differentiable path record
(:func:`torch_restcv.diff.trace_paths`) all scatter with the functions of this module, with the same
random numbers, so that one path traced by any of them takes the same decisions and has the same
value. Mitsuba 3 ``path`` semantics:

* emitter hit at x_m: ``L += beta Le w_b`` with the balance heuristic w_b = p_b / (p_b + p_l), both
  densities in solid angle, p_l = p_area |x_m - x_{m-1}|^2 / cos theta_l (w_b = 1 after a delta
  lobe or the camera), :func:`emitter_hit`;
* emitter sampling (NEE) at every non-delta vertex: ``L += beta f Le / (p_l + p_b)`` (the balance
  weight p_l / (p_l + p_b) times 1 / p_l), :func:`sample_emitter` + :func:`shadow_test`;
* BSDF sampling of the next direction, :func:`sample_bsdf`;
* Russian roulette from vertex ``rr_depth`` on, survival q = min(max(beta) eta^2, 0.95),
  :func:`russian_roulette`.

:class:`BounceEngine` runs these steps as a wavefront over all live paths: a :class:`Recorder`
says which events it wants (emitter hits, NEE, misses) and receives them, and carries its own
per-path state in the engine's :class:`Lanes` (compacted with the engine's). The loop is built so
that a bounce costs one host sync besides its Embree batches: emission, NEE and misses are fixed
shape (masked lanes, no compaction), shadow rays and continuation rays are traced for every lane
(masked lanes get a negative ``tmax``, which Embree rejects before traversal), and the one
``nonzero`` per bounce, right after the ray batch, keeps the paths that are still alive and hit
something, so no shading work is spent on a lane that has ended.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from ..accel import Hit, offset_ray_origin
from ..numerics import GuardStats, finite_rows
from ..sampling import Dim, LightSample, Sampler, coordinate_system, to_local, to_world
from ..sampling.environment import split_light_choice
from ..sampling.lights import connect_to_light
from ..vecmath import dot, length_squared, max_component, unit
from .surface import SurfaceInteraction

__all__ = ["Vertex", "FusedVertex", "VertexLighting", "vertex_lighting", "sample_emitter_visible", "shade", "emitter_hit", "EmitterHit", "EmitterSample", "sample_emitter", "sample_light", "shadow_test",
           "sample_bsdf", "russian_roulette", "continue_path", "Continuation", "Lanes", "Recorder", "BounceEngine", "interaction",
           "env_select_prob", "environment_hit", "sample_delta_light", "delta_light_value"]


# ---- One vertex ---------------------------------------------------------------------------------
def interaction(ctx, prim: torch.Tensor, bary: torch.Tensor, t: torch.Tensor | None = None) -> SurfaceInteraction:
    """Surface interaction at triangle ``prim`` (N,), barycentrics ``bary`` (N, 2) (``t``: ray distance)."""
    return ctx.geometry.interaction(Hit(t=torch.zeros_like(bary[:, 0]) if t is None else t, prim=prim, bary=bary,
                                        valid=None))


@dataclass
class Vertex:
    """A scattering vertex: its interaction, shading frame (s, t, ns), local ``wo`` and BSDF."""

    si: SurfaceInteraction
    s: torch.Tensor     # (N, 3) shading tangent
    t: torch.Tensor     # (N, 3) shading bitangent
    wo: torch.Tensor    # (N, 3) unit direction to the previous vertex, local frame
    bsdf: object        # materials.SurfaceBSDF of the N lanes

    def to_local(self, w: torch.Tensor) -> torch.Tensor:
        return to_local(w, self.s, self.t, self.si.ns)

    def to_world(self, w: torch.Tensor) -> torch.Tensor:
        return to_world(w, self.s, self.t, self.si.ns)


def shade(ctx, si: SurfaceInteraction, wo_world: torch.Tensor) -> Vertex:
    """Shading frame and BSDF of ``si`` seen from ``wo_world`` (N, 3), unit, towards the viewer."""
    s, t = coordinate_system(si.ns)
    return Vertex(si=si, s=s, t=t, wo=to_local(wo_world, s, t, si.ns),
                  bsdf=ctx.materials.at(si, in_range=True))


# ---- Emitter hit (BSDF-sampled emission, MIS against emitter sampling) --------------------------
@dataclass
class EmitterHit:
    """Emission of x_m reached by BSDF sampling. Shapes (N,) / (N, 3).

    ``emits``: the winding side faces x_{m-1} and Le > 0.  ``Le``: radiance (0 where not ``emits``).
    ``pdf_l``: solid-angle density of emitter sampling for this point seen from x_{m-1}.
    ``w``: balance weight p_b / (p_b + p_l) of the BSDF sample (1 after a delta lobe / the camera).
    ``dist2``: |x_m - x_{m-1}|^2.
    """

    emits: torch.Tensor
    Le: torch.Tensor
    pdf_l: torch.Tensor
    w: torch.Tensor
    dist2: torch.Tensor


def emitter_hit(ctx, si: SurfaceInteraction, wo_world: torch.Tensor, prev_p: torch.Tensor, prev_pdf: torch.Tensor,
                prev_delta: torch.Tensor, valid: torch.Tensor | None = None, env_select: float = 0.0) -> EmitterHit:
    """MIS-weighted emission of ``si`` (N lanes) reached from ``prev_p`` by a BSDF sample of density ``prev_pdf``.

    Distances come from the vertex positions (as the shifts recompute them), not from the ray's t.
    ``valid`` (N,) bool, optional: the lanes to consider (the others never emit).
    ``env_select``: probability with which NEE picks the environment (area emitters: 1 - it).
    """
    cos_l = dot(si.ng, wo_world)
    dist2 = length_squared(si.p - prev_p)
    emits = (cos_l > 0) & (max_component(si.emission) > 0)
    if valid is not None:
        emits = emits & valid
    pdf_l = ctx.emitters.pdf_area(si.prim, si.bary) * dist2 / cos_l.clamp_min(1e-12)
    if env_select > 0:
        pdf_l = pdf_l * (1.0 - env_select)
    # Masks as 0/1 factors (the operands are finite; torch.where is several times slower on CPU).
    delta = prev_delta.to(pdf_l.dtype)
    w = delta + (1.0 - delta) * (prev_pdf / (prev_pdf + pdf_l).clamp_min(1e-30))   # 0/0 -> 0
    Le = si.emission * emits.to(si.emission.dtype).unsqueeze(-1)
    return EmitterHit(emits=emits, Le=Le, pdf_l=pdf_l, w=w, dist2=dist2)


# ---- Emitter sampling (NEE) ---------------------------------------------------------------------
@dataclass
class EmitterSample:
    """A light sample connected to a vertex. Shapes (N,) / (N, 3).

    ``ls``: the light point; ``u``: (N, 3) its uniforms (selection, position);
    ``wi``: unit world direction to it; ``dist2``; ``cos_l``: cosine at the light (emitting side);
    ``pdf_l``: solid-angle light density; ``f``: BSDF times |cos| towards it; ``pdf_b``: BSDF
    density of ``wi``; ``ok``: the unshadowed contribution is non-zero (light faces the vertex,
    non-delta BSDF, f > 0, ray hit); visibility is :func:`shadow_test`'s.
    """

    ls: LightSample
    u: torch.Tensor
    wi: torch.Tensor
    dist2: torch.Tensor
    cos_l: torch.Tensor
    pdf_l: torch.Tensor
    f: torch.Tensor
    pdf_b: torch.Tensor
    ok: torch.Tensor

    def value(self) -> torch.Tensor:
        """(N, 3) MIS-weighted NEE estimate without throughput or visibility: f Le / (p_l + p_b)."""
        return self.f * self.ls.radiance / (self.pdf_l + self.pdf_b).clamp_min(1e-30).unsqueeze(-1)


def sample_emitter(ctx, v: Vertex, key: torch.Tensor, depth, valid: torch.Tensor | None = None,
                   env_select: float = 0.0) -> EmitterSample:
    """Sample a light point for each vertex of ``v`` (uniforms of vertex ``depth``, int or (N,)).

    ``env_select`` > 0: the environment is picked with that probability (u0 < env_select, u0
    rescaled for the environment's cell choice, or for the area emitter selection otherwise); an
    environment sample has ``ls.tri`` = -1, its point far outside the scene and ``pdf_l`` its
    solid-angle density times ``env_select``.
    """
    u = Sampler.uniform(key, depth, Dim.LIGHT_SELECT, 3)
    ls, wi, dist2, cos_l, pdf_l = sample_light(ctx, v.si.p, u, env_select)
    f, pdf_b = v.bsdf.eval_pdf(v.wo, v.to_local(wi))
    ok = (cos_l > 0) & (dist2 > 0) & (max_component(f) > 0)
    if v.bsdf.may_have_delta:   # scene.features: no delta lobes -> no delta mask
        ok = ok & ~v.bsdf.is_delta()
    if valid is not None:
        ok = ok & valid
    return EmitterSample(ls=ls, u=u, wi=wi, dist2=dist2, cos_l=cos_l, pdf_l=pdf_l, f=f, pdf_b=pdf_b, ok=ok)


def sample_light(ctx, p: torch.Tensor, u: torch.Tensor, env_select: float = 0.0):
    """A light point for each shading point ``p`` (N, 3) from uniforms ``u`` (N, 3) (selection, position),
    connected to it: ``(LightSample, wi, dist2, cos_l, pdf_l)`` as :func:`sample_emitter` describes (the
    environment with probability ``env_select``). The part of NEE that needs no BSDF: surface and
    medium vertices share it."""
    if env_select <= 0:
        ls = ctx.emitters.sample(u[:, 0], u[:, 1:3])
        return (ls, *connect_to_light(ls, p))
    return _sample_with_environment(ctx, p, u, env_select)


def _sample_with_environment(ctx, p: torch.Tensor, u: torch.Tensor, env_select: float):
    """NEE over area emitters and the environment: (LightSample, wi, dist2, cos_l, pdf_l), see :func:`sample_emitter`."""
    env = ctx.environment
    pick_env, u_env, u_area = split_light_choice(u[:, 0], env_select)
    d, Le, pdf_env = env.sample(torch.cat([u_env.unsqueeze(-1), u[:, 1:3]], dim=1))
    far = env.far_point(p, d)
    if env_select >= 1:
        ones = torch.ones_like(pdf_env)
        ls = LightSample(p=far, n=-d, radiance=Le, pdf_area=torch.zeros_like(pdf_env),
                         tri=torch.full_like(pick_env, -1, dtype=torch.int64))
        return ls, d, (far - p).pow(2).sum(-1), ones, pdf_env
    la = ctx.emitters.sample(u_area, u[:, 1:3])
    la = LightSample(p=la.p, n=la.n, radiance=la.radiance, pdf_area=la.pdf_area * (1.0 - env_select), tri=la.tri,
                     bary=la.bary)
    wi, dist2, cos_l, pdf_l = connect_to_light(la, p)
    pe = pick_env.unsqueeze(-1)
    ls = LightSample(p=torch.where(pe, far, la.p), n=torch.where(pe, -d, la.n), radiance=torch.where(pe, Le, la.radiance),
                     pdf_area=torch.where(pick_env, torch.zeros_like(la.pdf_area), la.pdf_area),
                     tri=torch.where(pick_env, torch.full_like(la.tri, -1), la.tri), bary=la.bary)
    return (ls, torch.where(pe, d, wi), torch.where(pick_env, (far - p).pow(2).sum(-1), dist2),
            torch.where(pick_env, torch.ones_like(cos_l), cos_l), torch.where(pick_env, env_select * pdf_env, pdf_l))


def sample_delta_light(ctx, v: Vertex, key: torch.Tensor, depth, valid: torch.Tensor | None = None) -> EmitterSample:
    """NEE to one of the scene's delta lights (uniform choice, ``ctx.delta_lights``), no MIS.

    The sample's estimate is f Li / pdf_l with pdf_l the selection probability (``ls.radiance`` is
    Li, ``ls.tri`` -1); ``pdf_b`` is the BSDF density of ``wi`` (for recorders that need it), not
    a MIS partner: use ``f * ls.radiance / pdf_l``, not :meth:`EmitterSample.value`.
    """
    u = Sampler.uniform(key, depth, Dim.EXTRA5, 1)
    ds = ctx.delta_lights.sample(v.si.p, u[:, 0])
    f, pdf_b = v.bsdf.eval_pdf(v.wo, v.to_local(ds.wi))
    ok = (max_component(f) > 0) & (max_component(ds.Li) > 0)
    if v.bsdf.may_have_delta:
        ok = ok & ~v.bsdf.is_delta()
    if valid is not None:
        ok = ok & valid
    ls = LightSample(p=ds.q, n=-ds.wi, radiance=ds.Li, pdf_area=torch.zeros_like(ds.pdf_select),
                     tri=torch.full_like(ok, -1, dtype=torch.int64))
    return EmitterSample(ls=ls, u=u, wi=ds.wi, dist2=length_squared(ds.q - v.si.p), cos_l=torch.ones_like(ds.pdf_select),
                         pdf_l=ds.pdf_select, f=f, pdf_b=pdf_b, ok=ok)


def delta_light_value(es: EmitterSample, visible: torch.Tensor) -> torch.Tensor:
    """(N, 3) estimate f Li / pdf_l of a :func:`sample_delta_light` sample on lanes ``visible``
    (0 elsewhere; delta lights take no MIS: a BSDF sample never reaches them)."""
    c = es.f * es.ls.radiance / es.pdf_l.unsqueeze(-1)
    return torch.where(visible.unsqueeze(-1), c, torch.zeros_like(c))


def env_select_prob(ctx, enabled: bool) -> float:
    """Probability with which NEE samples the environment: 0 when not ``enabled`` or not samplable
    (constant environment: BSDF sampling only), 1 without area emitters, else 1/2."""
    env = ctx.environment
    if not enabled or env is None or not env.samplable:
        return 0.0
    return 1.0 if ctx.emitters.num_emitters == 0 else 0.5


def environment_hit(ctx, d: torch.Tensor, prev_pdf: torch.Tensor, prev_delta: torch.Tensor, env_select: float = 0.0):
    """Radiance of the environment along missed rays ``d`` (N, 3) and its balance weight (N,)
    w_b = p_b / (p_b + env_select p_env(d)) against environment NEE (1 after a delta lobe / the camera,
    or when NEE does not sample the environment): ``(Le, w)``."""
    Le = ctx.environment.eval(d)
    if env_select <= 0:
        return Le, torch.ones_like(prev_pdf)
    p_l = env_select * ctx.environment.pdf(d)
    w = torch.where(prev_delta, torch.ones_like(prev_pdf), prev_pdf / (prev_pdf + p_l).clamp_min(1e-30))
    return Le, w


def shadow_test(ctx, p: torch.Tensor, ng: torch.Tensor, q: torch.Tensor, nq: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
    """(N,) bool: ``mask`` and the segment p -> q is free, fixed shape (no compaction).

    Every lane goes to Embree; lanes outside ``mask`` get ``tmax = -1``, which Embree skips (and
    reports as blocked), so the ray batch is the only host round trip.
    """
    return ctx.intersector.visible(p, ng, q, nq, mask=mask)


def sample_emitter_visible(ctx, v, si, key, depth, valid=None, env_select: float = 0.0, scene_id: int | None = None):
    """NEE with its shadow rays as one stage: ``(es, vis)`` = :func:`sample_emitter` and the
    visibility of each light sample (:func:`shadow_test`). Eager (``scene_id`` None) it is those two
    calls; compiled, the shadow rays go through the ``torch_restcv::occluded`` custom op (accel/ops.py)
    on the intersector ``scene_id``, so one graph holds the light sampling, the BSDF evaluation, the
    shadow rays' set-up and the query."""
    es = sample_emitter(ctx, v, key, depth, valid, env_select)
    if scene_id is None:
        return es, shadow_test(ctx, si.p, si.ng, es.ls.p, es.ls.n, es.ok)
    from ..accel.ops import visible

    return es, visible(scene_id, si.p, si.ng, es.ls.p, es.ls.n, es.ok)


@dataclass
class VertexLighting:
    """The light events of vertex x_m for N lanes, as a fused vertex stage needs them: the interaction ``si``, the
    emitter hit ``ev`` (None where not wanted), the shaded vertex ``v`` and NEE ``es`` with its visibility ``vis``
    (None at the last vertex; ``es`` / ``vis`` None without NEE)."""

    si: SurfaceInteraction
    ev: EmitterHit | None
    v: Vertex | None
    es: EmitterSample | None
    vis: torch.Tensor | None


def vertex_lighting(ctx, prim, bary, d, prev_p, prev_pdf, prev_delta, key, depth, p_env: float, emission: bool,
                    nee: bool, last: bool, scene_id: int | None = None) -> VertexLighting:
    """The part of a fused vertex stage (``pt``'s ``radiance_vertex``, the candidates' ``candidate_vertex``) before
    its recorder's arithmetic: the interaction at the hit (``prim`` (N,), ``bary`` (N, 2)) of the ray ``d`` from
    ``prev_p``, its MIS-weighted emitter hit (``emission``), and unless ``last`` its shading and NEE with the shadow
    rays (``nee``; :func:`sample_emitter_visible`, through the ``occluded`` op on ``scene_id`` when given)."""
    si = interaction(ctx, prim, bary)
    wo_world = -d
    ev = emitter_hit(ctx, si, wo_world, prev_p, prev_pdf, prev_delta, None, p_env) if emission else None
    if last:
        return VertexLighting(si=si, ev=ev, v=None, es=None, vis=None)
    v = shade(ctx, si, wo_world)
    es, vis = sample_emitter_visible(ctx, v, si, key, depth, None, p_env, scene_id) if nee else (None, None)
    return VertexLighting(si=si, ev=ev, v=v, es=es, vis=vis)


# ---- BSDF sampling and Russian roulette ----------------------------------------------------------
def sample_bsdf(v: Vertex, key: torch.Tensor, depth):
    """Sample the next direction at ``v``: ``(bs, d_world)`` with ``d_world`` (N, 3) unit."""
    u = Sampler.uniform(key, depth, Dim.BSDF_LOBE, 3)
    bs = v.bsdf.sample(v.wo, u[:, 0], u[:, 1:3])
    return bs, unit(v.to_world(bs.wi))


def russian_roulette(beta: torch.Tensor, eta: torch.Tensor, key: torch.Tensor, depth: int):
    """Mitsuba's roulette at vertex count ``depth``: ``(q, survive)``, q = min(max(beta) eta^2, 0.95) (N,)."""
    q = torch.clamp(max_component(beta) * eta * eta, max=0.95)
    survive = Sampler.uniform(key, depth, Dim.RR, 1)[:, 0] < q
    return q, survive


@dataclass
class Continuation:
    """What :func:`continue_path` returns for N lanes at x_m: the BSDF sample ``bs`` and its world direction
    ``d`` (N, 3), the updated throughput ``beta`` (N, 3) and ``eta`` (N,), ``alive`` (N,) bool, the roulette's
    survival probability ``q`` (N,) (None without roulette), the next ray's ``hit`` and ``caught``: the rows
    the throughput guard replaced (a 0-d count)."""

    bs: object
    d: torch.Tensor
    beta: torch.Tensor
    eta: torch.Tensor
    alive: torch.Tensor
    q: torch.Tensor | None
    hit: Hit
    caught: torch.Tensor


def continue_path(ctx, v: Vertex, key: torch.Tensor, beta: torch.Tensor, eta: torch.Tensor, depth, rr: bool,
                  sample=None, scene_id: int | None = None, site: str | None = None) -> Continuation:
    """The step x_m -> x_{m+1} of the lanes of vertex ``v`` (vertex index ``depth`` = m - 1): BSDF sampling
    (``sample``: a :func:`sample_bsdf` stage, default this module's), the throughput update with its finiteness
    guard, Russian roulette at vertex count m + 1 (``rr``) and the continuation ray, fixed shape (ended lanes
    trace with tmax = -1). The ray goes to ``ctx.intersector`` (timed as ``<site>.intersect`` when ``site`` is
    given), or through the ``torch_restcv::intersect`` op on intersector ``scene_id`` inside a compiled graph."""
    bs, d_new = (sample or sample_bsdf)(v, key, depth)
    beta, good = finite_rows(beta * bs.weight)
    eta = eta * bs.eta
    alive = bs.valid & (max_component(beta) > 0)
    q = None
    if rr:
        q, survive = russian_roulette(beta, eta, key, depth + 1)
        beta = beta / torch.where(survive, q, torch.ones_like(q)).unsqueeze(-1)
        alive = alive & survive
    a = alive.to(beta.dtype)
    tmax = a * 3.0e38 - (1.0 - a)
    o = offset_ray_origin(v.si.p, v.si.ng, d_new)
    if scene_id is None:
        t0 = time.perf_counter()
        hit = ctx.intersector.intersect(o, d_new, tmax)
        if site is not None:
            ctx.timed(f"{site}.intersect", t0)
    else:
        from ..accel.ops import intersect

        hit = intersect(scene_id, o, d_new, tmax)
    return Continuation(bs=bs, d=d_new, beta=beta, eta=eta, alive=alive, q=q, hit=hit, caught=(~good).sum())


# ---- Wavefront state ----------------------------------------------------------------------------
class Lanes:
    """Struct-of-tensors state of the live paths, every field with the leading (N,).

    Fields are plain attributes (``lanes.beta``); :meth:`compact` keeps rows ``idx`` of all of them
    with one ``torch.cat`` + ``index_select`` per dtype (several times cheaper on CPU than one
    gather per field).
    """

    def __init__(self, **fields: torch.Tensor):
        self.__dict__["_names"] = list(fields)
        self.__dict__.update(fields)

    def __setattr__(self, name: str, value: torch.Tensor) -> None:
        if name not in self._names:
            self._names.append(name)
        self.__dict__[name] = value

    def __len__(self) -> int:
        return self.__dict__[self._names[0]].shape[0]

    def compact(self, idx: torch.Tensor, packed: bool = True) -> None:
        """In place: keep rows ``idx`` (M,) int64 of every field (``packed`` False: one gather per field, each
        field then a contiguous tensor of its own, as a compiled stage takes its arguments)."""
        if not packed:
            for name in self._names:
                self.__dict__[name] = self.__dict__[name].index_select(0, idx)
            return
        groups: dict[torch.dtype, list[str]] = {}
        for name in self._names:
            groups.setdefault(self.__dict__[name].dtype, []).append(name)
        n = len(self)
        for names in groups.values():
            cols = [self.__dict__[k].reshape(n, -1) for k in names]
            if len(cols) == 1:
                self.__dict__[names[0]] = self.__dict__[names[0]].index_select(0, idx)
                continue
            packed = torch.cat(cols, dim=1).index_select(0, idx)
            c = 0
            for k, col in zip(names, cols):
                w = col.shape[1]
                x = packed[:, c:c + w]
                shape = self.__dict__[k].shape
                self.__dict__[k] = x.reshape((idx.shape[0],) + tuple(shape[1:])) if len(shape) > 1 else x[:, 0]
                c += w


@dataclass
class FusedVertex:
    """What a recorder's fused stage returns for the N lanes of vertex x_m: the recorder's value of the vertex
    ``value`` (for ``pt``: the vertex's events times the throughput, (N, 3); for ReSTIR PT's candidates: a dict
    of the streamed events and the recorder's updated lane fields), the lane state after BSDF sampling
    and roulette (``beta``, ``eta``, ``pdf``, ``delta``, ``p`` = x_m's position, ``d`` the new direction),
    ``alive`` (N,) bool, the next ray's hit (``t``, ``prim``, ``bary``, ``valid``) and ``caught``: the rows each
    guard site replaced, as 0-d counts ({site: count}), which the recorder books (a graph books nothing).
    After the last vertex (``last``) only ``value`` and ``caught`` are set."""

    value: object
    caught: dict
    beta: torch.Tensor | None = None
    eta: torch.Tensor | None = None
    pdf: torch.Tensor | None = None
    delta: torch.Tensor | None = None
    p: torch.Tensor | None = None
    d: torch.Tensor | None = None
    alive: torch.Tensor | None = None
    hit: Hit | None = None


class Recorder:
    """What a tracer does with the events of the engine's paths (all hooks optional).

    Hooks receive the live :class:`Lanes` (with the engine's fields ``lane``, ``key``, ``beta``,
    ``eta``, ``prev_p``, ``prev_pdf``, ``prev_delta``, ``d`` and the recorder's own) and fixed-shape
    masks; ``m`` is the index of the current vertex x_m (1: primary hit).

    Attributes:
        emission_from: smallest m whose emitter hits are wanted (a large number: none).
        nee_from: smallest path length n = m + 1 whose NEE events are wanted.
        guard_site: prefix of the engine's guard sites (throughput).
    """

    emission_from = 1
    nee_from = 2
    guard_site = "pt"
    #: Name of a compiled stage (integrators/compiled.py) that runs a whole vertex of this recorder, from
    #: the interaction to the next ray, as one graph, or None. With compiled stages on, the engine then calls
    #: it instead of the step-by-step body, and :meth:`fused_vertex` books its result.
    fused_stage: str | None = None

    def miss(self, lanes: Lanes, miss: torch.Tensor, m: int) -> None:
        """The ray to x_m left the scene on lanes ``miss`` (N,) bool (the environment is seen).
        Called before the bounce's compaction (the lanes of the previous vertex)."""

    def emission(self, lanes: Lanes, si: SurfaceInteraction, m: int, ev: EmitterHit) -> None:
        """Emitter hit at x_m (``ev.emits`` marks the lanes)."""

    def nee(self, lanes: Lanes, v: Vertex, m: int, es: EmitterSample, visible: torch.Tensor) -> None:
        """NEE from x_m: an event of path length m + 1 on lanes ``visible`` (N,) bool."""

    def delta_nee(self, lanes: Lanes, v: Vertex, m: int, es: EmitterSample, visible: torch.Tensor) -> None:
        """NEE from x_m to a delta light (:func:`sample_delta_light`), only in engines with ``delta_nee``."""

    def scatter(self, lanes: Lanes, v: Vertex, m: int, bs, d_new: torch.Tensor, rr_q: torch.Tensor | None) -> None:
        """BSDF sample ``bs`` at x_m (before the engine updates its fields). ``rr_q``: Russian roulette
        survival probability (N,) where it was applied (None: no roulette at this vertex)."""

    def end_vertex(self, lanes: Lanes, m: int) -> None:
        """All events of x_m are in (called before the lanes are compacted, and before the loop ends)."""

    def fused_args(self, lanes: Lanes, m: int, emission: bool, nee: bool, last: bool) -> dict:
        """The recorder's own keyword arguments of its :attr:`fused_stage` at x_m (its lane fields, its rows of
        an output), given which events the vertex has: an emitter hit (``emission``), NEE (``nee``), and whether
        it is the vertex at max_depth (``last``)."""
        return {}

    def fused_vertex(self, lanes: Lanes, m: int, out: "FusedVertex") -> None:
        """The result of the :attr:`fused_stage` at x_m (in place of the hooks above, ``miss`` excepted)."""


class BounceEngine:
    """Wavefront path tracing with the module's bounce steps.

    Args:
        ctx: the scene context (``RenderContext``).
        max_depth: Mitsuba's max_depth, >= 1 (the vertex count at which paths stop).
        rr_depth: first vertex count with Russian roulette; None: no roulette.
        env_nee: NEE samples the environment too (:func:`env_select_prob`); recorders then weight
            their misses with :func:`environment_hit`'s w.
        delta_nee: NEE to the scene's delta lights (``ctx.delta_lights``), events ``Recorder.delta_nee``.

    The stage functions come from ``ctx.stages`` (:class:`~torch_restcv.integrators.compiled.Stages`:
    this module's functions, or compiled versions of some of them with ``RenderConfig.compile``).
    """

    def __init__(self, ctx, max_depth: int, rr_depth: int | None = None, env_nee: bool = False,
                 delta_nee: bool = False):
        self.ctx = ctx
        self.env_nee = bool(env_nee)
        self.delta_nee = bool(delta_nee)
        self.max_depth = int(max_depth)
        self.rr_depth = rr_depth

    def run(self, lanes: Lanes, hit: Hit, rec: Recorder, guards: GuardStats | None = None) -> None:
        """Trace the paths of ``lanes`` from their first hits ``hit`` (N lanes) to the end.

        ``lanes`` needs ``key`` (N,) int64 RNG stream, ``d`` (N, 3) direction of the ray that made
        ``hit`` and ``prev_p`` (N, 3) its origin vertex; the engine adds ``beta``, ``eta``,
        ``prev_pdf``, ``prev_delta`` (camera: delta) when absent, ``lane`` (row id), and sets
        ``prim`` / ``bary`` (triangle and barycentrics of x_m) as it goes.
        """
        ctx = self.ctx
        n = len(lanes)
        dev = lanes.d.device
        if n == 0 or self.max_depth <= 0:
            return
        for name, make in (("lane", lambda: torch.arange(n, device=dev)), ("beta", lambda: torch.ones(n, 3, device=dev)),
                           ("eta", lambda: torch.ones(n, device=dev)), ("prev_pdf", lambda: torch.zeros(n, device=dev)),
                           ("prev_delta", lambda: torch.ones(n, dtype=torch.bool, device=dev))):
            if name not in lanes._names:
                setattr(lanes, name, make())
        env = ctx.environment
        p_env = env_select_prob(ctx, self.env_nee)
        site = rec.guard_site
        st = ctx.stages                                       # the stage functions, eager or compiled
        alive = None                                          # lanes whose ray was traced (None: all)
        depth = 0
        # Compiled: the recorder's whole vertex as one graph (interaction to next ray), unless it fell back.
        # What no graph holds keeps the step-by-step body: delta lights (their NEE's per-light texture and
        # projector lookups) and BSDF textures, blends and normal / bump maps (per-texture / per-kind row
        # selections in the shading, which stays eager there).
        fused = None
        if st.on and rec.fused_stage is not None and ctx.materials.traceable and not (
                self.delta_nee and ctx.delta_lights is not None):
            fused = rec.fused_stage
        nee = ctx.emitters.num_emitters > 0 or p_env > 0   # something for NEE to sample
        while True:
            m = depth + 1                                     # the current vertex is x_m
            # ---- Misses (fixed shape), then the bounce's one compaction: live lanes that hit ------
            valid = hit.valid if alive is None else hit.valid & alive
            if env is not None:
                rec.miss(lanes, ~hit.valid if alive is None else alive & ~hit.valid, m)
            lanes.prim, lanes.bary = hit.prim, hit.bary       # x_m (bary: for the recorders)
            idx = torch.nonzero(valid).flatten()
            if idx.numel() == 0:
                break
            fused_now = fused is not None and fused not in st.eager_stages
            if idx.numel() != len(lanes):
                lanes.compact(idx, packed=not fused_now)
            if fused_now:
                last = m >= self.max_depth
                events = dict(emission=bool(ctx.geometry.has_emitters and m >= rec.emission_from),
                              nee=bool(not last and nee and m + 1 >= rec.nee_from), last=last)
                out = getattr(st, fused)(
                    ctx, lanes.prim, lanes.bary, lanes.d, lanes.prev_p, lanes.prev_pdf, lanes.prev_delta, lanes.beta,
                    lanes.eta, lanes.key, depth, p_env, **events,
                    rr=bool(not last and self.rr_depth is not None and depth + 1 >= self.rr_depth),
                    **rec.fused_args(lanes, m, **events))
                rec.fused_vertex(lanes, m, out)
                if last:
                    break
                depth += 1
                lanes.beta, lanes.eta, lanes.prev_pdf, lanes.prev_delta = out.beta, out.eta, out.pdf, out.delta
                lanes.prev_p, lanes.d = out.p, out.d
                alive, hit = out.alive, out.hit
                continue
            si = st.interaction(ctx, lanes.prim, lanes.bary)
            wo_world = -lanes.d

            # ---- Emitter hit, MIS-weighted against emitter sampling ---------------------------------
            if ctx.geometry.has_emitters and m >= rec.emission_from:
                rec.emission(lanes, si, m, st.emitter_hit(ctx, si, wo_world, lanes.prev_p, lanes.prev_pdf,
                                                          lanes.prev_delta, None, p_env))
            if m >= self.max_depth:
                rec.end_vertex(lanes, m)
                break
            v = st.shade(ctx, si, wo_world)

            # ---- Emitter sampling (NEE) ------------------------------------------------------------
            if nee and m + 1 >= rec.nee_from:
                if st.on:   # compiled: light sampling and its shadow rays in one graph (no <site>.shadow split)
                    es, vis = st.sample_emitter_visible(ctx, v, si, lanes.key, depth, None, p_env)
                else:
                    es = st.sample_emitter(ctx, v, lanes.key, depth, None, p_env)
                    t0 = time.perf_counter()
                    vis = shadow_test(ctx, si.p, si.ng, es.ls.p, es.ls.n, es.ok)
                    ctx.timed(f"{site}.shadow", t0)
                rec.nee(lanes, v, m, es, vis)
            if self.delta_nee and ctx.delta_lights is not None and m + 1 >= rec.nee_from:
                ds = sample_delta_light(ctx, v, lanes.key, depth)
                t0 = time.perf_counter()
                vis = shadow_test(ctx, si.p, si.ng, ds.ls.p, ds.ls.n, ds.ok)
                ctx.timed(f"{site}.shadow", t0)
                rec.delta_nee(lanes, v, m, ds, vis)

            rec.end_vertex(lanes, m)

            # ---- BSDF sampling, Russian roulette and the next ray batch (fixed shape) -----------------
            nxt = continue_path(ctx, v, lanes.key, lanes.beta, lanes.eta, depth,
                                self.rr_depth is not None and depth + 1 >= self.rr_depth, st.sample_bsdf, site=site)
            if guards is not None and guards.count:
                guards.add(f"{site}.bsdf_weight", nxt.caught)
            depth += 1
            rec.scatter(lanes, v, m, nxt.bs, nxt.d, nxt.q)
            lanes.beta, lanes.eta, lanes.prev_pdf, lanes.prev_delta = nxt.beta, nxt.eta, nxt.bs.pdf, nxt.bs.delta
            lanes.prev_p, lanes.d = si.p, nxt.d
            alive, hit = nxt.alive, nxt.hit
