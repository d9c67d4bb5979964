"""The reuse passes of every ReSTIR method, written once: temporal (Talbot MIS) and spatial (pairwise MIS).

ReSTIR DI and ReSTIR PT reuse their samples the same way (docs/algorithm.md 2.2, 2.3, 5): reproject the
primary hit (into last frame's position of the surface point when shapes move), reject by the V-buffer
similarity test, cap and sum the confidences, weight the techniques by Talbot or pairwise MIS, resample
with the GRIS weights ``w = p̂(T y) J W m`` and form the control variate's merge. :func:`temporal_pass`
and :func:`spatial_pass` hold that skeleton; a *domain* (:class:`ReuseDomain`) supplies what differs:

========================  ===========================================  ============================================
                          ReSTIR DI (:class:`~.restir_di.DIDomain`)    ReSTIR PT (:class:`~.restir_pt.reuse.PathDomain`)
========================  ===========================================  ============================================
sample y                  light point / env. direction / delta light   :class:`~torch_restcv.shift.PathSample`
shift T, Jacobian J       identity; J = ratio of triangle areas when   hybrid shift (docs 4.1), its J
                          meshes move (1 for directions, delta lights)
target p̂(T y)             p̂ · V at the destination (V traced)          lum(f(T y))
selection                 streaming (one uniform per neighbour)        one pick over all candidates
spatial CV (docs 5, 2.3)  neighbours weighted by M_j, no ratio         weight 1 each, albedo ratio r_ij
========================  ===========================================  ============================================

The confidence rule lives here only: a merge adds the whole M of every neighbour that passed the
geometric test, empty or not (docs/algorithm.md 2.3 "Choice: confidence"), so M depends on geometry and
candidate counts only. The spatial CV merge (:class:`CVMerge`) and its update rounds
(:func:`spatial_update`, docs 2.4) are the one implementation both domains use.

All tensors are per pixel (P = width x height lanes) or per accepted pair (m lanes); Python loops run
over neighbour slots only. A spatial round hands the domain the accepted pairs of all its slots at once
(one shift batch per round, both directions: the fixed cost of a shift batch, its replay loop, stage calls and
ray batches, is paid once instead of twice per slot), and a temporal pass its pairs (both directions in
one batch where the domain can). The driver itself syncs twice per pass (the ``nonzero`` of the accepted
pairs and the slots' pair counts); a domain adds its own (DI compacts the pairs whose samples are not empty,
PT's Disable mode the paths to shift).

A new reuse method is a new domain: its sample and reservoir type (a
:class:`~torch_restcv.reservoir.ReservoirBatch` with ``target()``), its shift (:class:`Shifted`), how it
collects and selects candidates, and its CV terms, if any.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Protocol

import torch

from ..accel import Hit
from ..numerics import GuardStats, finite_or_zero
from ..scene.camera import camera_distance
from ..vecmath import add_rows_, take
from .screen import pairwise_canonical_weight, pairwise_neighbor_weight, reproject, similar, spatial_neighbors, \
    talbot_weights

__all__ = ["Shifted", "ReuseDomain", "temporal_pass", "spatial_pass", "swapped_ends", "reproject_history", "CVMerge", "SpatialLinks",
           "spatial_update", "nominal_neighbors", "pair_weights", "merge_terms", "temporal_mis", "history_roulette",
           "neighbor_tests"]


def swapped_ends(a: Shifted) -> Shifted:
    """The shifts ``a`` of a reciprocal round's pairs (lo, hi) then (hi, lo) with their halves swapped: each
    end's ``b`` is the other end's ``a`` (``spatial_shifts_reciprocal``)."""
    e = a.p_hat.shape[0] // 2
    dev = a.p_hat.device
    return a.rows(torch.cat([torch.arange(e, 2 * e, device=dev), torch.arange(e, device=dev)]))


def nominal_neighbors(settings) -> int:
    """Neighbours a spatial pass visits per pixel: 4 for ``four_connected``, else ``settings.neighbors``."""
    return 4 if settings.pattern == "four_connected" else int(settings.neighbors)


@dataclass
class Shifted:
    """Samples moved to other pixels by a domain's shift (m lanes).

    Attributes:
        p_hat: (m,) target of the shifted sample at its destination, p̂(T y) (0: failed or empty).
        jac: (m,) Jacobian J of the shift, or None where the domain folds it into ``p_hat`` already
            (or it is 1): the GRIS weight is then ``p_hat`` alone.
        valid: (m,) bool, the shift succeeded (None: ``p_hat`` = 0 says it).
        data: whatever the domain needs later (the shifted sample, its integrand, row lists).
    """

    p_hat: torch.Tensor
    jac: Optional[torch.Tensor] = None
    valid: Optional[torch.Tensor] = None
    data: Any = None

    def rows(self, rows) -> "Shifted":
        """The lanes ``rows`` (an index tensor or a slice) of these shifts; ``data`` must support ``[rows]``
        (a struct, or a dict of per-lane tensors)."""
        def take(t):
            if t is None:
                return None
            if isinstance(t, dict):
                return {k: take(v) for k, v in t.items()}
            return t[rows]
        return Shifted(p_hat=self.p_hat[rows], jac=take(self.jac), valid=take(self.valid), data=take(self.data))

    def weighted_target(self) -> torch.Tensor:
        """p̂(T y) J, the shifted sample's target expressed in the source's domain (docs/algorithm.md 1)."""
        return self.p_hat if self.jac is None else self.p_hat * self.jac


class ReuseDomain(Protocol):
    """What a reuse method tells :func:`temporal_pass` and :func:`spatial_pass` (see the module table).

    ``settings`` holds the reuse settings (:class:`~torch_restcv.config.ReuseSettings`: neighbours,
    radius, pattern, history cap, rejection thresholds); ``guards`` the guard counters; ``resamples``
    is False where the samples stay put and only M and F accumulate (STCV); ``spatial_shift_count`` counts
    the spatial shifts the driver asked for (2 per pair, 2 per reciprocal edge). The reservoirs are
    :class:`~torch_restcv.reservoir.ReservoirBatch` rows with their own target (``res.target()``).
    The spatial pass calls ``spatial_shifts`` once per round with the pairs of all slots; the collector's
    ``add(slot, idx, jj, w, b, rows)`` gets the round's shifts ``b`` whole with the slot's lanes ``rows`` of
    them (a slice or an index tensor; :meth:`Shifted.rows` takes them, so a :class:`Shifted`'s ``data`` is per
    pair, a struct or a dict of tensors); ``spatial_pair_terms`` gets all pairs too and returns their
    weights (:func:`pair_weights`) and, with ``cv``, their merge terms (:func:`merge_terms`).
    """

    settings: Any
    guards: Optional[GuardStats]
    resamples: bool
    spatial_shift_count: int

    def temporal_shifts(self, c, q, Wq, idx, p, prev_ctx) -> tuple[Shifted, Shifted]: ...
    def temporal_merge(self, cur, idx, c, q, Wq, Mc, Mp, ph_c, ph_p, a, b, keep): ...
    def spatial_shifts(self, res, idx, jj, W_src) -> tuple[Shifted, Shifted]: ...
    def spatial_shifts_reciprocal(self, res, lo, hi, W_src) -> tuple[Shifted, Shifted]: ...
    def spatial_collector(self, res, slots: int): ...
    def spatial_pair_terms(self, res, idx, jj, a, b, p_hat, W_src, n: float, cv: bool) -> tuple: ...


def source_weight(res, p_hat: torch.Tensor) -> torch.Tensor:
    """(n,) W of reservoirs used as the source of a shift: 0 where their own p̂ is (no sample to reuse;
    every term of such a sample is weighted by an MIS weight that is 0 then)."""
    return torch.where(p_hat > 0, res.W, torch.zeros_like(res.W))


# ---- Temporal reuse (docs/algorithm.md 2.2, 5) ------------------------------------------------------------
def reproject_history(vbuf, prev_vbuf, camera, camera_prev, prev_ctx, settings, width: int, height: int,
                      view_height: Optional[int] = None, static: bool = False,
                      depth_from_camera: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Last frame's pixel of every pixel's primary hit, and whether its history is accepted.

    Moving shapes (``prev_ctx``: last frame's scene): the hit is reprojected from where its surface point
    was last frame, and tested with that point's normal. ``static``: same camera, same geometry, pixel p
    was pixel p (no projection). The rejection is :func:`~.screen.similar` with d = distance to the
    *current* camera; the current pixel's d is its V-buffer depth, or with ``depth_from_camera`` (DI)
    the camera distance of the (moved) point, as the previous pixel's is.

    Returns:
        ``(pp (P,) int64 previous pixel, ok (P,) bool accepted)``.
    """
    p_ref, n_ref = vbuf.p, vbuf.ns
    if prev_ctx is not None:   # last frame's position of the same surface point
        sp = prev_ctx.geometry.interaction(Hit(t=vbuf.depth, prim=vbuf.prim.clamp_min(0), bary=vbuf.bary, valid=None))
        p_ref, n_ref = sp.p, sp.ns
    if static and prev_ctx is None:
        pp, on = torch.arange(vbuf.p.shape[0], device=vbuf.p.device), vbuf.valid
    else:
        pp, on = reproject(camera_prev, p_ref, width, height, view_height)
    d_prev = camera_distance(camera, take(prev_vbuf.p, pp))
    d_ref = camera_distance(camera, p_ref) if (depth_from_camera or prev_ctx is not None) else vbuf.depth
    ok = on & vbuf.valid & take(prev_vbuf.valid, pp) & similar(n_ref, d_ref, take(prev_vbuf.ns, pp), d_prev,
                                                                settings.normal_threshold, settings.depth_threshold)
    return pp, ok


def temporal_pass(dom: ReuseDomain, cur, vbuf, prev, prev_vbuf, camera, camera_prev, prev_ctx, width: int,
                  height: int, view_height: Optional[int] = None, static: bool = False,
                  depth_from_camera: bool = False, cap_scale: Optional[torch.Tensor] = None,
                  history_keep: Optional[tuple[torch.Tensor, torch.Tensor]] = None):
    """Talbot-MIS temporal reuse of every pixel's fresh reservoir ``cur`` with last frame's ``prev``.

        M_p' = min(H g_p M_c, M_p)        (g_p = ``cap_scale`` of last frame's pixel p, default 1)
        m_c  = M_c p̂_c(y_c) / (M_c p̂_c(y_c) + M_p' p̂_p(T_{c→p} y_c) J_{c→p})     (0 if W_c = 0)
        m_p  = M_p' p̂_p(y_p) / (M_p' p̂_p(y_p) + M_c p̂_c(T_{p→c} y_p) J_{p→c})   (0 on failure)
        w_c  = p̂_c(y_c) W_c m_c,   w_p = p̂_c(T_{p→c} y_p) J_{p→c} W_p m_p,   M = M_c + M_p'

    y_c → p goes onto last frame's V-buffer ``prev_vbuf`` (last frame's scene ``prev_ctx`` when shapes
    moved), y_p → c onto this frame's ``vbuf``. The domain resamples {y_c, y_p}, finalises W and updates
    F (:meth:`ReuseDomain.temporal_merge`). Rejected pixels keep their fresh reservoir. ``cap_scale``
    (last frame's P,) scales the history cap per previous pixel (ReSTIR PT's duplication map). Both
    Talbot weights and the CV blend read the one capped M_p', so they stay a partition of unity
    whatever g is; the GRIS argument further needs g to be independent of the history sample given
    the geometry (docs/methods.md "Duplication maps" says where that fails). ``history_keep`` =
    (g (last frame's P,), u (P,) uniforms): history roulette, the previous sample takes part in the
    resampling of pixel c only where u_c < g_p, with its weight w_p divided by g_p (0 elsewhere):
    E[w_p 1{u < g} / g | everything else] = w_p, so the resampled reservoir's expectation is that of
    plain reuse for any g, sampled values included; M, the MIS weights and the CV are unchanged.

    Returns:
        ``(reservoirs, ok (P,) bool history accepted, number of accepted pixels)``.
    """
    s = dom.settings
    pp, ok = reproject_history(vbuf, prev_vbuf, camera, camera_prev, prev_ctx, s, width, height, view_height, static,
                               depth_from_camera)
    idx = torch.nonzero(ok).flatten()
    if idx.numel() == 0:
        return cur, ok, 0
    p = take(pp, idx)
    c, q = cur[idx], prev[p]
    Mc = c.M
    cap = s.history * Mc if cap_scale is None else s.history * take(cap_scale, p) * Mc
    Mp = torch.minimum(q.M, cap)     # confidence cap
    ph_c, ph_p = c.target(), q.target()
    Wq = source_weight(q, ph_p)
    a, b = dom.temporal_shifts(c, q, Wq, idx, p, prev_ctx)
    # The Talbot weights, the resampling and the CV update: the domain's fixed-shape stage (:func:`temporal_mis`,
    # :func:`history_roulette`), a graph when compiled.
    keep = None if history_keep is None else (take(history_keep[0], p), take(history_keep[1], idx))
    out = dom.temporal_merge(cur, idx, c, q, Wq, Mc, Mp, ph_c, ph_p, a, b, keep)
    return out, ok, idx.numel()


def temporal_mis(Mc, Mp, ph_c, ph_p, W_c, q_a, jac_a, h_b, jac_b, valid_b):
    """The Talbot weights ``(m_c, m_p)`` of :func:`temporal_pass`'s pairs (every argument (m,)): from the
    confidences ``Mc`` / ``Mp`` (capped), the targets p̂_c(y_c) ``ph_c`` and p̂_p(y_p) ``ph_p``, the fresh W_c, and the
    shifts y_c -> p (``q_a`` = p̂_p(T y_c), ``jac_a``: None for 1) and y_p -> c (``h_b``, ``jac_b``, ``valid_b``)."""
    zero = torch.zeros_like(Mc)
    q_a = Mp * q_a if jac_a is None else Mp * q_a * jac_a
    m_c = torch.where(W_c > 0, talbot_weights(torch.stack([Mc * ph_c, q_a], -1))[:, 0], zero)
    m_p = talbot_weights(torch.stack([Mp * ph_p, Mc * h_b * jac_b], -1))[:, 0]
    if valid_b is not None:
        m_p = torch.where(valid_b, m_p, zero)
    return m_c, m_p


def history_roulette(w_p: torch.Tensor, keep) -> torch.Tensor:
    """:func:`temporal_pass`'s ``history_keep`` at the pairs, ``keep`` = (g, u) (m,) each, or None: the history's
    resampling weight w_p where u < g, divided by g (0 elsewhere)."""
    if keep is None:
        return w_p
    g, u = keep
    return torch.where(u < g, w_p / g, torch.zeros_like(w_p))


# ---- Spatial reuse (docs/algorithm.md 2.3, 5) -------------------------------------------------------------
def pair_weights(Mi, Mj, p_i, p_j, W_src_j, q_a, jac_a, h_b, jac_b, valid_b, n: float):
    """The pairwise-MIS weights of :func:`spatial_pass`'s pairs (i, j) (every argument (m,), gathered at the pairs):
    ``(m̄_ij, m_j, w_j)``, from the confidences ``Mi`` / ``Mj``, the targets p̂_i(y_i) ``p_i`` and p̂_j(y_j) ``p_j``,
    the sources' W ``W_src_j``, the shifts y_i -> j (``q_a`` = p̂_j(T y_i), ``jac_a``) and y_j -> i (``h_b``, ``jac_b``,
    ``valid_b``; a Jacobian or ``valid`` None: 1 / every shift succeeded) and the pattern's neighbour count ``n``."""
    q = q_a if jac_a is None else q_a * jac_a
    mbar = pairwise_canonical_weight(Mi, p_i, Mj, q, n)
    m_j = pairwise_neighbor_weight(Mj, p_j, Mi, h_b, n, jac=jac_b, valid=valid_b)
    w = (h_b if jac_b is None else h_b * jac_b) * W_src_j * m_j
    return mbar, m_j, w


def merge_terms(F_j: Optional[torch.Tensor], D: torch.Tensor, weight: Optional[torch.Tensor] = None,
                r: Optional[torch.Tensor] = None):
    """The per-pair terms of :meth:`CVMerge.add` (shapes there): ``(term (V, 3), den (V,), D (V, 3), good (V,),
    bad ())``, the weighted term w_j [r_ij F_j + D̂_ij] and the pair's weight w_j (1: None), each -0.0 where the
    pair is dropped (its term or D̂ not finite; ``good`` False; ``bad`` counts them), for :meth:`CVMerge.add_terms`."""
    term = D if F_j is None else (F_j if r is None else r * F_j) + D
    if weight is not None:
        term = weight[:, None] * term
    good = torch.isfinite(term).all(-1) & torch.isfinite(D).all(-1)    # non-finite terms are dropped
    den = torch.where(good, torch.ones_like(good, dtype=D.dtype) if weight is None else weight, -0.0)
    return (torch.where(good[:, None], term, -0.0), den, torch.where(good[:, None], D, -0.0), good,
            (~good).sum())


def neighbor_tests(ns, depth, valid, nbr: torch.Tensor, on: torch.Tensor, normal_threshold: float,
                   depth_threshold: float, reciprocal: bool = False) -> torch.Tensor:
    """(S, P) bool: which of the S slots' pairs (i, j) :func:`spatial_pass` accepts, from the V-buffer's shading
    normals ``ns`` (P, 3), depths ``depth`` and ``valid`` (P,) and the slots' neighbours ``nbr`` (S, P) and screen
    tests ``on`` (S, P) (:func:`~.screen.spatial_neighbors`): both hits valid and :func:`~.screen.similar`;
    ``reciprocal``: j's test of i too, and only the edge's lower end (i < j) keeps the pair.

    Eager in both modes: as a compiled graph it took 1.3x the eager time (its row gathers run as scalar loops with
    a bounds test per value; docs/performance.md, tenth session)."""
    oks = []
    pix = torch.arange(ns.shape[0], device=ns.device) if reciprocal else None
    for j, on_j in zip(nbr, on):
        ns_j, depth_j = take(ns, j), take(depth, j)
        ok = on_j & valid & take(valid, j) & similar(ns, depth, ns_j, depth_j, normal_threshold, depth_threshold)
        if reciprocal:
            # The pair is accepted at both ends or at neither (j's own test of i too), and its two shifts
            # are computed once, at the edge's lower end: idx = (lo, hi), jj = (hi, lo), a and b swapped.
            ok = ok & similar(ns_j, depth_j, ns, depth, normal_threshold, depth_threshold)
            ok = ok & (pix < j)
        oks.append(ok)
    return torch.stack(oks)


def spatial_pass(dom: ReuseDomain, res, vbuf, width: int, height: int, u_start: torch.Tensor,
                 table: Optional[torch.Tensor] = None, view_height: Optional[int] = None,
                 merge: Optional["CVMerge"] = None, center: float = 1.0):
    """One round of pairwise-MIS spatial reuse of the reservoirs ``res`` at the V-buffer ``vbuf``.

    For the canonical pixel i and each accepted neighbour j (N = the pattern's neighbour count, N_v the
    accepted ones):

        q_ij  = p̂_j(T_{i→j} y_i) J_{i→j},   h_ji = p̂_i(T_{j→i} y_j)
        m̄_ij = (M_i p̂_i(y_i)/N) / (M_j q_ij + M_i p̂_i(y_i)/N)                      (1 if the denominator is 0)
        m_j   = (M_j p̂_j(y_j)/J_{j→i}) / (M_j p̂_j(y_j)/J_{j→i} + M_i h_ji/N)        (0 on failure)
        w_j   = h_ji J_{j→i} W_j m_j,   w_c = p̂_i(y_i) W_i (1 + Σ_j m̄_ij),   M = M_i + Σ_j M_j

    and the domain's collector resamples and finalises W = Σ w / p̂_i(y) / (N_v + 1). Neighbours come from
    ``settings.pattern`` (``disk``: ``neighbors`` R2 offsets scaled by ``radius`` from a start drawn by
    ``u_start`` (P,), over ``table``; ``four_connected``: the 4 adjacent pixels; ``reciprocal``: slot k pairs
    pixels by a random XOR mask, :func:`~.screen.spatial_neighbors`). With ``merge`` the pair terms of the
    domain's control variate are merged with centre weight ``center`` (:class:`CVMerge`).

    ``reciprocal`` (Lin, Kettunen and Wyman 2025): every slot is a perfect matching, and a pair is accepted
    when both ends' similarity tests pass, so an accepted pair is an edge {lo, hi} both of whose ends reuse
    the other. The two shifts y_lo -> hi and y_hi -> lo are what either end needs (one is its candidate ``b``,
    the other its canonical shift ``a``), so the domain computes them once per edge
    (``spatial_shifts_reciprocal``) laid out for the pairs idx = (lo, hi), jj = (hi, lo), with a and b
    swapped at the upper end; the rest of the round is that of any pattern (the same weights, collector and
    CV terms per pair). Half the shifts (and DI's visibility rays) per accepted pair; each domain counts
    the lanes it was asked to shift in ``spatial_shift_count`` (``frame.stats``' ``*.spatial_shifts``).

    The domain shifts the accepted pairs of every slot in one call (``spatial_shifts`` /
    ``spatial_shifts_reciprocal`` over the slot-major concatenation); the MIS weights and the CV terms are
    computed over all of them at once and accumulated slot by slot in slot order (the collector's streaming
    order), so the result is that of reusing one slot after the other, bit for bit.

    Returns:
        ``(reservoirs, n_valid (P,) accepted neighbours per pixel)``; ``merge`` holds the merged F.
    """
    s = dom.settings
    nbr, on = spatial_neighbors(width, height, u_start, int(s.neighbors), s.radius, table, s.pattern, view_height)
    n_cfg = float(nbr.shape[0])
    P, dev = res.W.shape[0], res.W.device
    reciprocal = s.pattern == "reciprocal"
    p_hat = res.target()
    W_src = source_weight(res, p_hat)
    mbar_sum = torch.zeros(P, device=dev)
    n_valid = torch.zeros(P, device=dev)
    M = res.M.clone()
    collector = dom.spatial_collector(res, nbr.shape[0])
    # ---- The accepted pairs of every slot, and all their shifts in one batch --------------------------
    # The slots' pairs are independent (every shift reads the round's input reservoirs), so the domain
    # shifts them together: one wide batch instead of one per slot and direction (a shift's fixed cost,
    # its replay loop and stage calls, is paid once; docs/performance.md "One shift batch per round").
    # The per-slot accumulations below keep the slot order, so the result is that of slot-by-slot reuse.
    if nbr.shape[0] == 0:
        return _spatial_finish(dom, res, collector, merge, center, p_hat, mbar_sum, n_valid, M)
    ok_all = neighbor_tests(vbuf.ns, vbuf.depth, vbuf.valid, nbr, on, s.normal_threshold, s.depth_threshold,
                            reciprocal)   # (S, P)
    flat = torch.nonzero(ok_all.reshape(-1)).flatten()     # slot-major: slot s's accepted pixels, ascending
    counts = ok_all.sum(1).tolist()                        # (one host sync for the round's slot sizes)
    first = flat % P
    second = nbr.reshape(-1).index_select(0, flat)
    E = first.numel()
    if E == 0:
        return _spatial_finish(dom, res, collector, merge, center, p_hat, mbar_sum, n_valid, M)
    if reciprocal:   # edges (lo, hi); the pairs are (lo, hi) then (hi, lo)
        idx_all, jj_all = torch.cat([first, second]), torch.cat([second, first])
        a, b = dom.spatial_shifts_reciprocal(res, first, second, W_src)
    else:
        idx_all, jj_all = first, second
        a, b = dom.spatial_shifts(res, idx_all, jj_all, W_src)     # y_i -> j, y_j -> i
    dom.spatial_shift_count += 2 * E
    # The pairs' MIS and resampling weights and, with a merge, their CV terms: one fixed-shape stage of the
    # domain's (:func:`pair_weights`, :func:`merge_terms`), a graph when compiled.
    Mj, mbar_all, m_j_all, w_all, kept = dom.spatial_pair_terms(res, idx_all, jj_all, a, b, p_hat, W_src, n_cfg,
                                                                merge is not None)
    # The collector streams slot by slot (its selection reads the running sums); the sums over the accepted
    # neighbours are one ``add_rows_`` each over the pairs in slot order, which adds them to a pixel in the
    # order of slot-by-slot reuse (on the CPU one ``index_add_``, elsewhere one per slot).
    start, slot_rows = 0, []
    for slot, count in enumerate(counts):
        if count == 0:
            continue
        rows = slice(start, start + count)
        if reciprocal:   # the slot's edges at both ends: rows (lo side), then E + rows (hi side)
            rows = torch.cat([torch.arange(start, start + count, device=dev),
                              torch.arange(E + start, E + start + count, device=dev)])
            slot_rows.append(rows)
        start += count
        collector.add(slot, take(idx_all, rows), take(jj_all, rows), take(w_all, rows), b, rows)
    order = torch.cat(slot_rows) if reciprocal else None   # the pairs in slot order (else they are already)

    def in_order(t):
        return t if order is None or t is None else take(t, order)
    idx_o = in_order(idx_all)
    groups = [2 * c for c in counts] if reciprocal else counts   # the pairs of each slot (a pixel once in each)
    add_rows_(mbar_sum, idx_o, in_order(mbar_all), groups)
    add_rows_(n_valid, idx_o, torch.ones_like(idx_o, dtype=n_valid.dtype), groups)
    add_rows_(M, idx_o, in_order(Mj), groups)   # every accepted neighbour, empty or not: M never depends on sampled values
    if merge is not None:
        merge.add_terms(idx_o, in_order(jj_all), *(in_order(t) for t in kept[:-1]), groups=groups, bad=kept[-1])
    return _spatial_finish(dom, res, collector, merge, center, p_hat, mbar_sum, n_valid, M)


def _spatial_finish(dom, res, collector, merge, center, p_hat, mbar_sum, n_valid, M):
    """The end of :func:`spatial_pass`: the canonical sample and the merged F."""
    # ---- Canonical sample, with its total pairwise weight 1 + Σ_j m̄_ij --------------------------
    w_c = p_hat * res.W * (1.0 + mbar_sum)
    out = collector.finish(w_c, n_valid, M) if dom.resamples else collector.keep(M)
    if merge is not None:
        out.F = merge.finish(res.F, center, res.M)
    return out, n_valid


# ---- The spatial control-variate merge (docs/algorithm.md 2.3, 2.4, 5) ------------------------------------
@dataclass
class SpatialLinks:
    """The accepted neighbour pairs of one spatial round, kept for the CV update rounds (docs 2.4).

    Shapes: ``pairs`` is a list of the merges' pair batches (idx (V,), jj (V,), r (V, 3), keep (V,) bool, groups):
    the canonical pixels, their neighbours, the ratios applied to F_j, whether the pair's terms were finite and
    the pair counts of the batch's slots (:meth:`CVMerge.add`);
    D_sum (P, 3) Σ_j D̂_ij; n_valid (P,) the pairs kept per pixel.
    """

    pairs: list
    D_sum: torch.Tensor
    n_valid: torch.Tensor


class CVMerge:
    """The spatial CV merge of one round, accumulated over the neighbour slots:

        F_i ← ( k w_i F_i + Σ_j w_j [r_ij F_j + D̂_ij] ) / ( k w_i + Σ_j w_j )

    ReSTIR PT (docs/algorithm.md 2.3): w = 1 (``weighted`` False), r_ij the albedo ratio, k the centre
    weight of §2.5 (``decoupled``: the term is Ŝ_i^(j) alone). ReSTIR DI (docs 5): w = M (``weighted``),
    r = 1, k = c of [S] eq. (7). A pair whose term or D̂ is not finite is dropped from both sums (counted
    at ``site``); with ``weighted`` a non-finite result becomes 0 (counted at ``out_site``).
    ``links`` keeps the pairs and Σ D̂ for :func:`spatial_update`.

    Dropped pairs add -0.0 instead of being removed by a boolean index (a host sync per slot): x + (-0.0)
    is x for every float x, signed zeros included.
    """

    def __init__(self, n: int, device, guards: Optional[GuardStats] = None, site: str = "restcv.spatial",
                 weighted: bool = False, out_site: Optional[str] = None, links: bool = False,
                 dtype: torch.dtype = torch.float32):
        self.num = torch.zeros(n, 3, device=device, dtype=dtype)      # Σ_j w_j [r_ij F_j + D̂_ij]
        self.den = torch.zeros(n, device=device, dtype=dtype)         # Σ_j w_j over the kept pairs
        self.guards, self.site, self.weighted, self.out_site = guards, site, weighted, out_site
        self.D_sum = torch.zeros(n, 3, device=device, dtype=dtype) if links else None
        self.pairs: list = []

    def add(self, idx: torch.Tensor, jj: torch.Tensor, F_j: Optional[torch.Tensor], D: torch.Tensor,
            weight: Optional[torch.Tensor] = None, r: Optional[torch.Tensor] = None,
            r_links: Optional[torch.Tensor] = None, groups: Optional[list] = None) -> None:
        """Pairs (idx, jj) (V,): neighbour estimates ``F_j`` (V, 3) (None: no history term, Decoupled),
        differences ``D`` (V, 3), weights ``weight`` (V,) (None: 1), ratios ``r`` (V, 3) applied to F_j
        (None: 1) and ``r_links`` those the update rounds apply. A pixel may occur in several pairs, which are
        added in their order (:func:`~torch_restcv.vecmath.add_rows_`; ``groups``: the pair counts of the
        neighbour slots, in each of which it occurs at most once)."""
        term, den, D_kept, good, bad = merge_terms(F_j, D, weight, r)
        self.add_terms(idx, jj, term, den, D_kept, good, r_links, groups, bad)

    def add_terms(self, idx: torch.Tensor, jj: torch.Tensor, term: torch.Tensor, den: torch.Tensor,
                  D: torch.Tensor, good: torch.Tensor, r_links: Optional[torch.Tensor] = None,
                  groups: Optional[list] = None, bad: Optional[torch.Tensor] = None) -> None:
        """:meth:`add` of the terms :func:`merge_terms` made (``bad``: its count of dropped pairs)."""
        if self.guards is not None:
            self.guards.add(self.site, (~good).sum() if bad is None else bad)
        add_rows_(self.num, idx, term, groups)
        add_rows_(self.den, idx, den, groups)
        if self.D_sum is not None:
            add_rows_(self.D_sum, idx, D, groups)
            self.pairs.append((idx, jj, r_links, good, groups))

    def finish(self, F_i: torch.Tensor, k: float, M_i: Optional[torch.Tensor] = None) -> torch.Tensor:
        """(P, 3) merged F with centre weight ``k`` (times ``M_i`` when ``weighted``)."""
        if not self.weighted:
            return (k * F_i + self.num) / (self.den + k).unsqueeze(-1)
        kw = k * M_i
        den = self.den + kw
        F = (self.num + kw[:, None] * F_i) / den[:, None].clamp_min(1e-30)
        F = torch.where((den > 0)[:, None], F, torch.zeros_like(F))
        return finite_or_zero(F, self.guards, self.out_site)

    def links(self) -> SpatialLinks:
        return SpatialLinks(pairs=self.pairs, D_sum=self.D_sum, n_valid=self.den)


def spatial_update(F: torch.Tensor, links: SpatialLinks, k: float) -> torch.Tensor:
    """One update round u >= 1 (docs/algorithm.md 2.4): F_i = (k F_i + Σ_j r_ij F_j + Σ_j D̂_ij) / (N_v + k).

    ``F`` (P, 3) is the previous update's output (Jacobi); the neighbour sets, ratios and D̂ sums are
    those of round 0. Non-finite results keep the previous F.
    """
    acc = k * F + links.D_sum
    for idx, jj, r, keep, groups in links.pairs:
        add_rows_(acc, idx, torch.where(keep[:, None], r * take(F, jj), -0.0), groups)
    out = acc / (links.n_valid + k).unsqueeze(-1)
    return torch.where(torch.isfinite(out).all(-1, keepdim=True), out, F)
