"""Temporal reuse with Talbot MIS over the current and the reprojected previous sample (ALGORITHM.md 2.2).

    M_p' = min(H M_c, M_p)
    m_c  = M_c p̂_c(y_c) / (M_c p̂_c(y_c) + M_p' p̂_p(T_{c->p} y_c) J_{c->p})        (0 if W_c = 0)
    m_p  = M_p' p̂_p(y_p) / (M_p' p̂_p(y_p) + M_c p̂_c(T_{p->c} y_p) J_{p->c})      (0 on failure)
    w_c  = p̂_c(y_c) W_c m_c,   w_p = p̂_c(T_{p->c} y_p) J_{p->c} W_p m_p
    W    = (w_c + w_p) / p̂_c(y),   M = M_c + M_p'

y_c -> p is shifted onto the *previous* frame's primary hit of pixel p (previous camera, same
BVH: static scenes only), y_p -> c onto the current one. Pixels whose reprojection is off screen,
hits nothing, or fails the normal / depth test keep their fresh reservoir (and fresh F: disocclusion).

Control variates (``rules``, :func:`torch_restcv.cv.cv_rules`), with g = f_p(T_{c->p} y_c),
h = f_c(T_{p->c} y_p):

    D̂_t = W_c [m_c f_c(y_c) - ω̄_c J_{c->p} g] + W_p [m_p J_{p->c} h - ω_p f_p(y_p)]
    ω̄_c = m_c if p̂_p(g) J_{c->p} > 0 else 0,   ω_p = m_p if the p -> c shift succeeded else 1
    F   = (M_c F_c + M_p' (F_p + D̂_t)) / (M_c + M_p')                    (ReSTCV, ConstRatio, STCV)
    F   = m_c W_c f_c(y_c) + m_p W_p J_{p->c} h                           (Decoupled)
"""
from __future__ import annotations

import torch

from ...cv import CVRules
from ...numerics import GuardStats, finite_or_zero, safe_div
from ...sampling import Dim, Sampler
from ...shift import PrimaryHits, RcRule, shift_paths
from .reservoir import PathReservoir, p_hat, resample
from .vbuffer import reproject
from ...vecmath import dot, length

__all__ = ["temporal_reuse"]


def temporal_reuse(ctx, cur: PathReservoir, prim: PrimaryHits, prev: PathReservoir, prim_prev: PrimaryHits,
                   camera_prev, camera_pos: torch.Tensor, width: int, height: int, sampler: Sampler, rule: RcRule,
                   history_cap: float = 20.0, normal_threshold: float = 0.5, depth_threshold: float = 0.1,
                   guards: GuardStats | None = None, rules: CVRules | None = None,
                   static: bool = False) -> tuple[PathReservoir, torch.Tensor]:
    """Talbot-MIS temporal resampling for all P pixels. Returns (reservoirs, (P,) bool reused).

    ``rules`` (None: Disable) selects the CV update of F and whether the sample is resampled.
    ``static``: the camera did not move (``scene.features``): reprojection is the identity.
    """
    dev = cur.W.device
    P = width * height
    pix = torch.arange(P, device=dev)
    # ---- Reprojection and rejection -----------------------------------------------------------
    # Animated meshes: the Renderer sets ``ctx.ctx_prev`` (last frame's geometry and BVH; None when
    # nothing moved). The current hits are reprojected from where their surface points were last
    # frame, and y_c -> p is shifted in last frame's scene.
    ctx_prev = getattr(ctx, "ctx_prev", None)
    moved = prim
    if ctx_prev is not None:
        from ...accel import Hit

        sp = ctx_prev.geometry.interaction(Hit(t=prim.depth, prim=prim.prim, bary=prim.bary, valid=None))
        moved = PrimaryHits(valid=prim.valid, p=sp.p, ng=sp.ng, ns=sp.ns, wo=prim.wo, prim=prim.prim, bary=prim.bary,
                            depth=prim.depth)
    if static and ctx_prev is None:   # same camera, same geometry: pixel p was pixel p last frame
        pp, on = pix, prim.valid
    else:
        pp, on = reproject(camera_prev, moved, width, height)
    pv = prim_prev[pp]
    d_prev = length(pv.p - camera_pos.to(pv.p))   # distance to the *current* camera
    d_ref = prim.depth if ctx_prev is None else length(moved.p - camera_pos.to(pv.p))
    ok = on & pv.valid & prim.valid & (dot(moved.ns, pv.ns) >= normal_threshold) \
        & ((d_ref - d_prev).abs() < depth_threshold * prim.depth)
    idx = torch.nonzero(ok).flatten()
    out = cur.clone()
    if idx.numel() == 0:
        return out, ok
    p = pp[idx]
    c, q = cur[idx], prev[p]
    Mc = c.M
    Mp = torch.minimum(q.M, history_cap * Mc)
    ph_c, ph_p = p_hat(c.f), p_hat(q.f)
    # ---- Shifts: y_c -> p (previous V-buffer), y_p -> c (current V-buffer) ---------------------
    a = shift_paths(ctx if ctx_prev is None else ctx_prev, c.sample, prim_prev[p], rule, guards)
    b = shift_paths(ctx, q.sample, prim[idx], rule, guards)
    ph_b = p_hat(b.f)
    # ---- Talbot weights ---------------------------------------------------------------------
    m_c = torch.where(c.W > 0, safe_div(Mc * ph_c, Mc * ph_c + Mp * p_hat(a.f) * a.jac), torch.zeros_like(Mc))
    m_p = torch.where(b.valid, safe_div(Mp * ph_p, Mp * ph_p + Mc * ph_b * b.jac), torch.zeros_like(Mc))
    w_c = ph_c * c.W * m_c
    w_p = finite_or_zero(ph_b * b.jac * q.W * m_p, guards, "restir_pt.temporal_weight")
    if rules is not None and rules.output_F:
        out.F[idx] = _temporal_F(rules, c, q, Mc, Mp, m_c, m_p, a, b, guards)
    if rules is not None and not rules.resample:  # STCV: keep the fresh sample and W, accumulate M
        out.M[idx] = Mc + Mp
        return out, ok
    u = Sampler.uniform(sampler.key(pix[idx], (1 << 22)), 0, Dim.RESERVOIR, 1)[:, 0]
    total, sample, f = resample(u, [w_c, w_p], [c.sample, b.sample], [c.f, b.f], guards)
    W = safe_div(total, p_hat(f))
    W = torch.where(torch.isfinite(W) & (W > 0), W, torch.zeros_like(W))
    out.sample.scatter_(idx, sample)
    out.f[idx], out.W[idx], out.M[idx] = f, W, Mc + Mp
    return out, ok


def _temporal_F(rules: CVRules, c: PathReservoir, q: PathReservoir, Mc, Mp, m_c, m_p, a, b, guards) -> torch.Tensor:
    """Temporal update of the accumulated estimate F (module docstring). Non-finite: keep F_c."""
    Wc, Wp = c.W.unsqueeze(-1), q.W.unsqueeze(-1)
    # ---- Current-domain estimate of ∫f_c from both samples (Talbot MIS) -------------------------
    s_c = Wc * m_c.unsqueeze(-1) * c.f + Wp * (m_p * b.jac).unsqueeze(-1) * b.f
    if rules.decoupled:
        F = s_c
    else:
        # ---- Previous-domain estimate of ∫f_p with the same weights, ω / ω̄ fallbacks ----------
        w_bar = torch.where(p_hat(a.f) * a.jac > 0, m_c, torch.zeros_like(m_c))
        w_p = torch.where(b.valid, m_p, torch.ones_like(m_p))
        s_p = Wc * (w_bar * a.jac).unsqueeze(-1) * a.f + Wp * w_p.unsqueeze(-1) * q.f
        D = s_c - s_p
        F = (Mc.unsqueeze(-1) * c.F + Mp.unsqueeze(-1) * (q.F + D)) / (Mc + Mp).unsqueeze(-1)
    bad = ~torch.isfinite(F).all(-1)
    if guards is not None:
        guards.add("restcv.temporal", bad.sum())
    return torch.where(bad.unsqueeze(-1), c.F, F)
