"""Candidate generation for ReSTIR PT (docs/algorithm.md 2.1): one path per candidate from the V-buffer.

Each candidate path is traced exactly like ``method: pt`` (same RNG keys and dimension slots, NEE
and BSDF sampling with balance-heuristic MIS, Mitsuba's ``max_depth``), by default without Russian
roulette (the release's default); with ``pt_reuse.candidate_rr`` with pt's roulette (below). Every
event of path length n >= 2 (NEE at x_{n-1}, or a BSDF-sampled emitter hit x_n) is streamed
into the candidate's reservoir with weight p̂ = luminance of its PSS contribution; for the
selected event we record what the shifts need (:class:`~torch_restcv.shift.PathSample`).
Emission seen directly (n = 1) and, with ``direct="unresampled"``, the n = 2 events are not
resampled: they go to ``emitted`` / ``extra``. With ``direct="none"`` the n <= 2 part (emission
seen directly, direct light at x_1, environment seen from x_0 or x_1) is left out entirely: ReSTIR
DI estimates it (``method: restcv`` with ``pt_reuse.direct: restcv_di``).

Environment (``RcRule.environment_nee`` and a samplable environment, ``env_select_prob`` > 0): NEE
samples the environment as ``pt`` does (same slot and selection), and both an environment NEE
event and a BSDF-sampled escape (weighted with ``environment_hit``'s balance weight) are events
whose end x_n is a direction (``PathSample.env_end``), streamed into the reservoir like area-light
ends. Otherwise (no samplable environment, or the setting off) escapes are not resampled: they go
to ``extra`` with weight 1 (BSDF sampling alone), as before.
NEE to delta lights (point / spot / directional, ``ctx.delta_lights``) is traced as ``pt`` traces it
(same RNG slot, no MIS). With ``RcRule.delta_ends`` (the default) each such event is a path whose end
x_n is the delta light (``PathSample.delta_end``), streamed into the reservoir like the other ends
for every path length the reservoir holds (the engine's ``nee_from``: with ``direct="none"`` the
n = 2 event at x_1 is ReSTIR DI's); without it, or for n = 2 with ``direct="unresampled"``, the event
goes to ``extra``.

Russian roulette in the candidates (``rr_depth``, ``pt_reuse.candidate_rr``; docs/methods.md, "Russian
roulette in candidates"). The reservoir's sample space is the union over path lengths n (and end
techniques) of the primary-sample spaces of the paths; the path length is part of the sample, and the
target of pixel i is p̂_i(y) = lum(f_i(y)), f_i the RR-free, MIS-weighted path integrand f / p of y
traced from x_1 of pixel i: the same function whichever pixel's candidate or shift evaluates it. The
roulette (pt's: survival q_d = min(max(beta) eta^2, 0.95) after the BSDF sample at vertex d >= rr_depth,
beta the throughput so far, decided by the uniform of slot ``Dim.RR``) is made part of the *candidate
sampling* only (option (a) of the issue):

* An event of length n exists only if the path survived every roulette before it (NEE from x_m: the
  decisions up to x_m; the BSDF-sampled hit x_{m+1} also the one after x_m's scattering). Given the
  path's other random numbers that happens with probability Q = prod q_d, so the event is a candidate
  of its domain with density Q (times 1 in primary-sample space), and its unbiased contribution
  weight is 1[survived] / Q: E[g(X) 1[survived] / Q] = E[g(X)] for any g, since each q_d depends only
  on the path up to vertex d, not on its own uniform (integrate the decisions from the last one back).
  Each q_d > 0 wherever beta > 0, so the candidates still cover the support of p̂.
* Its RIS weight is therefore p̂(y) / Q = lum(f / (p Q)) (the engine's beta already carries 1 / Q), and
  F's plain path-tracing estimate adds f / (p Q) (pt's own unbiased estimate with roulette). The stored
  integrand ``f`` is the RR-free f / p (= c Q): W = w_sum / p̂(y) then makes f(y) W unbiased as before
  (RIS only needs each candidate's marginal density; the events of one path are dependent, which RIS
  allows, as without roulette).
* Nothing downstream changes: targets, MIS weights and the CV's integrands are RR-free functions of the
  sample, the cached suffix (``rc_L``, ``beta_rc``) is RR-free (the BSDF weights only), and a shift maps a
  path of length n to a path of length n and takes no roulette decision. A path that the roulette stops
  at vertex d is a shorter path: its events of lengths <= d (and the NEE from x_d) are candidates like
  any other; the longer ones simply were not drawn, which their survivors' 1 / Q pays for. A terminated
  path is never a zero-valued sample in the reservoir.

The alternative (b), a roulette that is part of the integrand (f Q^-1 1[u < q] with the survival
probabilities recomputed on the offset path and the source's uniforms), is unbiased too, but its target
then depends on the offset path's throughput at every vertex after x_r (pt's q uses the full beta),
which the reconnection's cached suffix ``rc_L`` collapses: each shift would need the per-vertex suffix
throughputs (stored per reservoir, max_depth x RGB) or a re-trace of the suffix, and a destination where
the replay is terminated makes the shift fail (the sample's value and target are 0 there), so it costs
more and reuses less. (a) is implemented.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ...accel import Hit
from ...numerics import GuardStats, finite_or_zero, safe_div
from ...sampling import Dim, Sampler, square_to_uniform_triangle
from ...shift import PathSample, PrimaryHits, RcRule, footprint_at, rc_edge, rc_edge_to_direction, rc_vertex
from ...tracing.bounce import BounceEngine, Lanes, Recorder, delta_light_value, env_select_prob, environment_hit
from ...reservoir import PathReservoir, contribution_weight, path_target as p_hat, resample_paths
from ...vecmath import dot, length_squared

__all__ = ["CandidateOutput", "generate_candidates"]


@dataclass
class CandidateOutput:
    """Result per pixel: ``reservoir`` (M = K), ``emitted`` (P, 3) emission of x_1 seen directly,
    ``extra`` (P, 3) unbiased non-resampled part (environment without environment NEE, excluded
    direct light, delta lights)."""

    reservoir: PathReservoir
    emitted: torch.Tensor
    extra: torch.Tensor
    vertices: int = 0     # path vertices shaded by the candidates (live lanes summed over the bounces)


def _w(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.reshape(mask.shape + (1,) * (a.dim() - 1)), a, b)


class _Stream:
    """Per-lane streaming RIS over the events of one path (weight = p̂ of the event), fixed shape.

    Every call covers all live paths (``lane``: their distinct rows); lanes without an event bring
    c = 0 (weight 0, never selected), so no lane list is compacted and nothing syncs.
    """

    def __init__(self, n: int, device):
        # The selected sample and integrand have one spare row n: a lane whose event is not taken writes
        # it there, so that an event is one index_copy_ per field (no gather of the current rows, no where).
        self.n = n
        self._sample = PathSample.empty(n + 1, device)
        self._f = torch.zeros(n + 1, 3, device=device)
        self.w_sum = torch.zeros(n, device=device)
        self.F = torch.zeros(n, 3, device=device)

    @property
    def sample(self) -> PathSample:
        """(n lanes) the selected path of every row."""
        return self._sample[: self.n]

    @property
    def f(self) -> torch.Tensor:
        """(n, 3) its integrand f / p."""
        return self._f[: self.n]

    def add(self, lane: torch.Tensor, cand: PathSample, c: torch.Tensor, u: torch.Tensor, guards: GuardStats, site: str,
            rr: torch.Tensor | None = None):
        """Stream the events ``c`` (their contributions f / p, divided by ``rr`` where candidate RR ran).

        ``rr`` (N,): the product of the roulette's survival probabilities on each lane's path (None: no
        roulette). Then ``c`` = f / (p q) is the event's estimate: it goes into F and its luminance
        p̂(f) / (p q) is the RIS weight, while the stored integrand is the RR-free f / p = c q (the
        target of the sample, the same function at every pixel; see :func:`generate_candidates`).
        """
        c = finite_or_zero(c, guards, site)
        w = p_hat(c)
        self.F.index_add_(0, lane, c)
        self.w_sum.index_add_(0, lane, w)
        acc = (w > 0) & (u * self.w_sum.index_select(0, lane) < w)
        row = torch.where(acc, lane, torch.full_like(lane, self.n))   # the events taken; the others: the spare row
        self._sample.scatter_(row, cand)
        self._f.index_copy_(0, row, c if rr is None else c * rr.unsqueeze(-1))


class _Candidates(Recorder):
    """BounceEngine recorder of candidate generation: streams the events of path length >= n_min
    into the reservoir rows ``lanes.lane`` and tracks the rc vertex of the continuing path.

    Per-path fields it adds to the engine's lanes: ``prev_rough`` (previous vertex rough; camera:
    no), ``rc_r`` (rc vertex index of the continuing path, 0: none), ``rc_prim``, ``rc_bary``,
    ``rc_wi``, cached Jacobian terms ``rc_pk``, ``rc_pr``, ``rc_geo``, and ``beta_rc`` (throughput
    after the rc vertex). With the footprint criterion (``RcRule.footprint``) ``prev_rough`` is the
    previous vertex's lobe width and ``fp_w`` / ``fp_s`` / ``fp_d1`` carry its ray cone (width at
    x_{m-1}, spread leaving it, camera distance of x_1), as the shifts compute them.
    """

    guard_site = "restir_pt"

    def __init__(self, ctx, res: _Stream, emitted, extra, rule: RcRule, n_min: int, direct_in_reservoir: bool,
                 guards: GuardStats):
        self.ctx, self.res, self.emitted, self.extra, self.guards = ctx, res, emitted, extra, guards
        self.rule, self.fp = rule, rule.footprint
        self.n_min, self.direct_in_reservoir = n_min, direct_in_reservoir
        self.emission_from, self.nee_from = n_min, n_min
        # Probability with which NEE picks the environment (0: no environment NEE, escapes unresampled).
        self.p_env = env_select_prob(ctx, rule.environment_nee)
        self.delta_ends = rule.delta_ends
        self.roulette = False      # candidate RR: lanes carry ``rr`` (product of the survival probabilities)
        self.vertices = 0          # path vertices shaded (the live lanes summed over the bounces)
        self._geo_m = None
        self._w_m = None

    def _rr(self, lanes):
        return lanes.rr if self.roulette else None

    def end_vertex(self, lanes, m):
        self.vertices += len(lanes)

    def _geo_in(self, lanes, si, m: int) -> torch.Tensor:
        """|cos| / d^2 of the edge x_{m-1} -> x_m from the vertex positions, exactly as the shifts compute it."""
        if self._geo_m != m:
            seg2 = length_squared(si.p - lanes.prev_p)
            self._geo = safe_div(dot(si.ng, lanes.prev_p - si.p).abs(), seg2 * torch.sqrt(seg2))
            self._geo_m = m
        return self._geo

    def _w_prev(self, lanes):
        """Footprint criterion: the cone width at the previous vertex (None for the roughness rule)."""
        return lanes.fp_w if self.fp else None

    def _w_here(self, lanes, si, m: int):
        """Footprint criterion: the cone width at x_m (None for the roughness rule)."""
        if not self.fp:
            return None
        if self._w_m != m:   # once per vertex (NEE, delta NEE and the scatter share it)
            self._w = footprint_at(lanes.fp_w, lanes.fp_s, si.p, lanes.prev_p, m == 1, lanes.fp_d1, self.rule.pixel_angle)
            self._w_m = m
        return self._w

    def miss(self, lanes, miss, m):
        """The ray to x_m escaped (lanes ``miss``): an environment end of path length n = m."""
        if m < self.n_min:
            return
        if self.p_env <= 0:   # BSDF sampling alone (w = 1), not resampled
            out = self.emitted if m == 1 else self.extra
            Le = self.ctx.environment.eval(lanes.d)
            out.index_add_(0, lanes.lane, lanes.beta * Le * miss.to(out.dtype).unsqueeze(-1))
            return
        d = lanes.d
        Le, w = environment_hit(self.ctx, d, lanes.prev_pdf, lanes.prev_delta, self.p_env)
        c = lanes.beta * Le * (w * miss.to(w.dtype)).unsqueeze(-1)
        if m == 1 or not (m >= 3 or self.direct_in_reservoir):
            out = self.emitted if m == 1 else self.extra
            out.index_add_(0, lanes.lane, finite_or_zero(c, self.guards, "restir_pt.environment"))
            return
        # x_n is a direction: the edge x_{n-1} -> x_n is connectable when x_{n-1} is rough (an
        # infinite edge passes the near-field rule); its geometry factor is 1 (solid angle).
        rc_r = lanes.rc_r
        has_rc = rc_r > 0
        here = ~has_rc & rc_edge_to_direction(lanes.prev_rough)
        adj = has_rc & (rc_r == m - 1)
        cand = PathSample(
            key=lanes.key, n=torch.full_like(rc_r, m), nee_end=torch.zeros_like(has_rc), env_end=torch.ones_like(has_rc), delta_end=torch.zeros_like(has_rc),
            rc=torch.where(has_rc, rc_r, torch.where(here, torch.full_like(rc_r, m), torch.zeros_like(rc_r))),
            rc_prim=torch.where(has_rc, lanes.rc_prim, torch.zeros_like(lanes.rc_prim)),
            rc_bary=_w(has_rc, lanes.rc_bary, torch.zeros_like(lanes.rc_bary)), rc_wi=_w(has_rc, lanes.rc_wi, d),
            rc_L=_w(has_rc & ~adj, lanes.beta_rc * Le * w.unsqueeze(-1), Le),
            light_pdf=self.p_env * self.ctx.environment.pdf(d),
            jac_pk=torch.where(has_rc, lanes.rc_pk, lanes.prev_pdf),
            jac_pr=torch.where(has_rc, lanes.rc_pr, torch.zeros_like(lanes.rc_pr)),
            jac_geo=torch.where(has_rc, lanes.rc_geo, torch.ones_like(lanes.rc_geo)))
        # The slot of the BSDF-sampled end at x_m (a lane either hits x_m or escapes).
        u = Sampler.uniform(lanes.key, m - 1, Dim.RESERVOIR, 1)[:, 0]
        self.res.add(lanes.lane, cand, c, u, self.guards, "restir_pt.environment", self._rr(lanes))

    def emission(self, lanes, si, m, ev):
        """Emission of x_m: seen directly (m = 1) or a BSDF-sampled event of length n = m."""
        if m == 1:
            self.emitted.index_add_(0, lanes.lane, ev.Le)
            return
        c = lanes.beta * ev.Le * ev.w.unsqueeze(-1)
        if not (m >= 3 or self.direct_in_reservoir):
            self.extra.index_add_(0, lanes.lane, finite_or_zero(c, self.guards, "restir_pt.emission"))
            return
        rc_r = lanes.rc_r
        has_rc = rc_r > 0
        here = ~has_rc & rc_edge(self.rule, lanes.prev_rough, self._w_prev(lanes),
                                 torch.ones_like(lanes.prev_rough), lanes.prev_p, si.p)
        adj = has_rc & (rc_r == m - 1)
        cand = PathSample(
            key=lanes.key, n=torch.full_like(rc_r, m), nee_end=torch.zeros_like(has_rc), env_end=torch.zeros_like(has_rc),
            delta_end=torch.zeros_like(has_rc),
            rc=torch.where(has_rc, rc_r, torch.where(here, torch.full_like(rc_r, m), torch.zeros_like(rc_r))),
            rc_prim=torch.where(has_rc, lanes.rc_prim, si.prim), rc_bary=_w(has_rc, lanes.rc_bary, lanes.bary),
            rc_wi=_w(has_rc, lanes.rc_wi, torch.zeros_like(lanes.rc_wi)),
            rc_L=_w(has_rc & ~adj, lanes.beta_rc * ev.Le * ev.w.unsqueeze(-1), ev.Le), light_pdf=ev.pdf_l,
            jac_pk=torch.where(has_rc, lanes.rc_pk, lanes.prev_pdf),
            jac_pr=torch.where(has_rc, lanes.rc_pr, torch.zeros_like(lanes.rc_pr)),
            jac_geo=torch.where(has_rc, lanes.rc_geo, self._geo_in(lanes, si, m)))
        u = Sampler.uniform(lanes.key, m - 1, Dim.RESERVOIR, 1)[:, 0]
        self.res.add(lanes.lane, cand, c, u, self.guards, "restir_pt.emission", self._rr(lanes))

    def nee(self, lanes, v, m, es, visible):
        """Emitter sampling at x_m: an event of length n = m + 1."""
        c = _w(visible, lanes.beta * es.value(), torch.zeros_like(es.f))
        if not (m >= 2 or self.direct_in_reservoir):
            self.extra.index_add_(0, lanes.lane, finite_or_zero(c, self.guards, "restir_pt.nee"))
            return
        si, ls, rule = v.si, es.ls, self.rule
        rc_r = lanes.rc_r
        has_rc = rc_r > 0
        geo_in = self._geo_in(lanes, si, m)
        rough_m = rc_vertex(rule, v.bsdf)
        w_prev, w_m = self._w_prev(lanes), self._w_here(lanes, si, m)
        here1 = ~has_rc & rc_edge(rule, lanes.prev_rough, w_prev, rough_m, lanes.prev_p, si.p)      # r = m
        here2 = ~has_rc & ~here1 & rc_edge(rule, rough_m, w_m, torch.ones_like(rough_m), si.p, ls.p)
        b_l = ls.bary if ls.bary is not None else square_to_uniform_triangle(es.u[:, 1:3])
        rc_c = torch.where(has_rc, rc_r, torch.where(here1, torch.full_like(rc_r, m),
                                                      torch.where(here2, torch.full_like(rc_r, m + 1), torch.zeros_like(rc_r))))
        # The light end as the rc vertex (here2): a point (triangle, barycentrics, |cos| / d^2), or for an
        # environment sample (ls.tri = -1, its point far outside the scene) a direction with G = 1.
        end_prim, end_wi, end_geo = ls.tri, torch.zeros_like(es.wi), safe_div(es.cos_l, es.dist2)
        env = torch.zeros_like(has_rc)
        if self.p_env > 0:
            env = ls.tri < 0
            end_prim = torch.where(env, torch.zeros_like(ls.tri), ls.tri)
            end_wi = _w(env, es.wi, end_wi)
            end_geo = torch.where(env, torch.ones_like(end_geo), end_geo)
        cand = PathSample(
            key=lanes.key, n=torch.full_like(rc_r, m + 1), nee_end=torch.ones_like(has_rc), env_end=env, delta_end=torch.zeros_like(has_rc), rc=rc_c,
            rc_prim=torch.where(has_rc, lanes.rc_prim, torch.where(here1, si.prim, end_prim)),
            rc_bary=_w(has_rc, lanes.rc_bary, _w(here1, lanes.bary, b_l)),
            rc_wi=_w(has_rc, lanes.rc_wi, _w(here1, es.wi, end_wi)),
            rc_L=_w(has_rc, lanes.beta_rc * es.value(),
                    _w(here1, ls.radiance / es.pdf_l.clamp_min(1e-30).unsqueeze(-1), ls.radiance)),
            light_pdf=es.pdf_l,
            jac_pk=torch.where(has_rc, lanes.rc_pk, torch.where(here1, lanes.prev_pdf, es.pdf_l)),
            jac_pr=torch.where(has_rc, lanes.rc_pr, torch.zeros_like(lanes.rc_pr)),
            jac_geo=torch.where(has_rc, lanes.rc_geo, torch.where(here1, geo_in, end_geo)))
        uu = Sampler.uniform(lanes.key, m - 1, Dim.EXTRA0, 1)[:, 0]
        self.res.add(lanes.lane, cand, c, uu, self.guards, "restir_pt.nee", self._rr(lanes))

    def delta_nee(self, lanes, v, m, es, visible):
        """NEE from x_m to a delta light (:func:`sample_delta_light`): an event of length n = m + 1.

        With ``RcRule.delta_ends`` (and n in the reservoir's range) it is streamed into the reservoir
        as a ``delta_end`` sample: its value is f Li / p_select (no MIS), the light index is kept for a
        reconnection to the light itself (r = n: the edge x_m -> light satisfies the rc rule, with a
        directional light's edge infinitely long), else the cached suffix carries Li / p_select.
        Otherwise it is added unresampled to ``extra``.
        """
        value = delta_light_value(es, torch.ones_like(visible))          # f Li / p_select, unshadowed
        c = lanes.beta * torch.where(visible.unsqueeze(-1), value, torch.zeros_like(value))
        if not self.delta_ends or not (m >= 2 or self.direct_in_reservoir):
            self.extra.index_add_(0, lanes.lane, finite_or_zero(c, self.guards, "restir_pt.delta_nee"))
            return
        si, rule = v.si, self.rule
        rc_r = lanes.rc_r
        has_rc = rc_r > 0
        rough_m = rc_vertex(rule, v.bsdf)
        w_prev, w_m = self._w_prev(lanes), self._w_here(lanes, si, m)
        here1 = ~has_rc & rc_edge(rule, lanes.prev_rough, w_prev, rough_m, lanes.prev_p, si.p)      # r = m
        here2 = ~has_rc & ~here1 & rc_edge(rule, rough_m, w_m, torch.ones_like(rough_m), si.p, es.ls.p)  # r = n
        light = self.ctx.delta_lights.pick(es.u[:, 0])
        Li_sel = es.ls.radiance / es.pdf_l.unsqueeze(-1)
        zero = torch.zeros_like(lanes.rc_pk)
        cand = PathSample(
            key=lanes.key, n=torch.full_like(rc_r, m + 1), nee_end=torch.ones_like(has_rc), env_end=torch.zeros_like(has_rc),
            delta_end=torch.ones_like(has_rc),
            rc=torch.where(has_rc, rc_r, torch.where(here1, torch.full_like(rc_r, m),
                                                     torch.where(here2, torch.full_like(rc_r, m + 1), torch.zeros_like(rc_r)))),
            rc_prim=torch.where(has_rc, lanes.rc_prim, torch.where(here1, si.prim, light)),
            rc_bary=_w(has_rc, lanes.rc_bary, _w(here1, lanes.bary, torch.zeros_like(lanes.bary))),
            rc_wi=_w(has_rc, lanes.rc_wi, es.wi),
            rc_L=_w(has_rc, lanes.beta_rc * value, Li_sel),
            light_pdf=zero,
            # Delta end as the rc vertex: no density and no geometry term (|J| = 1 for every x'_k).
            jac_pk=torch.where(has_rc, lanes.rc_pk, torch.where(here1, lanes.prev_pdf, torch.ones_like(zero))),
            jac_pr=torch.where(has_rc, lanes.rc_pr, zero),
            jac_geo=torch.where(has_rc, lanes.rc_geo, torch.where(here1, self._geo_in(lanes, si, m), torch.ones_like(zero))))
        uu = Sampler.uniform(lanes.key, m - 1, Dim.EXTRA4, 1)[:, 0]
        self.res.add(lanes.lane, cand, c, uu, self.guards, "restir_pt.delta_nee", self._rr(lanes))

    def scatter(self, lanes, v, m, bs, d_new, rr_q):
        """BSDF sampling extends the path to x_{m+1}: is x_m the rc vertex of the continuing path?"""
        si = v.si
        has_rc = lanes.rc_r > 0
        rough_s = rc_vertex(self.rule, v.bsdf, bs.delta)
        beta_rc = _w(has_rc, lanes.beta_rc * bs.weight, lanes.beta_rc)
        found = ~has_rc & rc_edge(self.rule, lanes.prev_rough, self._w_prev(lanes), rough_s, lanes.prev_p,
                                  si.p)   # rc vertex x_m
        lanes.rc_r = torch.where(found, torch.full_like(lanes.rc_r, m), lanes.rc_r)
        lanes.rc_prim = torch.where(found, si.prim, lanes.rc_prim)
        lanes.rc_bary, lanes.rc_wi = _w(found, lanes.bary, lanes.rc_bary), _w(found, d_new, lanes.rc_wi)
        lanes.rc_pk, lanes.rc_pr = torch.where(found, lanes.prev_pdf, lanes.rc_pk), torch.where(found, bs.pdf, lanes.rc_pr)
        lanes.rc_geo = torch.where(found, self._geo_in(lanes, si, m), lanes.rc_geo)
        lanes.beta_rc = _w(found, torch.ones_like(beta_rc), beta_rc)
        lanes.prev_rough = rough_s
        if rr_q is not None and self.roulette:   # the engine divided beta by q (survivors; the others end)
            lanes.rr = lanes.rr * rr_q
        if self.fp:   # the cone at x_m and its spread leaving x_m (grown by x_m's sampled lobe)
            lanes.fp_w, lanes.fp_s = self._w_here(lanes, si, m), lanes.fp_s + rough_s


def generate_candidates(ctx, prim: PrimaryHits, sampler: Sampler, max_depth: int, rule: RcRule,
                        candidates: int = 1, direct: str = "reservoir",
                        guards: GuardStats | None = None, rr_depth: int | None = None) -> CandidateOutput:
    """Trace ``candidates`` paths per pixel from the primary hits ``prim`` (P pixels) and resample.

    Returns a reservoir with W = w_sum / (p̂(y) K), M = K and F = the mean over the K candidates
    of each candidate's summed event contributions, so ``f(y) W + emitted + extra`` is an unbiased
    estimate of the pixel's radiance (``direct``: ``reservoir`` / ``unresampled``), or of its
    path-length >= 3 part (``direct="none"``).

    ``rr_depth``: Russian roulette from that vertex count on (pt's rule; None: none). It only changes
    which events are drawn and their RIS weights p̂ / (p Q); ``f`` stays the RR-free integrand (module
    docstring). ``vertices`` of the output counts the path vertices shaded.
    """
    if direct not in ("reservoir", "unresampled", "none"):
        raise ValueError(f"direct: expected reservoir, unresampled or none, got {direct!r}")
    direct_in_reservoir = direct == "reservoir"
    # Path lengths below `n_min` are estimated elsewhere (ReSTIR DI) and skipped here.
    n_min = 3 if direct == "none" else 1
    guards = guards if guards is not None else GuardStats()
    dev = prim.p.device
    P, K = prim.valid.shape[0], int(candidates)
    pixel = torch.arange(P, device=dev).repeat(K)
    smp = torch.arange(K, device=dev).repeat_interleave(P)
    L = P * K
    res = _Stream(L, dev)
    emitted = torch.zeros(L, 3, device=dev)
    extra = torch.zeros(L, 3, device=dev)

    # ---- One path per (pixel, candidate); row = lane of the reservoir --------------------------
    # Pixels without a primary hit enter as misses (fixed shape): they see the environment and
    # are dropped at the first compaction.
    rep = lambda x: x.repeat((K,) + (1,) * (x.dim() - 1))  # noqa: E731
    z1 = torch.zeros(L, device=dev)
    lanes = Lanes(key=sampler.key(pixel, smp), d=-rep(prim.wo), prev_p=torch.zeros(L, 3, device=dev),
                  prev_rough=torch.zeros(L, dtype=torch.bool, device=dev),
                  rc_r=torch.zeros(L, dtype=torch.int64, device=dev), rc_prim=torch.zeros(L, dtype=torch.int64, device=dev),
                  rc_bary=torch.zeros(L, 2, device=dev), rc_wi=torch.zeros(L, 3, device=dev),
                  rc_pk=z1, rc_pr=z1, rc_geo=z1, beta_rc=torch.ones(L, 3, device=dev))
    if rule.footprint:   # the footprint criterion's state (RcRule.footprint): x_0's cone and x_1's distance
        lanes.prev_rough = torch.zeros(L, device=dev)
        lanes.fp_w, lanes.fp_s, lanes.fp_d1 = torch.zeros(L, device=dev), torch.full((L,), float(rule.pixel_angle), device=dev), rep(prim.depth)
    first = Hit(t=z1, prim=rep(prim.prim), bary=rep(prim.bary), valid=rep(prim.valid))
    rec = _Candidates(ctx, res, emitted, extra, rule, n_min, direct_in_reservoir, guards)
    if rr_depth is not None:   # candidate RR (pt's roulette): lanes carry the product of survival probabilities
        rec.roulette = True
        lanes.rr = torch.ones(L, device=dev)
    BounceEngine(ctx, max_depth, rr_depth=rr_depth, env_nee=rec.p_env > 0, delta_nee=True).run(lanes, first, rec, guards)

    # ---- Merge the K candidates of each pixel (sum M, sum F), then finalize RIS ----------------
    w_sum = res.w_sum.view(K, P)
    sample, f = res.sample[torch.arange(P, device=dev)], res.f[:P]
    if K > 1:
        u = Sampler.uniform(sampler.key(torch.arange(P, device=dev), 1 << 20), 0, Dim.RESERVOIR, 1)[:, 0]
        _, sample, f = resample_paths(u, [w_sum[s] for s in range(K)], [res.sample[s * P + torch.arange(P, device=dev)] for s in range(K)],
                                [res.f[s * P:(s + 1) * P] for s in range(K)])
    total = w_sum.sum(0)
    W = contribution_weight(total, p_hat(f), K)   # RIS: W = w_sum / (p̂(y) K)
    reservoir = PathReservoir(sample=sample, f=f, W=W, M=torch.full((P,), float(K), device=dev),
                              F=res.F.view(K, P, 3).sum(0) / K)
    return CandidateOutput(reservoir=reservoir, emitted=emitted[:P], extra=extra.view(K, P, 3).sum(0) / K,
                           vertices=rec.vertices)
