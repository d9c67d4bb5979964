"""ReSTIR PT as a reuse domain of :mod:`torch_restcv.integrators.passes`: paths, the hybrid shift, the path CV.

The temporal and spatial passes themselves are :func:`~..passes.temporal_pass` and
:func:`~..passes.spatial_pass`; :class:`PathDomain` supplies the ReSTIR PT parts (docs/algorithm.md 2.2,
2.3, 4): the sample is a :class:`~torch_restcv.shift.PathSample`, the shift
:func:`~torch_restcv.shift.shift_paths` with its Jacobian, the target p̂ = lum(f), one categorical
pick over all candidates (:func:`~torch_restcv.reservoir.resample_paths`), and the control variate of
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
from ...numerics import GuardStats, finite_or_zero, saturate_f32
from ...reservoir import PathReservoir, contribution_weight, path_target, resample_paths, select_candidate
from ...sampling import Dim, Sampler, hash_uniform
from ...sampling.rng import Stream
from ...shift import PathSample, PrimaryHits, RcRule, shift_paths
from ...shift.hybrid import ShiftResult
from ...vecmath import put_, take
from ..context import RenderContext
from ..passes import CVMerge, Shifted, SpatialLinks, spatial_pass, swapped_ends

__all__ = ["PathDomain", "shift_nonempty", "spatial_reuse"]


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

    def temporal_weights(self, m_c, m_p, ph_c, c, b: Shifted, Wq):
        w_c = ph_c * c.W * m_c
        w_p = finite_or_zero(b.p_hat * b.jac * Wq * m_p, self.guards, "restir_pt.temporal_weight")
        return w_c, w_p

    def temporal_merge(self, cur, idx, c, q, Wq, Mc, Mp, m_c, m_p, a, b, w_c, w_p):
        out = cur.clone()
        if self.cv is not None and self.cv.output_F:
            put_(out.F, idx, self._temporal_F(c, q, Mc, Mp, m_c, m_p, a.data, b.data))
        if not self.resamples:  # STCV: keep the fresh sample and W, accumulate M
            put_(out.M, idx, Mc + Mp)
            return out
        pix = torch.arange(self.vbuf.p.shape[0], device=idx.device)
        u = Sampler.uniform(self.sampler.key(take(pix, idx), int(Stream.TEMPORAL_REUSE)), 0, Dim.RESERVOIR, 1)[:, 0]
        total, sample, f = resample_paths(u, [w_c, w_p], [c.sample, b.data.sample], [c.f, b.data.f], self.guards)
        out.sample.scatter_(idx, sample)
        put_(out.f, idx, f), put_(out.W, idx, contribution_weight(total, path_target(f))), put_(out.M, idx, Mc + Mp)
        return out

    def _temporal_F(self, c, q, Mc, Mp, m_c, m_p, a: ShiftResult, b: ShiftResult) -> torch.Tensor:
        """Temporal update of the accumulated estimate F (module docstring). Non-finite: keep F_c."""
        cv = self.cv
        Wc, Wp = c.W.unsqueeze(-1), q.W.unsqueeze(-1)
        # ---- Current-domain estimate of ∫f_c from both samples (Talbot MIS) -------------------------
        s_c = Wc * m_c.unsqueeze(-1) * c.f + Wp * (m_p * b.jac).unsqueeze(-1) * b.f
        if cv.decoupled:
            F = s_c
        else:
            # ---- Previous-domain estimate of ∫f_p with the same weights, ω / ω̄ fallbacks ----------
            omega_bar = torch.where(path_target(a.f) * a.jac > 0, m_c, torch.zeros_like(m_c))   # ω̄_c
            omega_p = torch.where(b.valid, m_p, torch.ones_like(m_p))                            # ω_p
            s_p = Wc * (omega_bar * a.jac).unsqueeze(-1) * a.f + Wp * omega_p.unsqueeze(-1) * q.f
            D = s_c - s_p
            F = (Mc.unsqueeze(-1) * c.F + Mp.unsqueeze(-1) * (q.F + D)) / (Mc + Mp).unsqueeze(-1)
        bad = ~torch.isfinite(F).all(-1)
        if self.guards is not None:
            self.guards.add("restcv.temporal", bad.sum())
        return torch.where(bad.unsqueeze(-1), c.F, F)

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
        return _PathCandidates(self, res)

    def spatial_cv_terms(self, res, idx, jj, a: Shifted, b: Shifted, mbar, m_j, W_src):
        """The pair's CV terms for :meth:`CVMerge.add`: (F_j, D̂_ij, weight 1, r_ij on F_j, r_ij of the updates)."""
        cv, a, b = self.cv, a.data, b.data
        Wi, Wj = take(res.W, idx).unsqueeze(-1), take(res.W, jj).unsqueeze(-1)
        S_i = Wj * (m_j * b.jac).unsqueeze(-1) * b.f + Wi * mbar.unsqueeze(-1) * take(res.f, idx)
        if cv.decoupled:   # F_i ← (F_i + Σ_j Ŝ_i^(j)) / (N_v + 1): no history term, ratio or difference
            return None, S_i, None, None, None
        omega_j = torch.where(b.valid, m_j, torch.ones_like(m_j))                          # ω_j
        omega_bar = torch.where(path_target(a.f) * a.jac > 0, mbar, torch.zeros_like(mbar))  # ω̄_ij
        S_j = Wj * omega_j.unsqueeze(-1) * take(res.f, jj) + Wi * (omega_bar * a.jac).unsqueeze(-1) * a.f
        r = albedo_ratio(take(self.albedo, idx), take(self.albedo, jj))
        r0 = r if cv.ratio_round0 else torch.ones_like(r)
        return take(res.F, jj), S_i - r0 * S_j, None, r0, (r if cv.ratio_update else torch.ones_like(r))


_SAMPLE_FIELDS = tuple(f.name for f in dataclasses.fields(PathSample))


class _PathCandidates:
    """The spatial pass's candidates, resampled at once at the end: per slot its weights (P,) and, per pixel,
    the row of its candidate in the pool [the round's reservoirs (P rows); the round's shifted samples], so
    that the selected sample is one row gather from the pool (no per-slot copy of the reservoirs' samples)."""

    def __init__(self, dom: PathDomain, res: PathReservoir):
        self.dom, self.res = dom, res
        self.weights, self.pool_rows = [], []
        self.shifted: Optional[ShiftResult] = None      # the round's shifts (b.data), rows P.. of the pool

    def add(self, slot, idx, jj, w, b: Shifted, rows):
        P = self.res.W.shape[0]
        w_j = torch.zeros(P, device=w.device)
        put_(w_j, idx, finite_or_zero(w, self.dom.guards, "restir_pt.spatial_weight"))
        self.shifted = b.data                        # (the same batch for every slot of the round)
        lanes = take(torch.arange(b.p_hat.shape[0], device=w.device), rows)
        row = torch.arange(P, device=w.device)        # a pixel without this neighbour: its own row (weight 0)
        put_(row, idx, P + lanes)
        self.weights.append(w_j)
        self.pool_rows.append(row)

    def finish(self, w_c, n_valid, M) -> PathReservoir:
        """Resample canonical + neighbours; W = (Σ w / p̂(y)) / (N_v + 1)."""
        res, dom = self.res, self.dom
        P = res.W.shape[0]
        pix = torch.arange(P, device=w_c.device)
        stream = dom.sampler.key(pix, int(Stream.SPATIAL_REUSE) + dom.round_index)
        u = Sampler.uniform(stream, 0, Dim.RESERVOIR, 1)[:, 0]
        k, total = select_candidate(torch.stack([w_c] + self.weights, 1), u)
        total = saturate_f32(total, dom.guards, "restir_pt.w_sum_overflow")
        if self.shifted is None:
            sample, f = res.sample, res.f
        else:   # candidate k of pixel i: row pool_rows[k - 1][i] of the pool (k = 0: i's own sample)
            row = torch.stack([pix] + self.pool_rows).gather(0, k.unsqueeze(0)).squeeze(0)
            own = res.sample   # the shifted samples in the reservoirs' dtypes (as a scatter into them casts)
            shifted = PathSample(**{n: getattr(self.shifted.sample, n).to(getattr(own, n).dtype) for n in _SAMPLE_FIELDS})
            sample = PathSample.cat([own, shifted])[row]
            f = torch.cat([res.f, self.shifted.f.to(res.f.dtype)]).index_select(0, row)
        # N_v + 1 divides after the finaliser (the rounding order of ReSTIR PT's frames since its first version).
        W = contribution_weight(total, path_target(f)) / (n_valid + 1.0)
        return PathReservoir(sample=sample, f=f, W=W, M=M, F=res.F)

    def keep(self, M) -> PathReservoir:
        """STCV: the pixel's own sample and W; M still accumulates."""
        res = self.res
        return PathReservoir(sample=res.sample, f=res.f, W=res.W, M=M, F=res.F)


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
