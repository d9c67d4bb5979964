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
from ...numerics import GuardStats, finite_or_zero, finite_rows, safe_div
from ...sampling import Dim, Sampler, square_to_uniform_triangle
from ...shift import PathSample, PrimaryHits, RcRule, footprint_at, rc_edge, rc_edge_to_direction, rc_vertex
from ...struct import pick_rows
from ...tracing import bounce as _bounce
from ...tracing.bounce import (BounceEngine, FusedVertex, Lanes, Recorder, delta_light_value, env_select_prob,
                                 environment_hit)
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


_w = pick_rows   # per lane a where mask (N,) else b, any trailing axes


# ---- The reservoir stream's packed sample rows -----------------------------------------------------
# A streamed event is one row of three tensors (its int64, bool and float32 fields, the float block ending
# with the stored integrand f), so that taking an event costs three index_copy_ instead of one per field.
_INTS = ("key", "n", "rc", "rc_prim")
_BOOLS = ("nee_end", "env_end", "delta_end")
_FLOATS = (("rc_bary", 2), ("rc_wi", 3), ("rc_L", 3), ("light_pdf", 1), ("jac_pk", 1), ("jac_pr", 1), ("jac_geo", 1))
_F_COL = sum(w for _, w in _FLOATS)      # the float block's first column of f / p (3 after the sample's)


def _pack(fields: dict, f: torch.Tensor):
    """``(ints (N, 4), bools (N, 3), floats (N, 15))``: the rows of the sample ``fields`` (PathSample's field
    names) and its integrand ``f`` (N, 3)."""
    ints = torch.stack([fields[k] for k in _INTS], 1)
    bools = torch.stack([fields[k] for k in _BOOLS], 1)
    floats = torch.cat([fields[k].to(torch.float32).reshape(-1, w) for k, w in _FLOATS] + [f.to(torch.float32)], 1)
    return ints, bools, floats


def _unpack(ints: torch.Tensor, bools: torch.Tensor, floats: torch.Tensor) -> PathSample:
    """The :class:`PathSample` whose fields are the columns of packed rows (views, no copy)."""
    out, c = {}, 0
    for k, w in _FLOATS:
        out[k] = floats[:, c:c + w] if w > 1 else floats[:, c]
        c += w
    return PathSample(**{k: ints[:, i] for i, k in enumerate(_INTS)}, **{k: bools[:, i] for i, k in enumerate(_BOOLS)},
                      **out)


def _event(fields: dict, c: torch.Tensor, u: torch.Tensor, rr, count: bool, site: str) -> dict:
    """One event of a path as a stream item: its sample ``fields``, contribution ``c`` (N, 3) (= f / (p q) with
    candidate RR, ``rr`` the survival product q, else f / p) and uniform ``u`` (N,) of the streaming choice.
    ``c`` is guarded (a non-finite row becomes 0, counted under ``site`` when ``count``), its RIS weight is
    w = p̂(c) and the stored integrand the RR-free f / p = c q."""
    c, good = finite_rows(c)
    ints, bools, floats = _pack(fields, c if rr is None else c * rr.unsqueeze(-1))
    return dict(ints=ints, bools=bools, floats=floats, c=c, w=p_hat(c), u=u, site=site,
                bad=(~good).sum() if count else None)


def _select(w_rows: torch.Tensor, F_rows: torch.Tensor, events: list) -> dict:
    """Streaming RIS of ``events`` (in order) into the rows ``w_rows`` (N,) / ``F_rows`` (N, 3) of the lanes'
    reservoirs: F += c and w_sum += w per event, which is taken with probability w / w_sum (the later taken
    event replaces the earlier). Returns the new rows, ``taken`` (N,) and the taken event's packed rows."""
    ws, F, sel, taken = w_rows, F_rows, None, None
    for e in events:
        F = F + e["c"]
        ws = ws + e["w"]
        acc = (e["w"] > 0) & (e["u"] * ws < e["w"])
        if sel is None:
            sel, taken = (e["ints"], e["bools"], e["floats"]), acc
        else:
            sel = (_w(acc, e["ints"], sel[0]), _w(acc, e["bools"], sel[1]), _w(acc, e["floats"], sel[2]))
            taken = taken | acc
    return dict(w_sum=ws, F=F, taken=taken, ints=sel[0], bools=sel[1], floats=sel[2])


class _Stream:
    """Per-lane streaming RIS over the events of one path (weight = p̂ of the event), fixed shape.

    Every update covers all live paths (``lane``: their distinct rows); lanes without an event bring
    c = 0 (weight 0, never selected), so no lane list is compacted and nothing syncs.
    """

    def __init__(self, n: int, device):
        # The selected samples (packed rows, f included) have one spare row n: a lane whose event is not taken
        # writes it there, so that an update is one index_copy_ per block (no gather of the current rows, no where).
        self.n = n
        self._ints = torch.zeros(n + 1, len(_INTS), dtype=torch.int64, device=device)
        self._bools = torch.zeros(n + 1, len(_BOOLS), dtype=torch.bool, device=device)
        self._floats = torch.zeros(n + 1, _F_COL + 3, device=device)
        self.w_sum = torch.zeros(n, device=device)
        self.F = torch.zeros(n, 3, device=device)

    @property
    def sample(self) -> PathSample:
        """(n lanes) the selected path of every row (views of the packed rows)."""
        return _unpack(self._ints[: self.n], self._bools[: self.n], self._floats[: self.n])

    @property
    def f(self) -> torch.Tensor:
        """(n, 3) its integrand f / p."""
        return self._floats[: self.n, _F_COL:]

    def rows(self, lane: torch.Tensor):
        """``(w_sum, F)`` of the rows ``lane``."""
        return self.w_sum.index_select(0, lane), self.F.index_select(0, lane)

    def commit(self, lane: torch.Tensor, sel: dict) -> None:
        """Write a :func:`_select` result back to the rows ``lane``."""
        self.F.index_copy_(0, lane, sel["F"])
        self.w_sum.index_copy_(0, lane, sel["w_sum"])
        row = torch.where(sel["taken"], lane, torch.full_like(lane, self.n))   # the events taken; the others: the spare row
        self._ints.index_copy_(0, row, sel["ints"])
        self._bools.index_copy_(0, row, sel["bools"])
        self._floats.index_copy_(0, row, sel["floats"])


@dataclass(frozen=True)
class _Options:
    """What the candidate recorder does with a vertex's events (Python constants of the compiled stages)."""

    n_min: int                  # path lengths below it are ReSTIR DI's (3) or none (1)
    direct_in_reservoir: bool   # n = 2 events are streamed (else added to ``extra``)
    p_env: float                # environment NEE probability (0: escapes unresampled)
    delta_ends: bool            # delta-light NEE events are streamed
    roulette: bool              # candidate RR: lanes carry ``rr``
    count: bool                 # count the guarded rows (GuardStats.count)


def _routes(opt: _Options, m: int) -> tuple[str, str, str]:
    """Where the emission, NEE and delta-NEE events of vertex x_m go: ``reservoir``, ``extra`` or ``emitted``."""
    emission = "emitted" if m == 1 else ("reservoir" if m >= 3 or opt.direct_in_reservoir else "extra")
    nee = "reservoir" if m >= 2 or opt.direct_in_reservoir else "extra"
    delta = nee if opt.delta_ends else "extra"
    return emission, nee, delta


def _geo_in(ln: dict, si) -> torch.Tensor:
    """|cos| / d^2 of the edge x_{m-1} -> x_m from the vertex positions, exactly as the shifts compute it."""
    seg2 = length_squared(si.p - ln["prev_p"])
    return safe_div(dot(si.ng, ln["prev_p"] - si.p).abs(), seg2 * torch.sqrt(seg2))


def _w_here(rule: RcRule, ln: dict, si, m: int):
    """Footprint criterion: the cone width at x_m (None for the roughness rule)."""
    if not rule.footprint:
        return None
    # A Python bool, not m == 1 itself: in a compiled stage m is symbolic (the branch makes a guard on m == 1).
    first = True if m == 1 else False
    return footprint_at(ln["fp_w"], ln["fp_s"], si.p, ln["prev_p"], first, ln["fp_d1"], rule.pixel_angle)


def _emission_fields(ctx, rule, ln, si, ev, m, geo):
    """The sample of the BSDF-sampled emitter hit x_m (path length n = m)."""
    rc_r = ln["rc_r"]
    has_rc = rc_r > 0
    here = ~has_rc & rc_edge(rule, ln["prev_rough"], ln.get("fp_w"), torch.ones_like(ln["prev_rough"]), ln["prev_p"], si.p)
    adj = has_rc & (rc_r == m - 1)
    no = torch.zeros_like(has_rc)
    return dict(
        key=ln["key"], n=torch.full_like(rc_r, m), nee_end=no, env_end=no, delta_end=no,
        rc=torch.where(has_rc, rc_r, torch.where(here, torch.full_like(rc_r, m), torch.zeros_like(rc_r))),
        rc_prim=torch.where(has_rc, ln["rc_prim"], si.prim), rc_bary=_w(has_rc, ln["rc_bary"], ln["bary"]),
        rc_wi=_w(has_rc, ln["rc_wi"], torch.zeros_like(ln["rc_wi"])),
        rc_L=_w(has_rc & ~adj, ln["beta_rc"] * ev.Le * ev.w.unsqueeze(-1), ev.Le), light_pdf=ev.pdf_l,
        jac_pk=torch.where(has_rc, ln["rc_pk"], ln["prev_pdf"]),
        jac_pr=torch.where(has_rc, ln["rc_pr"], torch.zeros_like(ln["rc_pr"])),
        jac_geo=torch.where(has_rc, ln["rc_geo"], geo()))


def _nee_fields(ctx, rule, opt, ln, si, es, m, geo, w_m, rough_m):
    """The sample of NEE from x_m (path length n = m + 1): the rc vertex is x_m, the light end or earlier."""
    ls = es.ls
    rc_r = ln["rc_r"]
    has_rc = rc_r > 0
    here1 = ~has_rc & rc_edge(rule, ln["prev_rough"], ln.get("fp_w"), rough_m, ln["prev_p"], si.p)      # r = m
    here2 = ~has_rc & ~here1 & rc_edge(rule, rough_m, w_m, torch.ones_like(rough_m), si.p, ls.p)
    b_l = ls.bary if ls.bary is not None else square_to_uniform_triangle(es.u[:, 1:3])
    rc_c = torch.where(has_rc, rc_r, torch.where(here1, torch.full_like(rc_r, m),
                                                  torch.where(here2, torch.full_like(rc_r, m + 1), torch.zeros_like(rc_r))))
    # The light end as the rc vertex (here2): a point (triangle, barycentrics, |cos| / d^2), or for an
    # environment sample (ls.tri = -1, its point far outside the scene) a direction with G = 1.
    end_prim, end_wi, end_geo = ls.tri, torch.zeros_like(es.wi), safe_div(es.cos_l, es.dist2)
    env = torch.zeros_like(has_rc)
    if opt.p_env > 0:
        env = ls.tri < 0
        end_prim = torch.where(env, torch.zeros_like(ls.tri), ls.tri)
        end_wi = _w(env, es.wi, end_wi)
        end_geo = torch.where(env, torch.ones_like(end_geo), end_geo)
    return dict(
        key=ln["key"], n=torch.full_like(rc_r, m + 1), nee_end=torch.ones_like(has_rc), env_end=env,
        delta_end=torch.zeros_like(has_rc), rc=rc_c,
        rc_prim=torch.where(has_rc, ln["rc_prim"], torch.where(here1, si.prim, end_prim)),
        rc_bary=_w(has_rc, ln["rc_bary"], _w(here1, ln["bary"], b_l)),
        rc_wi=_w(has_rc, ln["rc_wi"], _w(here1, es.wi, end_wi)),
        rc_L=_w(has_rc, ln["beta_rc"] * es.value(),
                _w(here1, ls.radiance / es.pdf_l.clamp_min(1e-30).unsqueeze(-1), ls.radiance)),
        light_pdf=es.pdf_l,
        jac_pk=torch.where(has_rc, ln["rc_pk"], torch.where(here1, ln["prev_pdf"], es.pdf_l)),
        jac_pr=torch.where(has_rc, ln["rc_pr"], torch.zeros_like(ln["rc_pr"])),
        jac_geo=torch.where(has_rc, ln["rc_geo"], torch.where(here1, geo(), end_geo)))


def _delta_fields(ctx, rule, ln, si, es, m, value, geo, w_m, rough_m):
    """The sample of NEE from x_m to a delta light (path length n = m + 1, ``delta_end``): its value is
    f Li / p_select (no MIS), the light index is kept for a reconnection to the light itself (r = n: the edge
    x_m -> light satisfies the rc rule, with a directional light's edge infinitely long), else the cached
    suffix carries Li / p_select."""
    rc_r = ln["rc_r"]
    has_rc = rc_r > 0
    here1 = ~has_rc & rc_edge(rule, ln["prev_rough"], ln.get("fp_w"), rough_m, ln["prev_p"], si.p)      # r = m
    here2 = ~has_rc & ~here1 & rc_edge(rule, rough_m, w_m, torch.ones_like(rough_m), si.p, es.ls.p)  # r = n
    light = ctx.delta_lights.pick(es.u[:, 0])
    Li_sel = es.ls.radiance / es.pdf_l.unsqueeze(-1)
    zero = torch.zeros_like(ln["rc_pk"])
    return dict(
        key=ln["key"], n=torch.full_like(rc_r, m + 1), nee_end=torch.ones_like(has_rc), env_end=torch.zeros_like(has_rc),
        delta_end=torch.ones_like(has_rc),
        rc=torch.where(has_rc, rc_r, torch.where(here1, torch.full_like(rc_r, m),
                                                 torch.where(here2, torch.full_like(rc_r, m + 1), torch.zeros_like(rc_r)))),
        rc_prim=torch.where(has_rc, ln["rc_prim"], torch.where(here1, si.prim, light)),
        rc_bary=_w(has_rc, ln["rc_bary"], _w(here1, ln["bary"], torch.zeros_like(ln["bary"]))),
        rc_wi=_w(has_rc, ln["rc_wi"], es.wi),
        rc_L=_w(has_rc, ln["beta_rc"] * value, Li_sel),
        light_pdf=zero,
        # Delta end as the rc vertex: no density and no geometry term (|J| = 1 for every x'_k).
        jac_pk=torch.where(has_rc, ln["rc_pk"], torch.where(here1, ln["prev_pdf"], torch.ones_like(zero))),
        jac_pr=torch.where(has_rc, ln["rc_pr"], zero),
        jac_geo=torch.where(has_rc, ln["rc_geo"], torch.where(here1, geo(), torch.ones_like(zero))))


def vertex_events(key, ln: dict, ctx, rule: RcRule, opt: _Options, depth, si, ev=None, rough_m=None, es=None, vis=None,
                  ds=None, dvis=None, w_rows=None, F_rows=None) -> dict:
    """The candidate events of vertex x_m (m = ``depth`` + 1) and their streaming RIS, one stage (compiled with
    ``RenderConfig.compile``: integrators/compiled.py ``candidate_events``).

    ``ln``: the lanes' fields (N lanes; ``key`` is ``ln["key"]``, first for the stage's lane count); ``si`` the
    interaction at x_m, ``ev`` the emitter hit there (None: none), ``es`` / ``vis`` NEE from x_m and ``ds`` /
    ``dvis`` delta-light NEE (None: none), ``rough_m`` x_m's rc-rule value (:func:`rc_vertex`, computed by the
    caller: the stage reads no BSDF, so its graph is the same for every material table); ``w_rows`` /
    ``F_rows`` the lanes' reservoir rows (:meth:`_Stream.rows`, None when no event of the vertex is streamed,
    :func:`_routes`). Returns the :func:`_select` result (``w_sum`` None: no streamed
    event), ``emitted`` (N, 3) emission seen directly (m = 1) or None, ``extra`` the unresampled contributions in
    event order, ``bad`` the guarded rows per guard site and, for the scatter, ``geo`` / ``w_here`` of x_m (or
    None where not computed)."""
    m = depth + 1
    r_em, r_nee, r_delta = _routes(opt, m)
    memo = {}

    def geo():   # computed once per vertex (the events and the scatter share it)
        if "geo" not in memo:
            memo["geo"] = _geo_in(ln, si)
        return memo["geo"]

    def w_m():
        if "w" not in memo:
            memo["w"] = _w_here(rule, ln, si, m)
        return memo["w"]

    rr = ln["rr"] if opt.roulette else None
    events, extra, bad, emitted = [], [], {}, None

    def unresampled(c, site):
        c, good = finite_rows(c)
        if opt.count:
            bad[site] = (~good).sum()
        extra.append(c)

    if ev is not None:
        if r_em == "emitted":
            emitted = ev.Le
        else:
            c = ln["beta"] * ev.Le * ev.w.unsqueeze(-1)
            if r_em == "extra":
                unresampled(c, "restir_pt.emission")
            else:
                u = Sampler.uniform(key, m - 1, Dim.RESERVOIR, 1)[:, 0]
                events.append(_event(_emission_fields(ctx, rule, ln, si, ev, m, geo), c, u, rr, opt.count,
                                     "restir_pt.emission"))
    if es is not None:
        c = _w(vis, ln["beta"] * es.value(), torch.zeros_like(es.f))
        if r_nee == "extra":
            unresampled(c, "restir_pt.nee")
        else:
            u = Sampler.uniform(key, m - 1, Dim.EXTRA0, 1)[:, 0]
            events.append(_event(_nee_fields(ctx, rule, opt, ln, si, es, m, geo, w_m(), rough_m), c, u, rr, opt.count,
                                 "restir_pt.nee"))
    if ds is not None:
        value = delta_light_value(ds, torch.ones_like(dvis))          # f Li / p_select, unshadowed
        c = ln["beta"] * torch.where(dvis.unsqueeze(-1), value, torch.zeros_like(value))
        if r_delta == "extra":
            unresampled(c, "restir_pt.delta_nee")
        else:
            u = Sampler.uniform(key, m - 1, Dim.EXTRA4, 1)[:, 0]
            events.append(_event(_delta_fields(ctx, rule, ln, si, ds, m, value, geo, w_m(), rough_m), c, u, rr,
                                 opt.count, "restir_pt.delta_nee"))
    for e in events:
        if e["bad"] is not None:
            bad[e["site"]] = e["bad"]
    out = _select(w_rows, F_rows, events) if events else dict(w_sum=None)
    out.update(emitted=emitted, extra=extra, bad=bad, geo=memo.get("geo"), w_here=memo.get("w"))
    return out


def vertex_scatter(key, ln: dict, rule: RcRule, opt: _Options, depth, si, rough_s, bs, d_new, rr_q=None, geo=None,
                   w_here=None) -> dict:
    """BSDF sampling extends the path to x_{m+1} (m = ``depth`` + 1): is x_m the rc vertex of the continuing
    path? Returns the lanes' new rc-tracking fields (one stage: integrators/compiled.py ``candidate_scatter``).
    ``si``: the interaction at x_m, ``rough_s`` its rc-rule value with the sampled lobe (:func:`rc_vertex`, by
    the caller), ``geo`` / ``w_here``: x_m's values from :func:`vertex_events` (None: computed here)."""
    m = depth + 1
    has_rc = ln["rc_r"] > 0
    beta_rc = _w(has_rc, ln["beta_rc"] * bs.weight, ln["beta_rc"])
    found = ~has_rc & rc_edge(rule, ln["prev_rough"], ln.get("fp_w"), rough_s, ln["prev_p"], si.p)   # rc vertex x_m
    geo = _geo_in(ln, si) if geo is None else geo
    out = dict(rc_r=torch.where(found, torch.full_like(ln["rc_r"], m), ln["rc_r"]),
               rc_prim=torch.where(found, si.prim, ln["rc_prim"]),
               rc_bary=_w(found, ln["bary"], ln["rc_bary"]), rc_wi=_w(found, d_new, ln["rc_wi"]),
               rc_pk=torch.where(found, ln["prev_pdf"], ln["rc_pk"]), rc_pr=torch.where(found, bs.pdf, ln["rc_pr"]),
               rc_geo=torch.where(found, geo, ln["rc_geo"]),
               beta_rc=_w(found, torch.ones_like(beta_rc), beta_rc), prev_rough=rough_s)
    if rr_q is not None and opt.roulette:   # the engine divided beta by q (survivors; the others end)
        out["rr"] = ln["rr"] * rr_q
    if rule.footprint:   # the cone at x_m and its spread leaving x_m (grown by x_m's sampled lobe)
        out["fp_w"] = _w_here(rule, ln, si, m) if w_here is None else w_here
        out["fp_s"] = ln["fp_s"] + rough_s
    return out


def candidate_vertex(ctx, prim, bary, d, prev_p, prev_pdf, prev_delta, beta, eta, key, depth, p_env: float = 0.0,
                     emission: bool = True, nee: bool = True, rr: bool = False, last: bool = False,
                     scene_id: int | None = None, *, own: dict, rule: RcRule, opt: _Options, w_rows=None,
                     F_rows=None) -> FusedVertex:
    """One vertex x_m (m = ``depth`` + 1) of candidate generation for N lanes, from its hit (``prim`` (N,), ``bary``
    (N, 2)) to the next ray's hit, as one stage: the interaction, the emitter hit (``emission``), the shading, NEE
    with its shadow rays (``nee``), x_m's events and their streaming RIS (:func:`vertex_events`), then BSDF
    sampling, the throughput update, Russian roulette (``rr``), the continuation ray and the rc-vertex tracking
    of the continuing path (:func:`vertex_scatter`); ``last``: the vertex at max_depth (its emitter hit only).
    The arithmetic of the bounce engine's step-by-step body with the :class:`_Candidates` recorder, in the same
    order. ``own``: the recorder's own lane fields (:data:`_LANE_FIELDS` less the engine's, with ``rr`` /
    ``fp_*``), ``w_rows`` / ``F_rows`` the lanes' reservoir rows where an event is streamed (:func:`_routes`).

    Returns a :class:`~torch_restcv.tracing.bounce.FusedVertex` whose ``value`` is ``{"events": vertex_events'
    result or None, "lanes": vertex_scatter's new lane fields or None}``. The ``candidate_vertex`` stage of
    ``ctx.stages`` (integrators/compiled.py): compiled, the vertex is one graph with both ray queries inside (as
    ``pt``'s :func:`~torch_restcv.integrators.path.radiance_vertex`); the reservoir rows' gather and write-back,
    the compaction between vertices and the misses stay eager."""
    st = _bounce
    ln = dict(own, key=key, beta=beta, prev_p=prev_p, prev_pdf=prev_pdf, bary=bary)
    lit = st.vertex_lighting(ctx, prim, bary, d, prev_p, prev_pdf, prev_delta, key, depth, p_env, emission, nee, last,
                             scene_id)
    # x_m's rc-rule value, for the streamed NEE event
    rough_m = rc_vertex(rule, lit.v.bsdf) if lit.es is not None and _routes(opt, depth + 1)[1] == "reservoir" else None
    events = None
    if lit.ev is not None or lit.es is not None:
        events = vertex_events(key, ln, ctx, rule, opt, depth, lit.si, lit.ev, rough_m, lit.es, lit.vis, None, None,
                               w_rows, F_rows)
    caught = dict(events["bad"]) if events is not None else {}
    if last:
        return FusedVertex(value=dict(events=events, lanes=None), caught=caught)
    nxt = st.continue_path(ctx, lit.v, key, beta, eta, depth, rr, scene_id=scene_id)
    caught["restir_pt.bsdf_weight"] = nxt.caught
    geo, w_here = (events["geo"], events["w_here"]) if events is not None else (None, None)
    fields = vertex_scatter(key, ln, rule, opt, depth, lit.si, rc_vertex(rule, lit.v.bsdf, nxt.bs.delta), nxt.bs,
                            nxt.d, nxt.q, geo, w_here)
    return FusedVertex(value=dict(events=events, lanes=fields), caught=caught, beta=nxt.beta, eta=nxt.eta,
                       pdf=nxt.bs.pdf, delta=nxt.bs.delta, p=lit.si.p, d=nxt.d, alive=nxt.alive, hit=nxt.hit)


#: The lane fields the candidate stages read (with ``rr`` under candidate RR, ``fp_*`` under the footprint rule).
_LANE_FIELDS = ("key", "beta", "prev_p", "prev_pdf", "prev_rough", "bary", "rc_r", "rc_prim", "rc_bary", "rc_wi",
                "rc_pk", "rc_pr", "rc_geo", "beta_rc")
#: Those of them that are the engine's own (:func:`candidate_vertex` takes them as its positional arguments).
_ENGINE_FIELDS = frozenset({"key", "beta", "prev_p", "prev_pdf", "bary"})


class _Candidates(Recorder):
    """BounceEngine recorder of candidate generation: streams the events of path length >= n_min
    into the reservoir rows ``lanes.lane`` and tracks the rc vertex of the continuing path.

    Per-path fields it adds to the engine's lanes: ``prev_rough`` (previous vertex rough; camera:
    no), ``rc_r`` (rc vertex index of the continuing path, 0: none), ``rc_prim``, ``rc_bary``,
    ``rc_wi``, cached Jacobian terms ``rc_pk``, ``rc_pr``, ``rc_geo``, and ``beta_rc`` (throughput
    after the rc vertex). With the footprint criterion (``RcRule.footprint``) ``prev_rough`` is the
    previous vertex's lobe width and ``fp_w`` / ``fp_s`` / ``fp_d1`` carry its ray cone (width at
    x_{m-1}, spread leaving it, camera distance of x_1), as the shifts compute them.

    The hooks ``emission`` / ``nee`` / ``delta_nee`` only keep their inputs: ``end_vertex`` makes all the
    vertex's events in one stage (:func:`vertex_events`) and ``scatter`` is :func:`vertex_scatter`, so that
    with ``RenderConfig.compile`` a vertex's candidate work is two graphs (``ctx.stages``). Where the engine
    runs the fused stage (compiled, no delta lights, traceable shading) the whole vertex is one graph,
    :func:`candidate_vertex`, and :meth:`fused_vertex` books it in place of those hooks.
    """

    guard_site = "restir_pt"
    fused_stage = "candidate_vertex"   # with compiled stages, the whole vertex as one graph (:func:`candidate_vertex`)

    def __init__(self, ctx, res: _Stream, emitted, extra, rule: RcRule, n_min: int, direct_in_reservoir: bool,
                 guards: GuardStats, roulette: bool = False):
        self.ctx, self.res, self.emitted, self.extra, self.guards = ctx, res, emitted, extra, guards
        self.rule = rule
        self.emission_from, self.nee_from = n_min, n_min
        # Probability with which NEE picks the environment (0: no environment NEE, escapes unresampled).
        self.p_env = env_select_prob(ctx, rule.environment_nee)
        self.opt = _Options(n_min=n_min, direct_in_reservoir=direct_in_reservoir, p_env=self.p_env,
                            delta_ends=rule.delta_ends, roulette=roulette, count=guards.count)
        self.fields = _LANE_FIELDS + (("rr",) if roulette else ()) + (("fp_w", "fp_s", "fp_d1") if rule.footprint else ())
        self.vertices = 0          # path vertices shaded (the live lanes summed over the bounces)
        self._pending = {}         # the vertex's events (emission / nee / delta_nee inputs) until end_vertex
        self._x_m = (None, None)   # geo / w_here of the vertex, for its scatter

    def _ln(self, lanes) -> dict:
        return {k: getattr(lanes, k) for k in self.fields}

    def emission(self, lanes, si, m, ev):
        self._pending.update(si=si, ev=ev)

    def nee(self, lanes, v, m, es, visible):
        self._pending.update(si=v.si, bsdf=v.bsdf, es=es, vis=visible)

    def delta_nee(self, lanes, v, m, es, visible):
        self._pending.update(si=v.si, bsdf=v.bsdf, ds=es, dvis=visible)

    def _streamed(self, m: int, ev: bool, es: bool, ds: bool) -> set:
        """Which of x_m's events (``ev`` emitter hit, ``es`` NEE, ``ds`` delta NEE: present) go into the reservoir."""
        return {k for k, here, r in zip(("ev", "es", "ds"), (ev, es, ds), _routes(self.opt, m)) if here and r == "reservoir"}

    def end_vertex(self, lanes, m):
        self.vertices += len(lanes)
        ev, self._pending = self._pending, {}
        self._x_m = (None, None)
        if not ev:
            return
        streamed = self._streamed(m, *(ev.get(k) is not None for k in ("ev", "es", "ds")))
        w_rows, F_rows = self.res.rows(lanes.lane) if streamed else (None, None)
        # x_m's rc-rule value, for the NEE events that are streamed (the stage itself reads no BSDF)
        rough_m = rc_vertex(self.rule, ev["bsdf"]) if streamed & {"es", "ds"} else None
        out = self.ctx.stages.candidate_events(lanes.key, self._ln(lanes), self.ctx, self.rule, self.opt, m - 1, ev["si"],
                                               ev.get("ev"), rough_m, ev.get("es"), ev.get("vis"), ev.get("ds"),
                                               ev.get("dvis"), w_rows, F_rows)
        self._take(lanes, out)
        self._x_m = (out["geo"], out["w_here"])

    def fused_args(self, lanes, m, emission, nee, last):
        own = {k: getattr(lanes, k) for k in self.fields if k not in _ENGINE_FIELDS}
        rows = self.res.rows(lanes.lane) if self._streamed(m, emission, nee, False) else (None, None)   # (nee: not last)
        return dict(own=own, rule=self.rule, opt=self.opt, w_rows=rows[0], F_rows=rows[1])

    def fused_vertex(self, lanes, m, out):
        """:func:`candidate_vertex`'s result: the events go in as :meth:`end_vertex`'s, the lane fields as
        :meth:`scatter`'s."""
        self.vertices += len(lanes)
        if out.value["events"] is not None:
            self._take(lanes, out.value["events"])
        n = out.caught.get("restir_pt.bsdf_weight")
        if n is not None and self.guards.count:
            self.guards.add("restir_pt.bsdf_weight", n)
        for k, x in (out.value["lanes"] or {}).items():
            setattr(lanes, k, x)

    def _take(self, lanes, out: dict) -> None:
        """Book a :func:`vertex_events` result on the rows ``lanes.lane``: emission seen directly, the unresampled
        part, the guarded rows and the streamed events."""
        if out["emitted"] is not None:
            self.emitted.index_add_(0, lanes.lane, out["emitted"])
        for c in out["extra"]:
            self.extra.index_add_(0, lanes.lane, c)
        for site, n in out["bad"].items():
            self.guards.add(site, n)
        if out["w_sum"] is not None:
            self.res.commit(lanes.lane, out)

    def miss(self, lanes, miss, m):
        """The ray to x_m escaped (lanes ``miss``): an environment end of path length n = m."""
        if m < self.opt.n_min:
            return
        if self.p_env <= 0:   # BSDF sampling alone (w = 1), not resampled
            out = self.emitted if m == 1 else self.extra
            Le = self.ctx.environment.eval(lanes.d)
            out.index_add_(0, lanes.lane, lanes.beta * Le * miss.to(out.dtype).unsqueeze(-1))
            return
        d = lanes.d
        Le, w = environment_hit(self.ctx, d, lanes.prev_pdf, lanes.prev_delta, self.p_env)
        c = lanes.beta * Le * (w * miss.to(w.dtype)).unsqueeze(-1)
        if m == 1 or not (m >= 3 or self.opt.direct_in_reservoir):
            out = self.emitted if m == 1 else self.extra
            out.index_add_(0, lanes.lane, finite_or_zero(c, self.guards, "restir_pt.environment"))
            return
        # x_n is a direction: the edge x_{n-1} -> x_n is connectable when x_{n-1} is rough (an
        # infinite edge passes the near-field rule); its geometry factor is 1 (solid angle).
        rc_r = lanes.rc_r
        has_rc = rc_r > 0
        here = ~has_rc & rc_edge_to_direction(lanes.prev_rough)
        adj = has_rc & (rc_r == m - 1)
        fields = dict(
            key=lanes.key, n=torch.full_like(rc_r, m), nee_end=torch.zeros_like(has_rc), env_end=torch.ones_like(has_rc),
            delta_end=torch.zeros_like(has_rc),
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
        e = _event(fields, c, u, lanes.rr if self.opt.roulette else None, self.opt.count, "restir_pt.environment")
        if e["bad"] is not None:
            self.guards.add(e["site"], e["bad"])
        self.res.commit(lanes.lane, _select(*self.res.rows(lanes.lane), [e]))

    def scatter(self, lanes, v, m, bs, d_new, rr_q):
        """BSDF sampling extends the path to x_{m+1}: :func:`vertex_scatter`."""
        geo, w_here = self._x_m
        rough_s = rc_vertex(self.rule, v.bsdf, bs.delta)   # (the stage itself reads no BSDF)
        for k, x in self.ctx.stages.candidate_scatter(lanes.key, self._ln(lanes), self.rule, self.opt, m - 1, v.si, rough_s,
                                                      bs, d_new, rr_q, geo, w_here).items():
            setattr(lanes, k, x)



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
    rec = _Candidates(ctx, res, emitted, extra, rule, n_min, direct_in_reservoir, guards, roulette=rr_depth is not None)
    if rr_depth is not None:   # candidate RR (pt's roulette): lanes carry the product of survival probabilities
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
