"""Spatial reuse with pairwise MIS (docs/algorithm.md 2.3; Lin et al. 2022, GRIS with pairwise MIS).

For the canonical pixel i and each valid neighbour j (Python loop over neighbours only):

    q_ij  = p̂_j(T_{i->j} y_i) J_{i->j}
    m̄_ij = (M_i p̂_i(y_i)/N) / (q_ij M_j + M_i p̂_i(y_i)/N)             (1 when q_ij = 0)
    h_ji  = f_i(T_{j->i} y_j)
    m_j   = (M_j p̂_j(y_j)/J_{j->i}) / (M_j p̂_j(y_j)/J_{j->i} + M_i p̂_i(h_ji)/N)   (0 on failure)
    w_j   = p̂_i(h_ji) J_{j->i} W_j m_j,   w_c = p̂_i(y_i) W_i (1 + sum_j m̄_ij)   (resampling weights)
    W     = sum w / p̂_i(y) / (N_v + 1),   M = M_i + sum_j M_j

N is the configured neighbour count, N_v the number of valid neighbours. The neighbour pattern,
rejection test and pairwise weights are the shared ones of :mod:`torch_restcv.integrators.screen`.

Control variates (``cv``, :func:`torch_restcv.cv.cv_rules`), with g_ij = f_j(T_{i->j} y_i):

    Ŝ_i^(j) = m_j W_j J_{j->i} h_ji + m̄_ij W_i f_i(y_i)                   (estimate of ∫f_i)
    Ŝ_j^(i) = ω_j W_j f_j(y_j) + ω̄_ij W_i J_{i->j} g_ij                   (estimate of ∫f_j)
              ω_j = m_j if the j -> i shift succeeded else 1,  ω̄_ij = m̄_ij if q_ij > 0 else 0
    D̂_ij   = Ŝ_i^(j) - r_ij Ŝ_j^(i),   r_ij = min(ρ_i / ρ_j, 2) (ConstRatio round 0: 1)
    F_i     = (k F_i + sum_j [r_ij F_j + D̂_ij]) / (N_v + k)              (ReSTCV, ConstRatio, STCV k = 1)
    F_i     = (F_i + sum_j Ŝ_i^(j)) / (N_v + 1)                           (Decoupled)

F_j are the neighbours' values before this round (Jacobi). :func:`spatial_update` iterates only
the CV with the stored sum_j D̂_ij (``spatial_update_rounds`` > 1, docs/algorithm.md 2.4).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ...cv import albedo_ratio
from ...numerics import finite_or_zero, safe_div
from ...reservoir import PathReservoir, path_target, resample_paths
from ...sampling import Dim, Sampler, hash_uniform
from ...sampling.rng import Stream
from ...shift import PrimaryHits, shift_paths
from ...shift.hybrid import ShiftResult
from ..screen import pairwise_canonical_weight, pairwise_neighbor_weight, similar, spatial_neighbors
from .passes import ReusePass

__all__ = ["spatial_reuse", "spatial_update", "SpatialLinks", "shift_nonempty"]


@dataclass
class SpatialLinks:
    """The valid neighbour pairs of one spatial round, kept for the update rounds.

    Shapes: pairs is a list over neighbour slots of (idx (V,), jj (V,), r (V, 3)) canonical pixels,
    their neighbours and the ratios applied to F_j; D_sum (P, 3) sum_j D̂_ij; n_valid (P,) N_v.
    """

    pairs: list
    D_sum: torch.Tensor
    n_valid: torch.Tensor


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


def spatial_reuse(rp: ReusePass, res: PathReservoir, prim: PrimaryHits, round_index: int = 0,
                  table: torch.Tensor | None = None, k: float = 1.0,
                  albedo: torch.Tensor | None = None) -> tuple[PathReservoir, SpatialLinks | None]:
    """One round of pairwise-MIS spatial reuse over all P = width * height pixels.

    ``rp.cv`` (None: Disable) selects the CV update of F with centre weight ``k`` and the (P, 3)
    primary-hit ``albedo`` for the ratios; ``table`` is the disk pattern's offset table
    (:func:`~torch_restcv.integrators.screen.disk_offsets`). Returns the new reservoirs and, with a
    CV mode, the neighbour links for :func:`spatial_update`.
    """
    ctx, s, cv, guards = rp.ctx, rp.settings, rp.cv, rp.guards
    width, height = rp.width, rp.height
    dev = res.W.device
    P = width * height
    pix = torch.arange(P, device=dev)
    stream = rp.sampler.key(pix, int(Stream.SPATIAL_REUSE) + round_index)   # reuse decisions: never a path's stream
    nbr, on = spatial_neighbors(width, height, hash_uniform(stream, 7), int(s.neighbors), s.radius, table, s.pattern,
                                rp.view_height)
    n_cfg = float(nbr.shape[0])
    ph_i = path_target(res.f)
    mbar_sum = torch.zeros(P, device=dev)
    n_valid = torch.zeros(P, device=dev)
    M_new = res.M.clone()
    weights, samples, fs = [], [], []
    cv = cv if cv is not None and cv.output_F else None
    if cv is not None:
        F_sum = torch.zeros_like(res.F)          # sum_j [r_ij F_j + D̂_ij]  (Decoupled: sum_j Ŝ_i^(j))
        D_sum = torch.zeros_like(res.F)          # sum_j D̂_ij (update rounds)
        n_cv = torch.zeros(P, device=dev)        # neighbours with a finite CV term
        pairs = []

    def shift(ps, dst, W):   # without CV terms, only the samples with W > 0 need shifting
        if cv is not None:
            return shift_paths(ctx, ps, dst, rp.shift_rule, guards)
        return shift_nonempty(ctx, ps, dst, W, rp.shift_rule, guards)

    for slot in range(nbr.shape[0]):
        j = nbr[slot]
        pj = prim[j]
        ok = on[slot] & prim.valid & pj.valid & similar(prim.ns, prim.depth, pj.ns, pj.depth, s.normal_threshold,
                                                        s.depth_threshold)
        idx = torch.nonzero(ok).flatten()
        jj = j[idx]
        Mi, Mj = res.M[idx], res.M[jj]
        # ---- Canonical sample shifted i -> j: local canonical weight m̄_ij ----------------------
        a = shift(res.sample[idx], prim[jj], res.W[idx])
        q = path_target(a.f) * a.jac
        mbar = pairwise_canonical_weight(Mi, ph_i[idx], Mj, q, n_cfg)
        # ---- Neighbour sample shifted j -> i: m_j and its resampling weight ----------------------
        b = shift(res.sample[jj], prim[idx], res.W[jj])
        ph_h = path_target(b.f)
        m_j = pairwise_neighbor_weight(Mj, ph_i[jj], Mi, ph_h, n_cfg, jac=b.jac, valid=b.valid)
        w_j = torch.zeros(P, device=dev)
        w_j[idx] = finite_or_zero(ph_h * b.jac * res.W[jj] * m_j, guards, "restir_pt.spatial_weight")
        s_j = res.sample.clone()
        s_j.scatter_(idx, b.sample)
        f_j = torch.zeros_like(res.f)
        f_j[idx] = b.f
        weights.append(w_j)
        samples.append(s_j)
        fs.append(f_j)
        mbar_sum[idx] += mbar
        n_valid[idx] += 1.0
        M_new[idx] += Mj   # every accepted neighbour, empty or not: M never depends on sampled values
        if cv is not None:
            # ---- CV terms of the pair (i, j) ------------------------------------------------
            Wi, Wj = res.W[idx].unsqueeze(-1), res.W[jj].unsqueeze(-1)
            S_i = Wj * (m_j * b.jac).unsqueeze(-1) * b.f + Wi * mbar.unsqueeze(-1) * res.f[idx]
            if cv.decoupled:
                term, D, r = S_i, torch.zeros_like(S_i), torch.ones_like(S_i)
            else:
                omega_j = torch.where(b.valid, m_j, torch.ones_like(m_j))        # ω_j
                omega_bar = torch.where(q > 0, mbar, torch.zeros_like(mbar))     # ω̄_ij
                S_j = Wj * omega_j.unsqueeze(-1) * res.f[jj] + Wi * (omega_bar * a.jac).unsqueeze(-1) * a.f
                r = albedo_ratio(albedo[idx], albedo[jj])
                r0 = r if cv.ratio_round0 else torch.ones_like(r)
                D = S_i - r0 * S_j
                term = r0 * res.F[jj] + D
            good = torch.isfinite(term).all(-1) & torch.isfinite(D).all(-1)   # non-finite terms are dropped
            if guards is not None:
                guards.add("restcv.spatial", (~good).sum())
            gi = idx[good]
            F_sum[gi] += term[good]
            D_sum[gi] += D[good]
            n_cv[gi] += 1.0
            pairs.append((gi, jj[good], r[good] if cv.ratio_update else torch.ones_like(r[good])))
    # ---- Resample canonical + neighbours, finalize GRIS --------------------------------------
    w_c = ph_i * res.W * (1.0 + mbar_sum)
    u = Sampler.uniform(stream, 0, Dim.RESERVOIR, 1)[:, 0]
    total, sample, f = resample_paths(u, [w_c] + weights, [res.sample] + samples, [res.f] + fs, guards)
    W = safe_div(total, path_target(f)) / (n_valid + 1.0)
    W = torch.where(torch.isfinite(W) & (W > 0), W, torch.zeros_like(W))
    if cv is None:
        return PathReservoir(sample=sample, f=f, W=W, M=M_new, F=res.F), None
    c = k if cv.center_k else 1.0
    F = (c * res.F + F_sum) / (n_cv + c).unsqueeze(-1)
    links = SpatialLinks(pairs=pairs, D_sum=D_sum, n_valid=n_cv)
    if not cv.resample:  # STCV: keep the pixel's own sample and W; M still accumulates
        return PathReservoir(sample=res.sample, f=res.f, W=res.W, M=M_new, F=F), links
    return PathReservoir(sample=sample, f=f, W=W, M=M_new, F=F), links


def spatial_update(F: torch.Tensor, links: SpatialLinks, k: float) -> torch.Tensor:
    """One update round u >= 1 (docs/algorithm.md 2.4): F_i = (k F_i + sum_j r_ij F_j + sum_j D̂_ij) / (N_v + k).

    ``F`` (P, 3) is the previous update's output (Jacobi); the neighbour sets, ratios and D̂ sums
    are those of round 0. Non-finite results keep the previous F.
    """
    acc = k * F + links.D_sum
    for gi, jj, r in links.pairs:
        acc[gi] += r * F[jj]
    out = acc / (links.n_valid + k).unsqueeze(-1)
    return torch.where(torch.isfinite(out).all(-1, keepdim=True), out, F)
