"""Candidate generation for ReSTIR PT (ALGORITHM.md 2.1): one path per candidate from the V-buffer.

Each candidate path is traced exactly like ``method: pt`` (same RNG keys and dimension slots, NEE
and BSDF sampling with balance-heuristic MIS, Mitsuba's ``max_depth``), without Russian roulette
(the release's default; shifts replay the prefix and would need RR decisions to match). Every
event of path length n >= 2 (NEE at x_{n-1}, or a BSDF-sampled emitter hit x_n) is streamed
into the candidate's reservoir with weight p̂ = luminance of its PSS contribution; for the
selected event we record what the shifts need (:class:`~torch_restcv.shift.PathSample`).
Emission seen directly (n = 1), environment hits and, with ``direct="unresampled"``, the n = 2
events are not resampled: they go to ``emitted`` / ``extra``. With ``direct="none"`` the n <= 2
part (emission seen directly, direct light at x_1, environment seen from x_0 or x_1) is left out
entirely: ReSTIR DI estimates it (``method: restcv`` with ``pt_reuse.direct: restcv_di``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ...accel import Hit, offset_ray_origin
from ...numerics import GuardStats, finite_or_zero, safe_div
from ...sampling import Dim, Sampler, coordinate_system, square_to_uniform_triangle, to_local, to_world
from ...sampling.lights import connect_to_light
from ...shift import PathSample, PrimaryHits, RcRule, is_connectable, rough_vertex
from .reservoir import PathReservoir, p_hat
from ...vecmath import dot, length_squared, max_component, unit

__all__ = ["CandidateOutput", "generate_candidates"]


@dataclass
class CandidateOutput:
    """Result per pixel: ``reservoir`` (M = K), ``emitted`` (P, 3) emission of x_1 seen directly,
    ``extra`` (P, 3) unbiased non-resampled part (environment, excluded direct light)."""

    reservoir: PathReservoir
    emitted: torch.Tensor
    extra: torch.Tensor


def _w(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.reshape(mask.shape + (1,) * (a.dim() - 1)), a, b)


class _Stream:
    """Per-lane streaming RIS over the events of one path (weight = p̂ of the event)."""

    def __init__(self, n: int, device):
        self.sample = PathSample.empty(n, device)
        self.f = torch.zeros(n, 3, device=device)
        self.w_sum = torch.zeros(n, device=device)
        self.F = torch.zeros(n, 3, device=device)

    def add(self, lane: torch.Tensor, cand: PathSample, c: torch.Tensor, u: torch.Tensor, guards: GuardStats, site: str):
        c = finite_or_zero(c, guards, site)
        w = p_hat(c)
        self.F.index_add_(0, lane, c)
        self.w_sum.index_add_(0, lane, w)
        acc = torch.nonzero((w > 0) & (u * self.w_sum[lane] < w)).flatten()
        if acc.numel() > 0:
            self.sample.scatter_(lane[acc], cand[acc])
            self.f[lane[acc]] = c[acc]


def generate_candidates(ctx, prim: PrimaryHits, sampler: Sampler, max_depth: int, rule: RcRule,
                        candidates: int = 1, direct: str = "reservoir",
                        guards: GuardStats | None = None) -> CandidateOutput:
    """Trace ``candidates`` paths per pixel from the primary hits ``prim`` (P pixels) and resample.

    Returns a reservoir with W = w_sum / (p̂(y) K), M = K and F = the mean over the K candidates
    of each candidate's summed event contributions, so ``f(y) W + emitted + extra`` is an unbiased
    estimate of the pixel's radiance (``direct``: ``reservoir`` / ``unresampled``), or of its
    path-length >= 3 part (``direct="none"``).
    """
    if direct not in ("reservoir", "unresampled", "none"):
        raise ValueError(f"direct: expected reservoir, unresampled or none, got {direct!r}")
    direct_in_reservoir = direct == "reservoir"
    # Path lengths below `n_min` are estimated elsewhere (ReSTIR DI) and skipped here.
    n_min = 3 if direct == "none" else 1
    guards = guards if guards is not None else GuardStats()
    dev = prim.p.device
    P, K = prim.valid.shape[0], int(candidates)
    thr, dist = rule.gen_roughness, rule.gen_distance
    pixel = torch.arange(P, device=dev).repeat(K)
    smp = torch.arange(K, device=dev).repeat_interleave(P)
    L = P * K
    res = _Stream(L, dev)
    emitted = torch.zeros(L, 3, device=dev)
    extra = torch.zeros(L, 3, device=dev)
    z1, z3 = (lambda m: torch.zeros(m, device=dev)), (lambda m: torch.zeros(m, 3, device=dev))

    # ---- Loop state, one row per live path ----------------------------------------------------
    lane = torch.nonzero(prim.valid.repeat(K)).flatten()   # row of the reservoir this path writes to
    m0 = lane.numel()
    key = sampler.key(pixel[lane], smp[lane])                # RNG stream of the path (replay key)
    pix = pixel[lane]
    prim_id, bary = prim.prim[pix], prim.bary[pix]           # current vertex hit
    wo = prim.wo[pix]                                        # unit direction to the previous vertex
    beta = torch.ones(m0, 3, device=dev)                     # throughput up to the current vertex
    prev_p = z3(m0)                                          # previous vertex position
    prev_rough = torch.zeros(m0, dtype=torch.bool, device=dev)  # previous vertex rough (camera: no)
    prev_pdf = z1(m0)                                        # pdf of the last BSDF sample
    prev_delta = torch.ones(m0, dtype=torch.bool, device=dev)   # camera counts as delta (MIS w = 1)
    rc_r = torch.zeros(m0, dtype=torch.int64, device=dev)    # rc vertex of the continuing path, 0: none
    rc_prim, rc_bary, rc_wi = torch.zeros_like(rc_r), torch.zeros(m0, 2, device=dev), z3(m0)
    rc_pk, rc_pr, rc_geo = z1(m0), z1(m0), z1(m0)            # cached Jacobian terms
    beta_rc = torch.ones(m0, 3, device=dev)                  # throughput after the rc vertex
    depth = 0
    while lane.numel() > 0:
        m = depth + 1                                        # current vertex is x_m
        si = ctx.geometry.interaction(Hit(t=torch.zeros_like(bary[:, 0]), prim=prim_id, bary=bary, valid=None))
        seg2 = length_squared(si.p - prev_p)                # |x_m - x_{m-1}|^2 (unused at m = 1)
        cos_in = dot(si.ng, wo)
        # |cos| / d^2 from the vertex positions, exactly as the shifts compute it.
        geo_in = safe_div(dot(si.ng, prev_p - si.p).abs(), seg2 * torch.sqrt(seg2))
        has_rc = rc_r > 0

        # ---- Emission of x_m: seen directly (m = 1) or a BSDF-sampled event of length n = m ------
        if ctx.geometry.has_emitters and m >= n_min:
            emits = (cos_in > 0) & (max_component(si.emission) > 0)
            if m == 1:
                emitted.index_add_(0, lane, torch.where(emits.unsqueeze(-1), si.emission, torch.zeros_like(si.emission)))
            else:
                pdf_l = ctx.emitters.pdf_area(prim_id) * seg2 / cos_in.clamp_min(1e-12)
                w = torch.where(prev_delta, torch.ones_like(pdf_l), safe_div(prev_pdf, prev_pdf + pdf_l))
                Le = torch.where(emits.unsqueeze(-1), si.emission, torch.zeros_like(si.emission))
                c = beta * Le * w.unsqueeze(-1)
                if m >= 3 or direct_in_reservoir:
                    here = ~has_rc & is_connectable(prev_rough, torch.ones_like(prev_rough), prev_p, si.p, dist)
                    adj = has_rc & (rc_r == m - 1)
                    cand = PathSample(
                        key=key, n=torch.full_like(rc_r, m), nee_end=torch.zeros_like(has_rc),
                        rc=torch.where(has_rc, rc_r, torch.where(here, torch.full_like(rc_r, m), torch.zeros_like(rc_r))),
                        rc_prim=torch.where(has_rc, rc_prim, prim_id), rc_bary=_w(has_rc, rc_bary, bary),
                        rc_wi=_w(has_rc, rc_wi, torch.zeros_like(rc_wi)),
                        rc_L=_w(has_rc & ~adj, beta_rc * Le * w.unsqueeze(-1), Le), light_pdf=pdf_l,
                        jac_pk=torch.where(has_rc, rc_pk, prev_pdf), jac_pr=torch.where(has_rc, rc_pr, torch.zeros_like(rc_pr)),
                        jac_geo=torch.where(has_rc, rc_geo, geo_in))
                    sel = torch.nonzero(emits).flatten()
                    u = Sampler.uniform(key[sel], depth, Dim.RESERVOIR, 1)[:, 0]
                    res.add(lane[sel], cand[sel], c[sel], u, guards, "restir_pt.emission")
                else:
                    extra.index_add_(0, lane, finite_or_zero(c, guards, "restir_pt.emission"))

        if m >= max_depth:
            break
        s, t = coordinate_system(si.ns)
        wo_l = to_local(wo, s, t, si.ns)
        bsdf = ctx.materials.gather(si.material, si.uv, in_range=True)

        # ---- Emitter sampling (NEE): an event of length n = m + 1 ------------------------------
        if ctx.emitters.num_emitters > 0 and m + 1 >= n_min:
            u = Sampler.uniform(key, depth, Dim.LIGHT_SELECT, 3)
            ls = ctx.emitters.sample(u[:, 0], u[:, 1:3])
            wi, d2, cos_l, pdf_l = connect_to_light(ls, si.p)
            f_s, p_b = bsdf.eval_pdf(wo_l, to_local(wi, s, t, si.ns))
            ok = ~bsdf.is_delta() & (cos_l > 0) & (d2 > 0) & (max_component(f_s) > 0)
            idx = torch.nonzero(ok).flatten()
            if idx.numel() > 0:
                vis = ctx.intersector.visible(si.p[idx], si.ng[idx], ls.p[idx], ls.n[idx])
                idx = idx[vis]
            if idx.numel() > 0:
                c = beta * f_s * ls.radiance / (pdf_l + p_b).clamp_min(1e-30).unsqueeze(-1)
                if m >= 2 or direct_in_reservoir:
                    rough_m = rough_vertex(bsdf, thr)
                    here1 = ~has_rc & is_connectable(prev_rough, rough_m, prev_p, si.p, dist)      # r = m
                    here2 = ~has_rc & ~here1 & is_connectable(rough_m, torch.ones_like(rough_m), si.p, ls.p, dist)
                    b_l = square_to_uniform_triangle(u[:, 1:3])
                    rc_c = torch.where(has_rc, rc_r, torch.where(here1, torch.full_like(rc_r, m),
                                                                  torch.where(here2, torch.full_like(rc_r, m + 1), torch.zeros_like(rc_r))))
                    nee_val = f_s * ls.radiance / (pdf_l + p_b).clamp_min(1e-30).unsqueeze(-1)
                    cand = PathSample(
                        key=key, n=torch.full_like(rc_r, m + 1), nee_end=torch.ones_like(has_rc), rc=rc_c,
                        rc_prim=torch.where(has_rc, rc_prim, torch.where(here1, prim_id, ls.tri)),
                        rc_bary=_w(has_rc, rc_bary, _w(here1, bary, b_l)),
                        rc_wi=_w(has_rc, rc_wi, _w(here1, wi, torch.zeros_like(wi))),
                        rc_L=_w(has_rc, beta_rc * nee_val, _w(here1, ls.radiance / pdf_l.clamp_min(1e-30).unsqueeze(-1), ls.radiance)),
                        light_pdf=pdf_l,
                        jac_pk=torch.where(has_rc, rc_pk, torch.where(here1, prev_pdf, pdf_l)),
                        jac_pr=torch.where(has_rc, rc_pr, torch.zeros_like(rc_pr)),
                        jac_geo=torch.where(has_rc, rc_geo, torch.where(here1, geo_in, safe_div(cos_l, d2))))
                    uu = Sampler.uniform(key[idx], depth, Dim.EXTRA0, 1)[:, 0]
                    res.add(lane[idx], cand[idx], c[idx], uu, guards, "restir_pt.nee")
                else:
                    extra.index_add_(0, lane[idx], finite_or_zero(c[idx], guards, "restir_pt.nee"))

        # ---- BSDF sampling: extend the path to x_{m+1} ----------------------------------------
        u = Sampler.uniform(key, depth, Dim.BSDF_LOBE, 3)
        bs = bsdf.sample(wo_l, u[:, 0], u[:, 1:3])
        rough_s = rough_vertex(bsdf, thr, bs.delta)
        d_new = to_world(bs.wi, s, t, si.ns)
        d_new = unit(d_new)
        beta_rc = _w(has_rc, beta_rc * bs.weight, beta_rc)
        found = ~has_rc & is_connectable(prev_rough, rough_s, prev_p, si.p, dist)      # rc vertex x_m
        rc_r = torch.where(found, torch.full_like(rc_r, m), rc_r)
        rc_prim = torch.where(found, prim_id, rc_prim)
        rc_bary, rc_wi = _w(found, bary, rc_bary), _w(found, d_new, rc_wi)
        rc_pk, rc_pr = torch.where(found, prev_pdf, rc_pk), torch.where(found, bs.pdf, rc_pr)
        rc_geo = torch.where(found, geo_in, rc_geo)
        beta_rc = _w(found, torch.ones_like(beta_rc), beta_rc)
        beta = finite_or_zero(beta * bs.weight, guards, "restir_pt.bsdf_weight")
        prev_p, prev_rough, prev_pdf, prev_delta = si.p, rough_s, bs.pdf, bs.delta
        depth += 1
        alive = torch.nonzero(bs.valid & (max_component(beta) > 0)).flatten()
        if alive.numel() == 0:
            break
        state = [lane, key, beta, prev_p, prev_rough, prev_pdf, prev_delta, rc_r, rc_prim, rc_bary, rc_wi, rc_pk,
                 rc_pr, rc_geo, beta_rc, d_new, si.p, si.ng]
        (lane, key, beta, prev_p, prev_rough, prev_pdf, prev_delta, rc_r, rc_prim, rc_bary, rc_wi, rc_pk, rc_pr,
         rc_geo, beta_rc, d_new, p_cur, ng_cur) = (x.index_select(0, alive) for x in state)
        hit = ctx.intersector.intersect(offset_ray_origin(p_cur, ng_cur, d_new), d_new)
        if ctx.env_radiance is not None and depth + 1 >= n_min:  # environment: not resampled (no env NEE yet)
            miss = ~hit.valid
            extra.index_add_(0, lane[miss], beta[miss] * ctx.env_radiance)
        keep = torch.nonzero(hit.valid).flatten()
        state = [lane, key, beta, prev_p, prev_rough, prev_pdf, prev_delta, rc_r, rc_prim, rc_bary, rc_wi, rc_pk,
                 rc_pr, rc_geo, beta_rc, d_new]
        (lane, key, beta, prev_p, prev_rough, prev_pdf, prev_delta, rc_r, rc_prim, rc_bary, rc_wi, rc_pk, rc_pr,
         rc_geo, beta_rc, d_new) = (x.index_select(0, keep) for x in state)
        prim_id, bary, wo = hit.prim[keep], hit.bary[keep], -d_new

    # ---- Merge the K candidates of each pixel (sum M, sum F), then finalize RIS ----------------
    if ctx.env_radiance is not None and n_min <= 1:
        emitted = emitted + torch.where(prim.valid.repeat(K).unsqueeze(-1), torch.zeros_like(emitted), ctx.env_radiance.expand_as(emitted))
    w_sum = res.w_sum.view(K, P)
    sample, f = res.sample[torch.arange(P, device=dev)], res.f[:P]
    if K > 1:
        u = Sampler.uniform(sampler.key(torch.arange(P, device=dev), 1 << 20), 0, Dim.RESERVOIR, 1)[:, 0]
        from .reservoir import resample
        _, sample, f = resample(u, [w_sum[s] for s in range(K)], [res.sample[s * P + torch.arange(P, device=dev)] for s in range(K)],
                                [res.f[s * P:(s + 1) * P] for s in range(K)])
    total = w_sum.sum(0)
    W = safe_div(total, p_hat(f) * K)
    reservoir = PathReservoir(sample=sample, f=f, W=W, M=torch.full((P,), float(K), device=dev),
                              F=res.F.view(K, P, 3).sum(0) / K)
    return CandidateOutput(reservoir=reservoir, emitted=emitted[:P], extra=extra.view(K, P, 3).sum(0) / K)
