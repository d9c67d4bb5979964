"""ReSTIR PT as a reuse domain of :mod:`torch_restcv.integrators.passes`: paths, the hybrid shift, the path CV.

The temporal and spatial passes themselves are :func:`~..passes.temporal_pass` and
:func:`~..passes.spatial_pass`; :class:`PathDomain` supplies the ReSTIR PT parts (docs/algorithm.md 2.2,
2.3, 4): the sample is a :class:`~torch_restcv.shift.PathSample`, the shift
:func:`~torch_restcv.shift.shift_paths` with its Jacobian, the target p̂ = lum(f), one categorical
pick over all candidates (:func:`~torch_restcv.reservoir.select_candidate`), and the control variate of
the CV modes (``cv``, :func:`torch_restcv.cv.cv_rules`), with g = f_p(T_{c→p} y_c), h = f_c(T_{p→c} y_p)
in the temporal pass:

    D̂_t = W_c [m_c f_c(y_c) - ω̄_c J_{c→p} g] + W_p [m_p J_{p→c} h - ω_p f_p(y_p)]
    ω̄_c = m_c if p̂_p(g) J_{c→p} > 0 else 0,   ω_p = m_p if the p → c shift succeeded else 1
    F   = (M_c F_c + M_p' (F_p + D̂_t)) / (M_c + M_p')                    (ReSTCV, ConstRatio, STCV)
    F   = m_c W_c f_c(y_c) + m_p W_p J_{p→c} h                           (Decoupled)

and, with g_ij = f_j(T_{i→j} y_i), in the spatial pass (merged by :class:`~..passes.CVMerge`):

    Ŝ_i^(j) = m_j W_j J_{j→i} h_ji + m̄_ij W_i f_i(y_i)                   (estimate of ∫f_i)
    Ŝ_j^(i) = ω_j W_j f_j(y_j) + ω̄_ij W_i J_{i→j} g_ij                   (estimate of ∫f_j)
              ω_j = m_j if the j → i shift succeeded else 1,  ω̄_ij = m̄_ij if q_ij > 0 else 0
    D̂_ij   = Ŝ_i^(j) - r_ij Ŝ_j^(i),   r_ij = min(ρ_i / ρ_j, 2) (ConstRatio round 0: 1)
    F_i     = (k F_i + Σ_j [r_ij F_j + D̂_ij]) / (N_v + k)              (ReSTCV, ConstRatio, STCV k = 1)
    F_i     = (F_i + Σ_j Ŝ_i^(j)) / (N_v + 1)                           (Decoupled)

F_j are the neighbours' values before this round (Jacobi).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional

import torch

from ...cv import CVRules, albedo_ratio
from ...numerics import GuardStats, finite_or_zero, finite_rows, saturate_f32
from ...reservoir import PathReservoir, contribution_weight, path_target, select_candidate
from ...sampling import Dim, Sampler, hash_uniform
from ...sampling.rng import Stream
from ...shift import PathSample, PrimaryHits, RcRule, shift_paths
from ...shift.hybrid import ShiftResult
from ...vecmath import put_, take
from ..context import RenderContext
from ..passes import CVMerge, Shifted, SpatialLinks, history_roulette, merge_terms, pair_weights, spatial_pass, \
    swapped_ends, temporal_mis

__all__ = ["PathDomain", "shift_nonempty", "spatial_reuse", "path_pair_terms", "path_temporal_terms", "path_spatial_pick"]


def shift_nonempty(ctx, ps, dst: PrimaryHits, W: torch.Tensor, rule, guards) -> ShiftResult:
    """:func:`~torch_restcv.shift.shift_paths` of the samples with W > 0 only (the others cost nothing).

    The lanes with W <= 0 get f = 0, J = 0, valid False and their own sample as a placeholder:
    in the Disable mode every use of such a shift is multiplied by that W = 0 (a resampling
    weight, or a canonical weight whose sample has W = 0), so the reuse result is that of shifting
    them all. Not for the CV modes, whose ω fallbacks and finiteness tests see every lane.
    """
    rows = torch.nonzero(W > 0).flatten()
    n = W.shape[0]
    if rows.numel() == n:
        return shift_paths(ctx, ps, dst, rule, guards)
    f = torch.zeros(n, 3, device=W.device)
    jac = torch.zeros(n, device=W.device)
    valid = torch.zeros(n, dtype=torch.bool, device=W.device)
    sample = ps.clone()
    if rows.numel():
        r = shift_paths(ctx, ps[rows], dst[rows], rule, guards)
        f[rows], jac[rows], valid[rows] = r.f.to(f.dtype), r.jac.to(jac.dtype), r.valid
        sample.scatter_(rows, r.sample)
    return ShiftResult(f=f, jac=jac, valid=valid, sample=sample)


def _shifted(r: ShiftResult) -> Shifted:
    return Shifted(p_hat=path_target(r.f), jac=r.jac, valid=r.valid, data=r)


@dataclass
class PathDomain:
    """ReSTIR PT's reuse domain for one frame (see the module docstring).

    Attributes:
        ctx: this frame's scene context.
        settings: :class:`~torch_restcv.config.PTReuseSettings`.
        shift_rule: the rc-vertex rule and shift of :func:`~torch_restcv.shift.shift_paths`.
        sampler: this frame's sampler (the reuse decisions' random numbers).
        vbuf: this frame's V-buffer; ``prev_vbuf`` last frame's (temporal pass).
        cv: the switches of the CV mode (None: Disable, plain ReSTIR PT).
        guards: counters of the numerical guards.
    """

    ctx: RenderContext
    settings: object
    shift_rule: RcRule
    sampler: Sampler
    vbuf: PrimaryHits
    cv: Optional[CVRules] = None
    guards: Optional[GuardStats] = None
    prev_vbuf: Optional[PrimaryHits] = None
    albedo: Optional[torch.Tensor] = None        # (P, 3) ρ at the primary hits (CV ratios, docs 4.4)
    round_index: int = 0                         # spatial round (its RNG stream)
    spatial_shift_count: int = 0                 # spatial shifts evaluated (2 per pair or reciprocal edge)

    @property
    def resamples(self) -> bool:
        return self.cv is None or self.cv.resample

    def _shift(self, ctx, ps, dst, W):
        # Without CV terms only the samples with W > 0 need shifting (shift_nonempty).
        if self.cv is None:
            return shift_nonempty(ctx, ps, dst, W, self.shift_rule, self.guards)
        return shift_paths(ctx, ps, dst, self.shift_rule, self.guards)

    # ---- temporal ------------------------------------------------------------------------------
    def temporal_shifts(self, c, q, Wq, idx, p, prev_ctx):
        """y_c → p onto last frame's V-buffer (in last frame's scene when shapes moved), y_p → c: one shift
        batch of both directions where both are in this frame's scene."""
        if prev_ctx is not None:
            a = self._shift(prev_ctx, c.sample, self.prev_vbuf[p], c.W)
            b = self._shift(self.ctx, q.sample, self.vbuf[idx], Wq)
            return _shifted(a), _shifted(b)
        m = idx.numel()
        r = self._shift(self.ctx, PathSample.cat([c.sample, q.sample]), PrimaryHits.cat([self.prev_vbuf[p], self.vbuf[idx]]),
                        torch.cat([c.W, Wq]))
        return _shifted(r[:m]), _shifted(r[m:])

    def temporal_merge(self, cur, idx, c, q, Wq, Mc, Mp, ph_c, ph_p, a, b, keep):
        """Resample {y_c, y_p} and update F at the accepted pixels ``idx``: the ``path_temporal_terms`` stage of
        ``ctx.stages`` (:func:`path_temporal_terms`), then the selected sample's scatter (STCV: only M and F)."""
        out = cur.clone()
        cv, ra, rb = self.cv, a.data, b.data
        want_F = cv is not None and cv.output_F
        u = None
        if self.resamples:   # (the accepted pixels' own streams: idx are pixel indices)
            u = Sampler.uniform(self.sampler.key(idx, int(Stream.TEMPORAL_REUSE)), 0, Dim.RESERVOIR, 1)[:, 0]
        rows = (q.W, q.f, c.F, q.F, ra.f) if want_F else None
        pick, f, W, F, caught = self.ctx.stages.path_temporal_terms(
            Mc, Mp, ph_c, ph_p, c.W, Wq, a.p_hat, a.jac, b.p_hat, b.jac, b.valid, c.f, rb.f, keep, u, rows,
            decoupled=bool(want_F and cv.decoupled))
        if self.guards is not None:
            self.guards.book(caught)
        if want_F:
            put_(out.F, idx, F)
        if not self.resamples:  # STCV: keep the fresh sample and W, accumulate M
            put_(out.M, idx, Mc + Mp)
            return out
        out.sample.scatter_(idx, rb.sample.where(pick, c.sample))
        put_(out.f, idx, f), put_(out.W, idx, W), put_(out.M, idx, Mc + Mp)
        return out

    # ---- spatial -------------------------------------------------------------------------------
    def _shift_pairs(self, res, src, dst, W):
        """The samples of the pixels ``src`` shifted onto the V-buffer of ``dst`` (both (m,)), where ``W`` > 0
        (:meth:`_shift`): one batch (every pair of a spatial round, both directions)."""
        return self._shift(self.ctx, res.sample[src], self.vbuf[dst], W)

    def spatial_shifts(self, res, idx, jj, W_src):
        """y_i -> j and y_j -> i of the pairs (idx, jj) (m,), in one shift batch of 2 m lanes."""
        m = idx.numel()
        r = self._shift_pairs(res, torch.cat([idx, jj]), torch.cat([jj, idx]), torch.cat([res.W[idx], W_src[jj]]))
        return _shifted(r[:m]), _shifted(r[m:])

    def spatial_shifts_reciprocal(self, res, lo, hi, W_src):
        """The ``reciprocal`` pattern: both shifts of the edges (lo, hi) once, y_lo -> hi and y_hi -> lo, laid
        out as :meth:`spatial_shifts` of the pairs idx = (lo, hi), jj = (hi, lo): a = (y_lo->hi, y_hi->lo),
        b = a with its halves swapped. Each sample is shifted where its own W > 0 (it is a canonical sample at
        one end)."""
        src = torch.cat([lo, hi])
        a = _shifted(self._shift_pairs(res, src, torch.cat([hi, lo]), res.W[src]))
        return a, swapped_ends(a)

    def spatial_collector(self, res, slots: int) -> "_PathCandidates":
        return _PathCandidates(self, res, slots)

    def spatial_pair_terms(self, res, idx, jj, a: Shifted, b: Shifted, p_hat, W_src, n: float, cv: bool):
        """The pairs' weights and, with ``cv``, their merge terms: the ``path_pair_terms`` stage of
        ``ctx.stages`` (:func:`path_pair_terms`) on the pairs' rows, gathered here. Returns ``(M_j, m̄, m_j, w,
        kept)``, ``kept`` :func:`~..passes.merge_terms`' terms with the update rounds' ratios (or None)."""
        Mi, Mj = take(res.M, idx), take(res.M, jj)
        pair = (Mi, Mj, take(p_hat, idx), take(p_hat, jj), take(W_src, jj), a.p_hat, a.jac, b.p_hat, b.jac, b.valid)
        if not cv:
            return (Mj, *self.ctx.stages.path_pair_terms(*pair, n=n)[:3], None)
        c, ra, rb = self.cv, a.data, b.data
        rows = (take(res.W, idx), take(res.W, jj), take(res.f, idx), take(res.f, jj), take(res.F, jj),
                take(self.albedo, idx), take(self.albedo, jj), ra.f, rb.f)
        mbar, m_j, w, kept = self.ctx.stages.path_pair_terms(*pair, n=n, cv=rows, decoupled=c.decoupled,
                                                             ratio_round0=c.ratio_round0, ratio_update=c.ratio_update)
        return Mj, mbar, m_j, w, kept


def path_pair_terms(Mi, Mj, p_i, p_j, W_src_j, q_a, jac_a, h_b, jac_b, valid_b, n: float, cv=None,
                    decoupled: bool = False, ratio_round0: bool = True, ratio_update: bool = True):
    """ReSTIR PT's spatial pair terms, one fixed-shape pass over the m pairs (i, j) (every tensor gathered at them):
    :func:`~..passes.pair_weights` and, with ``cv`` = (W_i, W_j, f_i, f_j, F_j, ρ_i, ρ_j, f(T y_i), f(T y_j)) of
    the pairs, the pair's CV estimates and difference (module docstring)

        Ŝ_i^(j) = m_j W_j J_{j→i} h_ji + m̄_ij W_i f_i(y_i),   Ŝ_j^(i) = ω_j W_j f_j(y_j) + ω̄_ij W_i J_{i→j} g_ij
        D̂_ij = Ŝ_i^(j) - r_ij Ŝ_j^(i)            (Decoupled: Ŝ_i^(j) alone, no ratio, no history term)

    as :func:`~..passes.merge_terms` of (F_j, D̂_ij, weight 1, r_ij on F_j) with the update rounds' r_ij.
    Returns ``(m̄, m_j, w, kept)``: ``kept`` = (term, den, D, good, r of the updates, dropped) or None.

    The ``path_pair_terms`` stage of ``ctx.stages`` (integrators/compiled.py): compiled, one graph.
    """
    mbar, m_j, w = pair_weights(Mi, Mj, p_i, p_j, W_src_j, q_a, jac_a, h_b, jac_b, valid_b, n)
    if cv is None:
        return mbar, m_j, w, None
    W_i, W_j, f_i, f_j, F_j, rho_i, rho_j, g_ij, h_ji = cv
    Wi, Wj = W_i.unsqueeze(-1), W_j.unsqueeze(-1)
    S_i = Wj * (m_j * jac_b).unsqueeze(-1) * h_ji + Wi * mbar.unsqueeze(-1) * f_i
    if decoupled:   # F_i ← (F_i + Σ_j Ŝ_i^(j)) / (N_v + 1): no history term, ratio or difference
        term, den, D, good, bad = merge_terms(None, S_i)
        return mbar, m_j, w, (term, den, D, good, None, bad)
    omega_j = torch.where(valid_b, m_j, torch.ones_like(m_j))                       # ω_j
    omega_bar = torch.where(q_a * jac_a > 0, mbar, torch.zeros_like(mbar))        # ω̄_ij (q_a = p̂(g_ij))
    S_j = Wj * omega_j.unsqueeze(-1) * f_j + Wi * (omega_bar * jac_a).unsqueeze(-1) * g_ij
    r = albedo_ratio(rho_i, rho_j)
    r0 = r if ratio_round0 else torch.ones_like(r)
    term, den, D, good, bad = merge_terms(F_j, S_i - r0 * S_j, None, r0)
    return mbar, m_j, w, (term, den, D, good, r if ratio_update else torch.ones_like(r), bad)


def path_temporal_terms(Mc, Mp, ph_c, ph_p, W_c, Wq, q_a, jac_a, h_b, jac_b, valid_b, f_c, f_b, keep=None, u=None,
                        cv=None, decoupled: bool = False):
    """ReSTIR PT's temporal reuse at the m accepted pixels as one fixed-shape pass (every tensor gathered at them):
    the Talbot weights (:func:`~..passes.temporal_mis`), the resampling weights w_c = p̂_c(y_c) W_c m_c and
    w_p = p̂_c(T y_p) J W_p m_p (non-finite: 0) with the history roulette of ``keep``
    (:func:`~..passes.history_roulette`), the pick of {y_c, y_p} with the uniforms ``u`` (None: STCV, no pick) and
    its W, and with ``cv`` = (W_p, f_p(y_p), F_c, F_p, f_p(T y_c)) the update of F (module docstring; non-finite:
    F_c). ``f_c`` / ``f_b`` are f_c(y_c) and f_c(T y_p).

    Returns ``(pick, f, W, F, caught)``: whether y_p was picked (m,) bool, its integrand (m, 3) and W (m,) (None
    without ``u``), F (m, 3) or None, and the rows the guards caught (site -> count), for the caller to book.

    The ``path_temporal_terms`` stage of ``ctx.stages`` (integrators/compiled.py): compiled, one graph.
    """
    caught = GuardStats()
    m_c, m_p = temporal_mis(Mc, Mp, ph_c, ph_p, W_c, q_a, jac_a, h_b, jac_b, valid_b)
    w_c = ph_c * W_c * m_c
    w_p, good = finite_rows(h_b * jac_b * Wq * m_p)
    caught.add("restir_pt.temporal_weight", (~good).sum())
    w_p = history_roulette(w_p, keep)
    F = None
    if cv is not None:
        F = _temporal_F(W_c, m_c, m_p, f_c, Mc, Mp, q_a, jac_a, h_b, jac_b, valid_b, f_b, *cv, decoupled, caught)
    if u is None:
        return None, None, None, F, dict(caught.counts)
    k, total = select_candidate(torch.stack([w_c, w_p], 1), u)
    pick = k == 1
    f = torch.where(pick.unsqueeze(-1), f_b, f_c)
    total = saturate_f32(total, caught, "restir_pt.w_sum_overflow")
    return pick, f, contribution_weight(total, path_target(f)), F, dict(caught.counts)


def _temporal_F(W_c, m_c, m_p, f_c, Mc, Mp, q_a, jac_a, h_b, jac_b, valid_b, f_b, W_q, f_q, F_c, F_q, f_a,
                decoupled: bool, caught: GuardStats) -> torch.Tensor:
    """Temporal update of the accumulated estimate F (module docstring; ``q_a`` = p̂_p(T y_c) = lum f_a). Non-finite:
    keep F_c (counted in ``caught``)."""
    Wc, Wp = W_c.unsqueeze(-1), W_q.unsqueeze(-1)
    # ---- Current-domain estimate of ∫f_c from both samples (Talbot MIS) -------------------------
    s_c = Wc * m_c.unsqueeze(-1) * f_c + Wp * (m_p * jac_b).unsqueeze(-1) * f_b
    if decoupled:
        F = s_c
    else:
        # ---- Previous-domain estimate of ∫f_p with the same weights, ω / ω̄ fallbacks ----------
        omega_bar = torch.where(q_a * jac_a > 0, m_c, torch.zeros_like(m_c))     # ω̄_c
        omega_p = torch.where(valid_b, m_p, torch.ones_like(m_p))                 # ω_p
        s_p = Wc * (omega_bar * jac_a).unsqueeze(-1) * f_a + Wp * omega_p.unsqueeze(-1) * f_q
        D = s_c - s_p
        F = (Mc.unsqueeze(-1) * F_c + Mp.unsqueeze(-1) * (F_q + D)) / (Mc + Mp).unsqueeze(-1)
    bad = ~torch.isfinite(F).all(-1)
    caught.add("restcv.temporal", bad.sum())
    return torch.where(bad.unsqueeze(-1), F_c, F)


_SAMPLE_FIELDS = tuple(f.name for f in dataclasses.fields(PathSample))


class _PathCandidates:
    """The spatial pass's candidates, resampled at once at the end: per slot its weights (P,) and, per pixel,
    the row of its candidate in the pool [the round's reservoirs (P rows); the round's shifted samples], so
    that the selected sample is one row gather from the pool (no per-slot copy of the reservoirs' samples).
    A slot without pairs has weight 0 and the pixel's own row everywhere (never picked)."""

    def __init__(self, dom: PathDomain, res: PathReservoir, slots: int):
        self.dom, self.res = dom, res
        P, dev = res.W.shape[0], res.W.device
        self.weights = [torch.zeros(P, device=dev) for _ in range(slots)]
        self.pool_rows = [torch.arange(P, device=dev) for _ in range(slots)]
        self.shifted: Optional[ShiftResult] = None      # the round's shifts (b.data), rows P.. of the pool

    def add(self, slot, idx, jj, w, b: Shifted, rows):
        put_(self.weights[slot], idx, finite_or_zero(w, self.dom.guards, "restir_pt.spatial_weight"))
        self.shifted = b.data                        # (the same batch for every slot of the round)
        P = self.res.W.shape[0]
        lanes = take(torch.arange(b.p_hat.shape[0], device=w.device), rows)
        put_(self.pool_rows[slot], idx, P + lanes)   # a pixel without this neighbour: its own row (weight 0)

    def finish(self, w_c, n_valid, M) -> PathReservoir:
        """Resample canonical + neighbours; W = (Σ w / p̂(y)) / (N_v + 1) (:func:`path_spatial_pick`)."""
        res, dom = self.res, self.dom
        P = res.W.shape[0]
        pix = torch.arange(P, device=w_c.device)
        stream = dom.sampler.key(pix, int(Stream.SPATIAL_REUSE) + dom.round_index)
        u = Sampler.uniform(stream, 0, Dim.RESERVOIR, 1)[:, 0]
        pool = None if self.shifted is None else (self.pool_rows, self.shifted.sample, self.shifted.f)
        sample, f, W = path_spatial_pick(w_c, self.weights, u, res.sample, res.f, n_valid, pool, dom.guards)
        return PathReservoir(sample=sample, f=f, W=W, M=M, F=res.F)

    def keep(self, M) -> PathReservoir:
        """STCV: the pixel's own sample and W; M still accumulates."""
        res = self.res
        return PathReservoir(sample=res.sample, f=res.f, W=res.W, M=M, F=res.F)


def path_spatial_pick(w_c, weights: list, u, own: PathSample, f_own, n_valid, pool=None,
                      guards: Optional[GuardStats] = None):
    """The end of ReSTIR PT's spatial round as one fixed-shape pass over the P pixels: the pick among the canonical
    sample (weight ``w_c``) and the neighbours' shifted samples (``weights``: one (P,) tensor per slot, 0 where the
    slot has no pair) with the uniforms ``u``, the picked sample and integrand, and W = (Σ w / p̂(y)) / (N_v + 1).
    ``pool`` = (rows, shifted samples, their integrands): per slot the row of each pixel's candidate in the pool
    [the reservoirs' samples ``own``, ``f_own`` (P rows); the round's shifted samples], or None (no pair: every
    pixel keeps its own sample).

    Returns ``(sample, f, W)``; ``guards`` counts the totals saturated at the float32 maximum. Eager in both modes:
    as a compiled graph it took 1.5x the eager time (the pool's gathers of the sample's 14 fields run as scalar
    loops; docs/performance.md, tenth session).
    """
    k, total = select_candidate(torch.stack([w_c, *weights], 1), u)
    total = saturate_f32(total, guards, "restir_pt.w_sum_overflow")
    if pool is None:
        sample, f = own, f_own
    else:   # candidate k of pixel i: row rows[k - 1][i] of the pool (k = 0: i's own sample)
        rows, shifted, f_shifted = pool
        pix = torch.arange(w_c.shape[0], device=w_c.device)
        row = torch.stack([pix, *rows]).gather(0, k.unsqueeze(0)).squeeze(0)
        # the shifted samples in the reservoirs' dtypes (as a scatter into them casts)
        shifted = PathSample(**{n: getattr(shifted, n).to(getattr(own, n).dtype) for n in _SAMPLE_FIELDS})
        sample = PathSample.cat([own, shifted])[row]
        f = torch.cat([f_own, f_shifted.to(f_own.dtype)]).index_select(0, row)
    # N_v + 1 divides after the finaliser (the rounding order of ReSTIR PT's frames since its first version).
    return sample, f, contribution_weight(total, path_target(f)) / (n_valid + 1.0)


def spatial_reuse(dom: PathDomain, res: PathReservoir, width: int, height: int, table: torch.Tensor | None = None,
                  k: float = 1.0, view_height: Optional[int] = None) -> tuple[PathReservoir, SpatialLinks | None]:
    """One round of pairwise-MIS spatial reuse (:func:`~..passes.spatial_pass` over :class:`PathDomain`).

    With a CV mode F is merged with centre weight ``k`` (``cv.center_k``; else 1) and the neighbour links
    for :func:`~..passes.spatial_update` are returned (None without).
    """
    P = width * height
    pix = torch.arange(P, device=res.W.device)
    stream = dom.sampler.key(pix, int(Stream.SPATIAL_REUSE) + dom.round_index)   # reuse decisions: never a path's stream
    cv = dom.cv if dom.cv is not None and dom.cv.output_F else None
    merge = CVMerge(P, res.W.device, dom.guards, "restcv.spatial", links=True) if cv is not None else None
    out, _ = spatial_pass(dom, res, dom.vbuf, width, height, hash_uniform(stream, 7), table, view_height, merge,
                          center=(k if cv is not None and cv.center_k else 1.0))
    return out, (merge.links() if merge is not None else None)
