"""The hybrid shift T_{a->b} of ReSTIR PT (Lin et al. 2022, section 7; docs/algorithm.md 4.1-4.3).

The offset path starts at the destination pixel's primary hit x'_1, replays the source's random
numbers (its RNG ``key``) for the scatterings at x'_1 .. x'_{k-1}, and reconnects x'_k -> x_r;
the suffix after x_r is reused unchanged (``rc_L``). Without an rc vertex (``rc = 0``) the whole
path is replayed (random replay, J = 1 in primary sample space). ``RcRule.mode`` selects hybrid,
reconnection-only (r = 2 or failure) or pure random replay.

Integrands are in primary sample space (throughput / pdf, MIS-weighted like ``method: pt``), and
the Jacobian is |J| = [ |cos'_r| / d'^2 ] / [ |cos_r| / d^2 ] * p'(w'_k) / p(w_k) * [p'(w_r) / p(w_r)]
with the last factor only when x_r scatters by BSDF sampling (docs/algorithm.md 4.1).

Environment ends (``PathSample.env_end``, with ``RcRule.environment_nee``): x_n is a direction.
When it is the rc vertex (r = n) the offset path's x'_k connects along the same direction
(``rc_wi``), measured in solid angle: no |cos| / d^2 factor (G = 1), so |J| = p'(w) / p(w), which
is 1 for an NEE end (the environment's density does not depend on x'_k) and the BSDF pdf ratio for
a BSDF-sampled escape; the edge's visibility is a ray leaving the scene. When r < n the end is part
of the reused suffix (``rc_L``, ``light_pdf`` of the fixed direction) and needs nothing new; random
replay re-samples it with the source's uniforms (environment NEE, or an escape that must miss).
With environment NEE the area lights' light densities carry the selection factor 1 - p_env as in
the bounce engine.

Delta-light ends (``PathSample.delta_end``, with ``RcRule.delta_ends``): the light is a discrete part
of the sample. When it is the rc vertex (r = n) x'_k connects to the same light (its position, or a
directional light's direction) with |J| = 1 and the value f Li / p_select, no MIS; at r = n - 1 the
cached Li / p_select of the fixed x_r is reused without a MIS weight; random replay re-samples the
light with the source's uniform (the same light) from x'_{n-1}.

Russian roulette (``pt_reuse.candidate_rr``) is part of the candidates' sampling only
(:mod:`torch_restcv.integrators.restir_pt.candidates`): the integrands here are roulette-free, the
replay takes no roulette decision (it never reads ``Dim.RR``) and a path of length n stays one.

Failure (integrand 0, J 0, valid False), docs/algorithm.md 4.3: invalid destination, empty sample,
replay lost (BSDF sample invalid, miss), a prefix edge that satisfies the rc rule earlier than
k (non-invertible), reconnection edge not rough / shorter than the near-field distance, BSDF or
emission zero, blocked visibility, J <= 0 or non-finite, non-finite integrand, optional
Jacobian-ratio rejection.

The rc rule (``RcRule.criterion``) is either the roughness / near-field rule or the footprint
criterion (``sample.footprint_connectable``); both are evaluated on the offset path itself, with its
own vertices (and, for the footprint, its own ray cone from its camera: ``PrimaryHits.depth``), so
the offset path has its rc vertex at the same index r and T_{b->a}(T_{a->b}(y)) = y.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..accel import offset_ray_origin
from ..tracing import bounce as _bounce
from ..tracing.bounce import delta_light_value, env_select_prob, environment_hit, sample_delta_light, shadow_test
from ..numerics import GuardStats, finite_or_zero, jacobian_valid
from ..sampling import coordinate_system, to_local
from ..struct import TensorStruct
from .sample import (PathSample, PrimaryHits, RcRule, footprint_at, is_connectable, lobe_width, rc_edge, rc_edge_to_direction,
                     rc_vertex, rough_vertex)
from ..vecmath import dot, max_component, put_, take

__all__ = ["ShiftResult", "shift_paths", "shift", "reconnection_geometry"]


@dataclass
class ShiftResult(TensorStruct):
    """Output of :func:`shift_paths`. Shapes: f (N, 3), jac (N,), valid (N,) bool, sample (N lanes).

    ``sample`` is T(y) expressed as a sample owned by the destination (cached Jacobian terms of
    the offset path), ready to be stored in the destination's reservoir.
    """

    f: torch.Tensor
    jac: torch.Tensor
    valid: torch.Tensor
    sample: PathSample


def reconnection_geometry(p_k: torch.Tensor, p_r: torch.Tensor, ng_r: torch.Tensor):
    """Edge x_k -> x_r: unit direction (N, 3), squared length (N,), signed cos at x_r (N,) and
    the area-to-solid-angle factor |cos theta_r| / d^2 (N,), with the face normal ``ng_r``."""
    dvec = p_r - p_k
    d2 = dot(dvec, dvec)
    w = dvec / torch.sqrt(d2).clamp_min(1e-20).unsqueeze(-1)
    cos_r = dot(ng_r, w)
    return w, d2, cos_r, cos_r.abs() / d2.clamp_min(1e-30)


def _eval(bsdf, ns: torch.Tensor, wo: torch.Tensor, wi: torch.Tensor):
    """BSDF (times |cos|) and pdf for world directions ``wo`` (to the viewer) and ``wi``."""
    s, t = coordinate_system(ns)
    return bsdf.eval_pdf(to_local(wo, s, t, ns), to_local(wi, s, t, ns))


def shift_paths(ctx, ps: PathSample, dst: PrimaryHits, rule: RcRule, guards: GuardStats | None = None) -> ShiftResult:
    """Shift the samples ``ps`` (N lanes) to the destination primary hits ``dst`` (N lanes)."""
    dev = dst.p.device
    n_lanes = len(ps)
    thr, dist = rule.gen_roughness, rule.gen_distance
    hybrid = rule.mode != "random_replay"
    ok = dst.valid & (ps.n >= 2)
    rc = ps.rc if hybrid else torch.zeros_like(ps.rc)
    if rule.mode == "reconnection":
        ok = ok & (ps.rc == 2)
    use_rc = rc > 0
    n_scatter = torch.where(use_rc, rc - 2, torch.where(ps.nee_end, ps.n - 2, ps.n - 1))
    p_env = env_select_prob(ctx, rule.environment_nee)   # NEE's environment probability (0: none)
    # Delta-light ends can occur (scene.features: no delta lights -> the branches are skipped).
    deltas = bool(rule.delta_ends) and ctx.delta_lights is not None
    # Replayed BSDF-sampled escapes: their last replayed ray must leave the scene.
    escape = (ps.env_end & ~ps.nee_end & ~use_rc) if p_env > 0 else None

    # ---- Replay the prefix x'_1 .. x'_{last} with the source's random numbers -----------------
    prim, bary, wo = dst.prim.clone(), dst.bary.clone(), dst.wo.clone()
    beta = torch.ones(n_lanes, 3, device=dev)                   # prefix throughput T_p
    prev_p = torch.zeros(n_lanes, 3, device=dev)                # previous vertex position
    # The rc rule's value of the previous vertex: bool "rough", or its lobe width (footprint criterion),
    # with the footprint criterion's ray cone: width at the previous vertex and spread leaving it.
    fp = rule.footprint
    prev_rough = torch.zeros(n_lanes, dtype=torch.float32 if fp else torch.bool, device=dev)
    prev_w = torch.zeros(n_lanes, device=dev) if fp else None
    prev_s = torch.full((n_lanes,), float(rule.pixel_angle), device=dev) if fp else None
    prev_pdf = torch.zeros(n_lanes, device=dev)                 # pdf of the last BSDF sample
    prev_delta = torch.ones(n_lanes, dtype=torch.bool, device=dev)
    pipe = ctx.pipeline
    # scene.features: every vertex rough and reconnection always applies -> rc = 2 on every path,
    # nothing to replay (skips the pass and its host sync).
    replay = hybrid is False or pipe is None or pipe.random_replay or not (thr < 1.0) or fp
    max_sc = int(torch.where(ok, n_scatter, torch.zeros_like(n_scatter)).max()) if replay and n_lanes > 0 else 0
    for b in range(max_sc):
        # The lanes that still scatter (one compaction per replayed vertex); BSDF sampling with the
        # bounce engine's step and the source's uniforms of vertex b.
        idx = torch.nonzero(ok & (n_scatter > b)).flatten()
        if idx.numel() == 0:
            break
        last = None   # a replayed escape's last ray must leave the scene
        if escape is not None:
            last = escape.index_select(0, idx) & (n_scatter.index_select(0, idx) == b + 1)
        # With the footprint criterion the ray cone travels with the replayed vertices.
        cone = (rule, prev_w.index_select(0, idx), prev_s.index_select(0, idx), dst.depth.index_select(0, idx),
                b == 0) if fp else None
        # The replay stage (ctx.stages: eager, or one compiled graph with its ray query inside)
        weight, p_b, rough, pdf, delta, ok_b, prim_b, bary_b, wo_b, w_b, s_b = ctx.stages.replay_vertex(
            ctx, prim.index_select(0, idx), bary.index_select(0, idx), wo.index_select(0, idx),
            ps.key.index_select(0, idx), b, prev_rough.index_select(0, idx), prev_p.index_select(0, idx), last,
            hybrid, thr, dist, cone=cone)
        if fp:
            prev_w.index_copy_(0, idx, w_b)
            prev_s.index_copy_(0, idx, s_b)
        beta.index_copy_(0, idx, beta.index_select(0, idx) * weight)
        prev_p.index_copy_(0, idx, p_b)
        prev_rough.index_copy_(0, idx, rough)
        prev_pdf.index_copy_(0, idx, pdf)
        prev_delta.index_copy_(0, idx, delta)
        ok.index_copy_(0, idx, ok_b)
        prim.index_copy_(0, idx, prim_b)
        bary.index_copy_(0, idx, bary_b)
        wo.index_copy_(0, idx, wo_b)

    f = torch.zeros(n_lanes, 3, device=dev)
    jac = torch.zeros(n_lanes, device=dev)
    out = ps.clone()
    # ---- Reconnection x'_k -> x_r ----------------------------------------------------------------
    if ctx.stages.on and n_lanes > 1:
        # Compiled: the reconnection graph runs on every lane with the reconnecting ones as its mask (fixed
        # shape; the masked lanes trace nothing), so that the ~30 row gathers of its arguments and the scatters
        # of its results into the lanes are not made: most lanes reconnect (docs/performance.md).
        a = ok & use_rc
        # (prim.clamp_min(0): a lane whose replayed ray missed holds no triangle; its results are dropped below)
        fa, ja, ga, pk, pr, geo = ctx.stages.reconnect(ctx, ps, prim.clamp_min(0), bary, wo, beta, prev_p, prev_rough,
                                                       hybrid, p_env, deltas, rule, (prev_w, prev_s, dst.depth) if fp else None,
                                                       mask=a)
        f = torch.where(a.unsqueeze(-1), fa, f)
        jac = torch.where(a, ja, jac)
        ok = torch.where(a, ga, ok)
        out.jac_pk, out.jac_pr, out.jac_geo = (torch.where(a, x, y) for x, y in ((pk, out.jac_pk), (pr, out.jac_pr),
                                                                                  (geo, out.jac_geo)))
    elif (a := torch.nonzero(ok & use_rc).flatten()).numel() > 0:
        # The reconnection stage (ctx.stages: eager, or one compiled graph with its visibility ray inside);
        # with the footprint criterion, the offset path's cone at x'_{k-1}.
        fpa = (take(prev_w, a), take(prev_s, a), take(dst.depth, a)) if fp else None
        fa, ja, ga, pk, pr, geo = ctx.stages.reconnect(ctx, ps[a], take(prim, a), take(bary, a), take(wo, a), take(beta, a),
                                                       take(prev_p, a), take(prev_rough, a), hybrid, p_env, deltas, rule, fpa)
        put_(f, a, fa), put_(jac, a, ja), put_(ok, a, ga)
        put_(out.jac_pk, a, pk), put_(out.jac_pr, a, pr), put_(out.jac_geo, a, geo)
    # ---- Random replay to the end of the path ----------------------------------------------------
    r = torch.nonzero(ok & ~use_rc).flatten() if replay else ok.new_zeros(0, dtype=torch.int64)
    if r.numel() > 0:
        fpr = (take(prev_w, r), take(prev_s, r), take(dst.depth, r)) if fp else None
        # The path's end (ctx.stages: eager, or one compiled graph with its shadow rays inside)
        fr, gr = ctx.stages.replay_end(ctx, ps[r], take(prim, r), take(bary, r), take(wo, r), take(beta, r),
                                       take(prev_p, r), take(prev_rough, r), take(prev_pdf, r), take(prev_delta, r),
                                       hybrid, p_env, deltas, rule, fpr)
        put_(f, r, fr), put_(jac, r, torch.ones_like(fr[:, 0])), put_(ok, r, gr)

    # ---- Guards: J <= 0 / non-finite, integrand non-finite, Jacobian-ratio rejection -------------
    ok = ok & jacobian_valid(jac, rule.jacobian_reject) & torch.isfinite(f).all(-1)
    if guards is not None:
        guards.add("shift.nonfinite", (~torch.isfinite(f).all(-1) | ~torch.isfinite(jac)).sum())
    f = torch.where(ok.unsqueeze(-1), finite_or_zero(f), torch.zeros_like(f))
    jac = torch.where(ok, finite_or_zero(jac), torch.zeros_like(jac))
    return ShiftResult(f=f, jac=jac, valid=ok, sample=out)


def _replay_vertex(ctx, prim, bary, wo, key, depth, prev_rough, prev_p, last, hybrid: bool, thr: float, dist: float,
                   scene_id: int | None = None, cone=None):
    """One replayed scattering x'_b -> x'_{b+1} of the lanes given (vertex ``depth`` = b, hit ``prim`` /
    ``bary``, viewer direction ``wo``, the source's RNG ``key``; ``prev_rough`` / ``prev_p`` of x'_{b-1}, the
    rc rule's value there; ``last``: lanes whose ray must escape, or None): BSDF sampling with the bounce
    engine's step and the source's uniforms of vertex b, the invertibility check and the continuation ray,
    fixed shape. ``cone``: None for the roughness rule (``thr``, ``dist``), or, for the footprint
    criterion, ``(rule, w_prev, s_prev, depth1, first)``: the rule, the ray cone's width and spread at
    x'_{b-1}, x'_1's camera distance and whether this vertex is x'_1 (docs/algorithm.md 4.1).

    Returns ``(weight, p, rough, pdf, delta, ok, prim, bary, wo, w, s)``: the sample's weight and pdf,
    x'_b's position and rc value, the lobe's delta flag, whether the lane goes on, the next hit and viewer
    direction (``prim`` kept where the ray missed), and the cone at x'_b (None without ``cone``).

    The ``replay_vertex`` stage of ``ctx.stages`` (integrators/compiled.py). Eager (``scene_id`` None)
    it calls the context's stages and intersector; compiled, the plain :mod:`.bounce` functions and the
    ``torch_restcv::intersect`` op, so that the vertex is one graph (the same arithmetic; at b = 0 the
    graph evaluates the invertibility check that eager skips, which is False there: the rc value of
    the vertex before x'_1 is False / 0 on every lane).
    """
    st = ctx.stages if scene_id is None else _bounce   # the bounce stages, eager or compiled (RenderConfig.compile)
    v = st.shade(ctx, st.interaction(ctx, prim, bary), wo)
    si = v.si
    bs, d_new = st.sample_bsdf(v, key, depth)
    rule = None if cone is None else cone[0]
    rough = rough_vertex(v.bsdf, thr, bs.delta) if rule is None else rc_vertex(rule, v.bsdf, bs.delta)
    good = bs.valid & (max_component(bs.weight) > 0)
    if hybrid and (scene_id is not None or depth >= 1):  # non-invertible: (x'_b, x'_{b+1}) would be an earlier rc edge
        if rule is None:
            good = good & ~is_connectable(prev_rough, rough, prev_p, si.p, dist)
        else:
            good = good & ~rc_edge(rule, prev_rough, cone[1], rough, prev_p, si.p)
    w_b = s_b = None
    if rule is not None:   # the cone at x'_b, and its spread leaving it
        w_b = footprint_at(cone[1], cone[2], si.p, prev_p, cone[4], cone[3], rule.pixel_angle)
        s_b = cone[2] + rough
    # Fixed shape: lanes that failed trace nothing (tmax = -1 reads as a miss).
    tmax = torch.where(good, torch.full_like(bs.pdf, float("inf")), torch.full_like(bs.pdf, -1.0))
    o = offset_ray_origin(si.p, si.ng, d_new)
    if scene_id is None:
        hit = ctx.intersector.intersect(o, d_new, tmax)
    else:
        from ..accel.ops import intersect

        hit = intersect(scene_id, o, d_new, tmax)
    arrived = hit.valid
    if last is not None:
        arrived = torch.where(last, ~hit.valid, hit.valid)
    return (bs.weight, si.p, rough, bs.pdf, bs.delta, good & arrived, torch.where(hit.valid, hit.prim, prim), hit.bary,
            -d_new, w_b, s_b)


def _reconnect(ctx, ps: PathSample, prim, bary, wo, beta, prev_p, prev_rough, hybrid: bool, p_env: float,
               deltas: bool, rule: RcRule, fps=None, scene_id: int | None = None, mask: torch.Tensor | None = None):
    """Reconnect x'_k (hit ``prim``/``bary``, viewer direction ``wo``) to the rc vertex x_r of ``ps``.

    ``p_env`` > 0: NEE samples the environment with that probability (environment rc vertices, the
    area lights' densities scaled by 1 - p_env). ``deltas``: samples may end at delta lights.
    ``rule``: the rc rule; ``fps``: with the footprint
    criterion, (cone width at x'_{k-1}, spread leaving it, camera distance of x'_1). ``mask`` (N,) bool: the lanes
    to reconnect (the others trace no ray and come out not ``good``; None: all).

    The ``reconnect`` stage of ``ctx.stages`` (integrators/compiled.py).
    Eager (``scene_id`` None) it calls the context's interaction stage and ``shadow_test``; compiled
    (``scene_id``: the intersector's id) the plain :func:`.bounce.interaction` and the
    ``torch_restcv::occluded`` op, so that the whole reconnection, visibility ray included, is one graph
    (the same arithmetic)."""
    interaction = ctx.stages.interaction if scene_id is None else _bounce.interaction
    xk = interaction(ctx, prim, bary)
    bsdf_k = ctx.materials.at(xk, in_range=True)
    at_end = ps.rc == ps.n
    delta_r = ps.delta_end & at_end if deltas else None
    # A delta light as x_r: rc_prim is the light's index, not a triangle (any triangle stands in).
    rc_prim = ps.rc_prim if delta_r is None else torch.where(delta_r, torch.zeros_like(ps.rc_prim), ps.rc_prim)
    xr = interaction(ctx, rc_prim, ps.rc_bary)
    wk, d2, cos_r, geo = reconnection_geometry(xk.p, xr.p, xr.ng)   # w'_k: x'_k -> x_r
    # Connectability of (x'_k, x_r) and invertibility of the prefix (no earlier rc edge).
    rough_k = rc_vertex(rule, bsdf_k)
    w_k = None
    rough_r = torch.ones_like(rough_k)
    if fps is not None:   # the offset path's cone at x'_k, and the lobe width of x_r (an emitter end: 1)
        w_k = footprint_at(fps[0], fps[1], xk.p, prev_p, ps.rc == 2, fps[2], rule.pixel_angle)
        bsdf_r = ctx.materials.at(xr, in_range=True)
        rough_r = torch.where(at_end, rough_r, lobe_width(bsdf_r))
    connect = (d2 > 0) & rc_edge(rule, rough_k, w_k, rough_r, xk.p, xr.p)
    env_r = None
    if p_env > 0:
        # x_r is the environment: the direction rc_wi from any x'_k, an infinite edge (connectable when
        # x'_k is rough), G = 1; its "point" for the shadow ray lies outside the scene.
        env_r = ps.env_end & at_end
        e = env_r.unsqueeze(-1)
        wk = torch.where(e, ps.rc_wi, wk)
        connect = torch.where(env_r, rc_edge_to_direction(rough_k), connect)
        cos_r = torch.where(env_r, -torch.ones_like(cos_r), cos_r)
        geo = torch.where(env_r, torch.ones_like(geo), geo)
        p_end = torch.where(e, ctx.environment.far_point(xk.p, wk), xr.p)
        n_end = torch.where(e, -wk, xr.ng)
    else:
        p_end, n_end = xr.p, xr.ng
    if delta_r is not None:
        # x_r is the source's delta light, connected to x'_k: its direction and Li from x'_k; the
        # edge obeys the rc rule like any other (a directional light's is infinitely long).
        ds = ctx.delta_lights.connect(xk.p, torch.where(delta_r, ps.rc_prim, torch.zeros_like(ps.rc_prim)))
        e = delta_r.unsqueeze(-1)
        wk = torch.where(e, ds.wi, wk)
        connect = torch.where(delta_r, rc_edge(rule, rough_k, w_k, torch.ones_like(rough_k), xk.p, ds.q), connect)
        geo = torch.where(delta_r, torch.ones_like(geo), geo)
        p_end, n_end = torch.where(e, ds.q, p_end), torch.where(e, -ds.wi, n_end)
    good = connect
    if hybrid:
        good = good & ~((ps.rc >= 3) & rc_edge(rule, prev_rough, None if fps is None else fps[0], rough_k, prev_p, xk.p))
    # BSDF at x'_k towards x_r.
    f_k, p_bk = _eval(bsdf_k, xk.ns, wo, wk)
    good = good & (max_component(f_k) > 0) & (p_bk > 0)
    # Case r = n: x_r is the emitter vertex (NEE or BSDF hit): f_k Le / (p_bsdf + p_light), balance heuristic.
    emits = -cos_r > 0
    Le = torch.where(emits.unsqueeze(-1), xr.emission, torch.zeros_like(xr.emission))
    p_l = ctx.emitters.pdf_area(rc_prim, ps.rc_bary) * d2 / (-cos_r).clamp_min(1e-12)
    if env_r is not None:
        p_l = p_l * (1.0 - p_env)
        # The direction's NEE density is the source's (it does not depend on x'_k).
        Le = torch.where(env_r.unsqueeze(-1), ctx.environment.eval(wk), Le)
        p_l = torch.where(env_r, ps.light_pdf, p_l)
    f_end = f_k * Le / (p_l + p_bk).clamp_min(1e-30).unsqueeze(-1)
    pk_end = torch.where(ps.nee_end, p_l, p_bk)
    if delta_r is not None:   # f Li / p_select, no MIS; no density: J = 1
        Le = torch.where(delta_r.unsqueeze(-1), ds.Li, Le)
        f_end = torch.where(delta_r.unsqueeze(-1), f_k * ds.Li / ds.pdf_select.unsqueeze(-1), f_end)
        pk_end = torch.where(delta_r, torch.ones_like(pk_end), pk_end)
    # Case r < n: BSDF at x_r from the new incoming direction, towards the cached rc_wi.
    if ctx.pipeline.path_reuse:
        if fps is None:   # (the footprint criterion looked it up above)
            bsdf_r = ctx.materials.at(xr, in_range=True)
        f_r, p_br = _eval(bsdf_r, xr.ns, -wk, ps.rc_wi)
        nee_next = ps.nee_end & (ps.n == ps.rc + 1)
        hit_next = ~ps.nee_end & (ps.n == ps.rc + 1)
        lp = ps.light_pdf
        w_nee = lp / (lp + p_br).clamp_min(1e-30)
        if deltas:   # NEE to a delta light from x_r: no MIS (its light_pdf is 0)
            w_nee = torch.where(ps.delta_end, torch.ones_like(w_nee), w_nee)
        fac_r = torch.where(nee_next.unsqueeze(-1), f_r * ps.rc_L * w_nee.unsqueeze(-1),
                            torch.where(hit_next.unsqueeze(-1), f_r * ps.rc_L / (p_br + lp).clamp_min(1e-30).unsqueeze(-1),
                                        f_r * ps.rc_L / p_br.clamp_min(1e-30).unsqueeze(-1)))
        f_mid = f_k / p_bk.clamp_min(1e-30).unsqueeze(-1) * fac_r
        j_r = torch.where(nee_next, torch.ones_like(p_br), p_br / ps.jac_pr)
        good_mid = (max_component(f_r) > 0) & (nee_next | (p_br > 0))
    else:  # scene.features: max_depth <= 2, so r = n on every path (no suffix after x_r)
        p_br, f_mid, j_r = torch.zeros_like(p_bk), torch.zeros_like(f_end), torch.ones_like(p_bk)
        good_mid = torch.zeros_like(at_end)
    # Jacobian (docs/algorithm.md 4.1) and integrand.
    pk = torch.where(at_end, pk_end, p_bk)
    jac = geo / ps.jac_geo * pk / ps.jac_pk * torch.where(at_end, torch.ones_like(j_r), j_r)
    f = beta * torch.where(at_end.unsqueeze(-1), f_end, f_mid)
    good = good & torch.where(at_end, max_component(Le) > 0, good_mid)
    if mask is not None:
        good = good & mask
    # Visibility of the reconnection edge (always evaluated, only where it can matter).
    if scene_id is None:
        good = shadow_test(ctx, xk.p, xk.ng, p_end, n_end, good)
    else:
        from ..accel.ops import visible

        good = visible(scene_id, xk.p, xk.ng, p_end, n_end, good)
    pr = torch.where(at_end, ps.jac_pr, p_br)
    return f, jac, good, pk, pr, geo


def _replay_end(ctx, ps: PathSample, prim, bary, wo, beta, prev_p, prev_rough, prev_pdf, prev_delta,
                hybrid: bool, p_env: float, deltas: bool, rule: RcRule, fps=None, scene_id: int | None = None):
    """Finish a fully replayed path: emitter hit at x'_n, or NEE from x'_{n-1} (same uniforms).

    Both ends are evaluated on every lane (fixed shape, the bounce engine's steps) and picked by
    ``ps.nee_end``; with environment NEE (``p_env`` > 0) a BSDF-sampled environment end is the escaped
    ray's radiance (``wo`` is then minus its direction) with its balance weight; with ``deltas`` a
    delta-light end is NEE to the delta light the source's uniform picks (no MIS). ``rule`` and
    ``fps`` as in :func:`_reconnect` (here the cone at x'_{last-1}).

    The ``replay_end`` stage of ``ctx.stages`` (integrators/compiled.py). Eager (``scene_id`` None) it calls the
    context's stages and ``shadow_test``; compiled, the plain :mod:`.bounce` functions and the
    ``torch_restcv::occluded`` op, so that the path's end, its shadow rays included, is one graph (the same
    arithmetic).
    """
    st = ctx.stages if scene_id is None else _bounce   # the bounce stages, eager or compiled (RenderConfig.compile)

    def visible(p, ng, q, nq, mask):
        if scene_id is None:
            return shadow_test(ctx, p, ng, q, nq, mask)
        from ..accel.ops import visible as visible_op

        return visible_op(scene_id, p, ng, q, nq, mask)

    w_prev = None if fps is None else fps[0]
    si = st.interaction(ctx, prim, bary)
    v = st.shade(ctx, si, wo)
    # BSDF-sampled emitter hit at x'_n: Le times the balance weight against light sampling.
    ev = st.emitter_hit(ctx, si, wo, prev_p, prev_pdf, prev_delta, None, p_env)
    f_hit = beta * ev.Le * ev.w.unsqueeze(-1)
    g_hit = ev.emits
    if hybrid:  # the edge (x'_{n-1}, x'_n) must not be an rc edge
        g_hit = g_hit & ~rc_edge(rule, prev_rough, w_prev, torch.ones_like(prev_rough), prev_p, si.p)
    if p_env > 0:
        # Escape: the edge to a direction is an rc edge exactly when x'_{n-1} is rough (infinite length).
        Le_env, w_env = environment_hit(ctx, -wo, prev_pdf, prev_delta, p_env)
        g_env = max_component(Le_env) > 0
        if hybrid:
            g_env = g_env & ~rc_edge_to_direction(prev_rough)
        f_hit = torch.where(ps.env_end.unsqueeze(-1), beta * Le_env * w_env.unsqueeze(-1), f_hit)
        g_hit = torch.where(ps.env_end, g_env, g_hit)
    # NEE from x'_{n-1} with the source's light uniforms of vertex n - 2.
    area_nee = ps.nee_end & ~ps.delta_end if deltas else ps.nee_end
    es = st.sample_emitter(ctx, v, ps.key, (ps.n - 2).clamp_min(0), area_nee, p_env)
    g_nee = es.ok
    if hybrid:   # no rc edge on the path: neither (x'_{n-2}, x'_{n-1}) nor the edge to the light
        rough = rc_vertex(rule, v.bsdf)
        # The cone at x'_{n-1} (x'_1 when n = 2) for the edge to the light.
        w_cur = None if fps is None else footprint_at(w_prev, fps[1], si.p, prev_p, ps.n == 2, fps[2], rule.pixel_angle)
        no_rc = ~((ps.n >= 3) & rc_edge(rule, prev_rough, w_prev, rough, prev_p, si.p))
        g_nee = g_nee & no_rc & ~rc_edge(rule, rough, w_cur, torch.ones_like(rough), si.p, es.ls.p)
    g_nee = visible(si.p, si.ng, es.ls.p, es.ls.n, g_nee)
    f_nee = beta * es.value()
    if deltas:
        ds = sample_delta_light(ctx, v, ps.key, (ps.n - 2).clamp_min(0), ps.delta_end)
        g_delta = ds.ok
        if hybrid:
            g_delta = g_delta & no_rc & ~rc_edge(rule, rough, w_cur, torch.ones_like(rough), si.p, ds.ls.p)
        g_delta = visible(si.p, si.ng, ds.ls.p, ds.ls.n, g_delta)
        f_nee = torch.where(ps.delta_end.unsqueeze(-1), beta * delta_light_value(ds, g_delta), f_nee)
        g_nee = torch.where(ps.delta_end, g_delta, g_nee)
    nee = ps.nee_end
    return torch.where(nee.unsqueeze(-1), f_nee, f_hit), torch.where(nee, g_nee, g_hit)


def shift(path_samples: PathSample, dst_vertices: PrimaryHits, ctx, rule: RcRule | None = None):
    """``shift(path_samples, dst_vertices) -> (integrand_rgb (N, 3), jacobian (N,), valid (N,))``.

    The shifted integrand f_dst(T(y)) in primary sample space and |J| of T; failures give
    (0, 0, False). ``rule`` defaults to the hybrid shift with the release's thresholds.
    """
    res = shift_paths(ctx, path_samples, dst_vertices, rule or RcRule())
    return res.f, res.jac, res.valid
