"""Volumetric path tracer: ``method: pt`` on scenes with participating media (Mitsuba 3's ``volpath``).

:class:`~.pt.PathTracing` uses it instead of :class:`~.path.PathTracer` only when the scene has media
(``ctx.media``); scenes without media never import this module, so their frames are unchanged.

Semantics, as Mitsuba 3's ``volpath`` (``src/integrators/volpath.cpp``):

* Each lane carries its current medium (-1: vacuum): the sensor's at the camera; crossing a
  shape that declares ``interior`` / ``exterior`` media switches to ``exterior`` when the ray leaves
  along the geometric normal (d . n_g > 0), else to ``interior`` (``MediaContext.crossing``).
* A ray segment inside a medium samples a free flight (:func:`~torch_restcv.media.free_flight`:
  the exact exponential in homogeneous media, spectral delta tracking against the majorant in
  heterogeneous ones). A real collision is a scattering vertex (``beta *= sigma_s T / pdf``); the
  phase function continues the path (weight 1).
* ``null`` surfaces are index-matched boundaries: the path crosses them without a vertex (no
  depth increment, no emitter sampling there, the MIS state of the last real vertex kept), and so
  do shadow rays. Every other surface is a vertex, as in ``pt``.
* ``max_depth`` counts real vertices (medium collisions and non-null surfaces) as Mitsuba's
  ``depth``: emission reached after ``depth`` vertices counts while ``depth < max_depth``, emitter
  sampling at a vertex needs ``depth + 1 < max_depth`` (1: emitters seen directly, attenuated by the
  media; 2: single scattering, ...).
* Emitter sampling (NEE) at medium vertices (if the medium's ``sample_emitters``) and at non-delta
  surface vertices: the shadow ray's transmittance is the product over its segments of
  :func:`~torch_restcv.media.transmittance` (exact in homogeneous media, ratio tracking in
  heterogeneous ones), passing null surfaces (updating the medium) and 0 at any other surface.
* MIS with the power heuristic, w_a = p_a^2 / (p_a^2 + p_b^2), between emitter sampling (p_l in solid
  angle from the last real vertex) and phase / BSDF sampling (p_b). Emission reached directly from
  the camera or after a delta lobe (or a medium vertex without emitter sampling) has weight 1.
  Delta lights (point, spot, directional) take NEE only (weight 1).
* Russian roulette after a real vertex once ``depth > rr_depth``, survival
  q = min(max(beta) eta^2, 0.95) (Mitsuba applies the test at every loop iteration, null crossings
  included; once per vertex is the same estimator with fewer random decisions).
* ``hide_emitters``: emitters (area and environment) reached before the first real vertex are not
  counted, and area emitters on that first stretch are passed through.

Free-flight sampling differs from Mitsuba's in how the RGB channels share one distance (spectral
MIS over the channels; Mitsuba picks one channel per path and weighs by that channel's density):
both are unbiased for the same integral, so images agree in expectation.

Random numbers: the lane's stream ``key(pixel, sample)`` with the loop iteration ``it`` as the
vertex slot (every live lane advances one segment per iteration): the light sample at
``LIGHT_SELECT``, the phase / BSDF sample at ``BSDF_LOBE``, roulette at ``RR``, the homogeneous
free flight at ``EXTRA0``/``EXTRA1``, delta-light choice at ``EXTRA5``; the tracking estimators
draw from sub-streams hashed from slots ``EXTRA2`` (free flight), ``EXTRA3`` / ``EXTRA4`` (shadow
rays of NEE / delta NEE).
"""
from __future__ import annotations

import time

import torch

from ..accel import Hit, offset_ray_origin
from ..accel.embree import SHADOW_EPS
from ..media import free_flight, phase_pdf, sample_phase, transmittance
from ..numerics import GuardStats, finite_or_zero
from ..sampling import Dim, Sampler
from ..sampling.rng import mix32
from ..tracing.bounce import env_select_prob, sample_bsdf, sample_delta_light, sample_emitter, sample_light, shade
from ..vecmath import dot, length_squared, max_component, unit
from .path import PathOutput

__all__ = ["VolPathTracer", "power_heuristic"]


def power_heuristic(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N,) a^2 / (a^2 + b^2) (Mitsuba volpath's ``mis_weight``; 0 where both are 0)."""
    a2, b2 = a * a, b * b
    return a2 / (a2 + b2).clamp_min(1e-38)


def _substream(key: torch.Tensor, it: int, tag: int) -> torch.Tensor:
    """(N,) stream key of the estimator that owns slot ``tag`` of vertex slot ``it``."""
    return mix32(mix32(key ^ ((it * int(Dim.STRIDE) + tag) & 0xFFFFFFFF)) ^ 0x5BD1E995)


class VolPathTracer:
    """Wavefront volumetric path tracer (see module docstring); the interface of :class:`~.path.PathTracer`.

    Args:
        ctx: the scene context (with ``ctx.media``: :class:`~torch_restcv.media.MediaContext`).
        max_depth: Mitsuba's max_depth (-1: unbounded, capped at ``HARD_MAX_DEPTH`` vertices).
        rr_depth: roulette once ``depth > rr_depth``; russian_roulette: enable it.
        hide_emitters: Mitsuba's ``hide_emitters``.
    """

    HARD_MAX_DEPTH = 1024
    #: Loop iterations (segments: vertices and null crossings) after which a path is cut.
    MAX_SEGMENTS = 4096

    def __init__(self, ctx, max_depth: int, rr_depth: int = 5, russian_roulette: bool = True,
                 hide_emitters: bool = False):
        self.ctx = ctx
        self.max_depth = self.HARD_MAX_DEPTH if max_depth < 0 else int(max_depth)
        self.rr_depth = int(rr_depth) if russian_roulette else None
        self.hide_emitters = bool(hide_emitters)

    # ---- shadow rays ---------------------------------------------------------------------------
    def shadow_transmittance(self, p: torch.Tensor, n_p: torch.Tensor | None, q: torch.Tensor, nq: torch.Tensor,
                             medium: torch.Tensor, key: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(N, 3) transmittance estimate of the segment p -> q on lanes ``mask`` (0 elsewhere).

        ``n_p``: the geometric normal at a surface point p (None: p is a medium point, no offset);
        ``medium`` (N,): the medium the segment starts in. Null surfaces are crossed (switching the
        medium), any other surface blocks.
        """
        ctx, media = self.ctx, self.ctx.media
        d = unit(q - p)
        o = p if n_p is None else offset_ray_origin(p, n_p, d)
        end = offset_ray_origin(q, nq, -d)
        d = unit(end - o)
        tr = mask.to(p.dtype).unsqueeze(-1).expand(-1, 3).clone()
        idx = torch.nonzero(mask).flatten()
        med = medium.clone()
        for seg in range(self.MAX_SEGMENTS):
            if idx.numel() == 0:
                break
            oi, di, ei = o.index_select(0, idx), d.index_select(0, idx), end.index_select(0, idx)
            remaining = dot(ei - oi, di) * (1.0 - SHADOW_EPS)
            t0 = time.perf_counter()
            hit = ctx.intersector.intersect(oi, di, remaining)
            ctx.timed("pt.media.shadow", t0)
            seg_len = torch.where(hit.valid, hit.t, remaining).clamp_min(0.0)
            mi = med.index_select(0, idx)
            tri = tr.index_select(0, idx)
            ki = mix32(key.index_select(0, idx) + seg)
            for k, medium_k in enumerate(media.media):
                sel = torch.nonzero(mi == k).flatten()
                if sel.numel():
                    t_k = transmittance(medium_k, oi.index_select(0, sel), di.index_select(0, sel),
                                        seg_len.index_select(0, sel), ki.index_select(0, sel))
                    tri.index_copy_(0, sel, tri.index_select(0, sel) * t_k)
            prim = torch.where(hit.valid, hit.prim, torch.zeros_like(hit.prim))
            crosses = hit.valid & media.tri_null.index_select(0, prim)
            tri = tri * (~hit.valid | crosses).to(tri.dtype).unsqueeze(-1)     # any other surface blocks
            tr.index_copy_(0, idx, tri)
            go = torch.nonzero(crosses & (tri.amax(-1) > 0)).flatten()
            if go.numel() == 0:
                break
            gi = idx.index_select(0, go)
            si = ctx.geometry.interaction(Hit(t=hit.t[go], prim=prim[go], bary=hit.bary[go], valid=None))
            dg = di.index_select(0, go)
            med.index_copy_(0, gi, media.crossing(si.prim, si.ng, dg, mi.index_select(0, go)))
            o = o.index_copy(0, gi, offset_ray_origin(si.p, si.ng, dg))
            idx = gi
        return tr

    # ---- the wavefront ---------------------------------------------------------------------------
    def trace(self, o: torch.Tensor, d: torch.Tensor, hit: Hit, pixel: torch.Tensor, sample,
              sampler: Sampler, guards: GuardStats) -> PathOutput:
        """Trace paths whose camera rays (o, d) (N, 3) hit ``hit``; returns their radiance (N, 3)."""
        ctx, media = self.ctx, self.ctx.media
        n, dev = o.shape[0], o.device
        L = torch.zeros(n, 3, device=dev)
        if n == 0 or self.max_depth == 0:
            return PathOutput(L)
        f32 = torch.float32
        lane = torch.arange(n, device=dev)
        key = sampler.key(pixel, sample).expand(n)
        o, d = o.to(f32), d.to(f32)
        beta = torch.ones(n, 3, device=dev)
        eta = torch.ones(n, device=dev)
        medium = torch.full((n,), media.camera, dtype=torch.int64, device=dev)
        depth = torch.zeros(n, dtype=torch.int64, device=dev)
        last_p = o.clone()
        last_pdf = torch.ones(n, device=dev)
        specular = torch.ones(n, dtype=torch.bool, device=dev)       # camera: emission counts with weight 1
        env = ctx.environment
        p_env = env_select_prob(ctx, True)
        has_lights = ctx.emitters.num_emitters > 0 or p_env > 0
        deltas = ctx.delta_lights

        def add(rows: torch.Tensor, c: torch.Tensor, site: str) -> None:
            L.index_add_(0, rows, finite_or_zero(c, guards, site))

        for it in range(self.MAX_SEGMENTS):
            if it > 0:
                t0 = time.perf_counter()
                hit = ctx.intersector.intersect(o, d)
                ctx.timed("pt.intersect", t0)
            t_surf = torch.where(hit.valid, hit.t, torch.full_like(hit.t, float("inf")))

            # ---- Free flight in the lane's medium ------------------------------------------------
            scattered = torch.zeros(len(lane), dtype=torch.bool, device=dev)
            t_med = t_surf.clone()
            for k, medium_k in enumerate(media.media):
                sel = torch.nonzero(medium == k).flatten()
                if sel.numel() == 0:
                    continue
                ks = key.index_select(0, sel)
                u = Sampler.uniform(ks, it, Dim.EXTRA0, 2)
                sc, tk, w = free_flight(medium_k, o.index_select(0, sel), d.index_select(0, sel),
                                        t_surf.index_select(0, sel), u, _substream(ks, it, Dim.EXTRA2),
                                        beta.index_select(0, sel))
                scattered.index_copy_(0, sel, sc)
                t_med.index_copy_(0, sel, tk)
                beta.index_copy_(0, sel, finite_or_zero(beta.index_select(0, sel) * w, guards, "pt.media.free_flight"))

            alive = max_component(beta) > 0
            new_o, new_d = o.clone(), d.clone()
            real = torch.zeros_like(alive)                    # a real vertex was made this iteration

            # ---- Medium vertices -----------------------------------------------------------------
            depth_m = depth + scattered.to(depth.dtype)
            mv = torch.nonzero(scattered & alive & (depth_m < self.max_depth)).flatten()
            alive = alive & ~(scattered & (depth_m >= self.max_depth))
            if mv.numel():
                x = o.index_select(0, mv) + t_med.index_select(0, mv).unsqueeze(-1) * d.index_select(0, mv)
                wi = -d.index_select(0, mv)
                mk = medium.index_select(0, mv)
                g, iso = media.g.index_select(0, mk), media.isotropic.index_select(0, mk)
                km = key.index_select(0, mv)
                bm = beta.index_select(0, mv)
                nee = media.sample_emitters.index_select(0, mk)
                if has_lights:
                    u = Sampler.uniform(km, it, Dim.LIGHT_SELECT, 3)
                    ls, wl, dist2, cos_l, pdf_l = sample_light(ctx, x, u, p_env)
                    ph = phase_pdf(wi, wl, g)
                    ok = nee & (cos_l > 0) & (dist2 > 0) & (pdf_l > 0)
                    tr = self.shadow_transmittance(x, None, ls.p, ls.n, mk, _substream(km, it, Dim.EXTRA3), ok)
                    c = ls.radiance * (ph * power_heuristic(pdf_l, ph) / pdf_l.clamp_min(1e-30)).unsqueeze(-1)
                    add(lane.index_select(0, mv), bm * tr * torch.where(ok.unsqueeze(-1), c, torch.zeros_like(c)),
                        "pt.media.nee")
                if deltas is not None:
                    ds = deltas.sample(x, Sampler.uniform(km, it, Dim.EXTRA5, 1)[:, 0])
                    ok = nee & (max_component(ds.Li) > 0)
                    tr = self.shadow_transmittance(x, None, ds.q, -ds.wi, mk, _substream(km, it, Dim.EXTRA4), ok)
                    c = ds.Li * (phase_pdf(wi, ds.wi, g) / ds.pdf_select).unsqueeze(-1)
                    add(lane.index_select(0, mv), bm * tr * torch.where(ok.unsqueeze(-1), c, torch.zeros_like(c)),
                        "pt.media.delta_nee")
                wo, pdf = sample_phase(wi, g, iso, Sampler.uniform(km, it, Dim.BSDF_U, 2))
                new_o.index_copy_(0, mv, x)
                new_d.index_copy_(0, mv, wo)
                last_p.index_copy_(0, mv, x)
                last_pdf.index_copy_(0, mv, pdf)
                specular.index_copy_(0, mv, ~nee)
                depth.index_copy_(0, mv, depth_m.index_select(0, mv))
                real.index_fill_(0, mv, True)

            # ---- Escapes: the environment --------------------------------------------------------
            if env is not None:
                ev = torch.nonzero(~scattered & ~hit.valid & alive).flatten()
                if ev.numel():
                    de = d.index_select(0, ev)
                    Le = env.eval(de)
                    w = torch.ones_like(Le[:, 0])
                    if p_env > 0:
                        w = torch.where(specular.index_select(0, ev), w,
                                        power_heuristic(last_pdf.index_select(0, ev), p_env * env.pdf(de)))
                    if self.hide_emitters:
                        w = w * (depth.index_select(0, ev) > 0).to(w.dtype)
                    add(lane.index_select(0, ev), beta.index_select(0, ev) * Le * w.unsqueeze(-1), "pt.environment")
            alive = alive & (scattered | hit.valid)

            # ---- Surface interactions ------------------------------------------------------------
            sv = torch.nonzero(~scattered & hit.valid & alive).flatten()
            if sv.numel():
                si = ctx.geometry.interaction(Hit(t=hit.t[sv], prim=hit.prim[sv], bary=hit.bary[sv], valid=None))
                dv = d.index_select(0, sv)
                wo_world = -dv
                bs_beta = beta.index_select(0, sv)
                dep = depth.index_select(0, sv)
                spec = specular.index_select(0, sv)
                mk = medium.index_select(0, sv)
                if ctx.geometry.has_emitters:
                    cos_l = dot(si.ng, wo_world)
                    emits = (cos_l > 0) & (max_component(si.emission) > 0)
                    pdf_l = ctx.emitters.pdf_area(si.prim, si.bary) * length_squared(si.p - last_p.index_select(0, sv)) \
                        / cos_l.clamp_min(1e-12) * (1.0 - p_env)
                    w = torch.where(spec, torch.ones_like(pdf_l), power_heuristic(last_pdf.index_select(0, sv), pdf_l))
                    if self.hide_emitters:
                        w = w * (dep > 0).to(w.dtype)
                    add(lane.index_select(0, sv), bs_beta * si.emission * (w * emits.to(w.dtype)).unsqueeze(-1),
                        "pt.emission")
                null = media.tri_null.index_select(0, si.prim)
                if self.hide_emitters:   # the first stretch passes through area emitters (no medium change)
                    skip = (dep == 0) & (max_component(si.emission) > 0) & ~null
                    null = null | skip
                else:
                    skip = None
                # Null surfaces: cross without a vertex (the medium switches on transitions)
                nv = torch.nonzero(null).flatten()
                if nv.numel():
                    gi = sv.index_select(0, nv)
                    dn = dv.index_select(0, nv)
                    crossed = media.crossing(si.prim[nv], si.ng[nv], dn, mk.index_select(0, nv))
                    if skip is not None:
                        crossed = torch.where(skip[nv], mk.index_select(0, nv), crossed)
                    medium.index_copy_(0, gi, crossed)
                    new_o.index_copy_(0, gi, offset_ray_origin(si.p[nv], si.ng[nv], dn))
                rv = torch.nonzero(~null).flatten()
                if rv.numel():
                    gi = sv.index_select(0, rv)
                    sr = si[rv]
                    v = shade(ctx, sr, wo_world.index_select(0, rv))
                    kr, br, mr = key.index_select(0, gi), bs_beta.index_select(0, rv), mk.index_select(0, rv)
                    can_nee = dep.index_select(0, rv) + 1 < self.max_depth
                    if has_lights:
                        es = sample_emitter(ctx, v, kr, it, can_nee, p_env)
                        start = media.crossing(sr.prim, sr.ng, es.wi, mr)
                        tr = self.shadow_transmittance(sr.p, sr.ng, es.ls.p, es.ls.n, start, _substream(kr, it, Dim.EXTRA3),
                                                       es.ok)
                        c = es.f * es.ls.radiance * (power_heuristic(es.pdf_l, es.pdf_b)
                                                     / es.pdf_l.clamp_min(1e-30)).unsqueeze(-1)
                        c = torch.where(es.ok.unsqueeze(-1), c, torch.zeros_like(c))
                        add(lane.index_select(0, gi), br * tr * c, "pt.nee")
                    if deltas is not None:
                        ds = sample_delta_light(ctx, v, kr, it, can_nee)
                        start = media.crossing(sr.prim, sr.ng, ds.wi, mr)
                        tr = self.shadow_transmittance(sr.p, sr.ng, ds.ls.p, ds.ls.n, start, _substream(kr, it, Dim.EXTRA4),
                                                       ds.ok)
                        c = ds.f * ds.ls.radiance / ds.pdf_l.unsqueeze(-1)
                        c = torch.where(ds.ok.unsqueeze(-1), c, torch.zeros_like(c))
                        add(lane.index_select(0, gi), br * tr * c, "pt.delta_nee")
                    bs, d_new = sample_bsdf(v, kr, it)
                    beta.index_copy_(0, gi, finite_or_zero(br * bs.weight, guards, "pt.bsdf_weight"))
                    eta.index_copy_(0, gi, eta.index_select(0, gi) * bs.eta)
                    medium.index_copy_(0, gi, media.crossing(sr.prim, sr.ng, d_new, mr))
                    new_o.index_copy_(0, gi, offset_ray_origin(sr.p, sr.ng, d_new))
                    new_d.index_copy_(0, gi, d_new)
                    last_p.index_copy_(0, gi, sr.p)
                    last_pdf.index_copy_(0, gi, bs.pdf)
                    specular.index_copy_(0, gi, bs.delta)
                    depth.index_copy_(0, gi, depth.index_select(0, gi) + 1)
                    real.index_fill_(0, gi, True)
                    dead = gi[~bs.valid]
                    alive.index_fill_(0, dead, False)

            # ---- Termination: depth, zero throughput, Russian roulette ---------------------------
            alive = alive & (depth < self.max_depth) & (max_component(beta) > 0)
            if self.rr_depth is not None:
                rr = real & alive & (depth > self.rr_depth)
                q = torch.clamp(max_component(beta) * eta * eta, max=0.95)
                survive = Sampler.uniform(key, it, Dim.RR, 1)[:, 0] < q
                beta = beta / torch.where(rr, q, torch.ones_like(q)).unsqueeze(-1)
                alive = alive & (survive | ~rr)
            keep = torch.nonzero(alive).flatten()
            if keep.numel() == 0:
                break
            o, d = new_o.index_select(0, keep), new_d.index_select(0, keep)
            lane, key, beta, eta = lane[keep], key[keep], beta[keep], eta[keep]
            medium, depth, last_p, last_pdf, specular = medium[keep], depth[keep], last_p[keep], last_pdf[keep], specular[keep]
        return PathOutput(L)
