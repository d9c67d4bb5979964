"""Temporal reuse with Talbot MIS over the current and the reprojected previous sample (docs/algorithm.md 2.2).

    M_p' = min(H M_c, M_p)
    m_c  = M_c p̂_c(y_c) / (M_c p̂_c(y_c) + M_p' p̂_p(T_{c->p} y_c) J_{c->p})        (0 if W_c = 0)
    m_p  = M_p' p̂_p(y_p) / (M_p' p̂_p(y_p) + M_c p̂_c(T_{p->c} y_p) J_{p->c})      (0 on failure)
    w_c  = p̂_c(y_c) W_c m_c,   w_p = p̂_c(T_{p->c} y_p) J_{p->c} W_p m_p
    W    = (w_c + w_p) / p̂_c(y),   M = M_c + M_p'

y_c -> p is shifted onto the *previous* frame's primary hit of pixel p (previous camera; with
moving shapes in last frame's scene, ``prev_ctx``), y_p -> c onto the current one. Reprojection,
rejection and the Talbot weights are the shared ones of :mod:`torch_restcv.integrators.screen`. Pixels whose reprojection is off screen,
hits nothing, or fails the normal / depth test keep their fresh reservoir (and fresh F: disocclusion).

Control variates (``cv``, :func:`torch_restcv.cv.cv_rules`), with g = f_p(T_{c->p} y_c),
h = f_c(T_{p->c} y_p):

    D̂_t = W_c [m_c f_c(y_c) - ω̄_c J_{c->p} g] + W_p [m_p J_{p->c} h - ω_p f_p(y_p)]
    ω̄_c = m_c if p̂_p(g) J_{c->p} > 0 else 0,   ω_p = m_p if the p -> c shift succeeded else 1
    F   = (M_c F_c + M_p' (F_p + D̂_t)) / (M_c + M_p')                    (ReSTCV, ConstRatio, STCV)
    F   = m_c W_c f_c(y_c) + m_p W_p J_{p->c} h                           (Decoupled)
"""
from __future__ import annotations

import torch

from ...accel import Hit
from ...cv import CVRules
from ...numerics import finite_or_zero, safe_div
from ...reservoir import PathReservoir, path_target, resample_paths
from ...sampling import Dim, Sampler
from ...sampling.rng import Stream
from ...scene.camera import camera_distance
from ...shift import PrimaryHits, shift_paths
from ..context import RenderContext
from ..screen import reproject, similar, talbot_weights
from .passes import ReusePass
from .spatial import shift_nonempty

__all__ = ["temporal_reuse"]


def temporal_reuse(rp: ReusePass, cur: PathReservoir, prim: PrimaryHits, prev: PathReservoir, prim_prev: PrimaryHits,
                   camera, camera_prev, prev_ctx: RenderContext | None = None,
                   static: bool = False) -> tuple[PathReservoir, torch.Tensor]:
    """Talbot-MIS temporal resampling for all P pixels. Returns (reservoirs, (P,) bool reused).

    ``rp.cv`` (None: Disable) selects the CV update of F and whether the sample is resampled.
    ``prev_ctx``: last frame's scene when animated shapes moved (None: the current one).
    ``static``: the camera did not move (``scene.features``): reprojection is the identity.
    """
    ctx, s, cv, guards = rp.ctx, rp.settings, rp.cv, rp.guards
    dev = cur.W.device
    P = rp.width * rp.height
    pix = torch.arange(P, device=dev)
    # ---- Reprojection and rejection -----------------------------------------------------------
    # Moving shapes: the current hits are reprojected from where their surface points were last
    # frame, and y_c -> p is shifted in last frame's scene.
    moved = prim
    if prev_ctx is not None:
        sp = prev_ctx.geometry.interaction(Hit(t=prim.depth, prim=prim.prim, bary=prim.bary, valid=None))
        moved = PrimaryHits(valid=prim.valid, p=sp.p, ng=sp.ng, ns=sp.ns, wo=prim.wo, prim=prim.prim, bary=prim.bary,
                            depth=prim.depth)
    if static and prev_ctx is None:   # same camera, same geometry: pixel p was pixel p last frame
        pp, on = pix, prim.valid
    else:
        pp, on = reproject(camera_prev, moved.p, rp.width, rp.height, rp.view_height)
    pv = prim_prev[pp]
    d_prev = camera_distance(camera, pv.p)   # distance to the *current* camera
    d_ref = prim.depth if prev_ctx is None else camera_distance(camera, moved.p)
    ok = on & pv.valid & prim.valid & similar(moved.ns, d_ref, pv.ns, d_prev, s.normal_threshold, s.depth_threshold)
    idx = torch.nonzero(ok).flatten()
    out = cur.clone()
    if idx.numel() == 0:
        return out, ok
    p = pp[idx]
    c, q = cur[idx], prev[p]
    Mc = c.M
    Mp = torch.minimum(q.M, s.history * Mc)
    ph_c, ph_p = path_target(c.f), path_target(q.f)
    # ---- Shifts: y_c -> p (previous V-buffer), y_p -> c (current V-buffer) ---------------------
    # (Disable mode: only the samples with W > 0 are shifted; m_c and w_p are 0 for the others.)
    if cv is None:
        a = shift_nonempty(ctx if prev_ctx is None else prev_ctx, c.sample, prim_prev[p], c.W, rp.shift_rule, guards)
        b = shift_nonempty(ctx, q.sample, prim[idx], q.W, rp.shift_rule, guards)
    else:
        a = shift_paths(ctx if prev_ctx is None else prev_ctx, c.sample, prim_prev[p], rp.shift_rule, guards)
        b = shift_paths(ctx, q.sample, prim[idx], rp.shift_rule, guards)
    ph_b = path_target(b.f)
    # ---- Talbot weights ---------------------------------------------------------------------
    zero = torch.zeros_like(Mc)
    m_c = torch.where(c.W > 0, talbot_weights(torch.stack([Mc * ph_c, Mp * path_target(a.f) * a.jac], -1))[:, 0], zero)
    m_p = torch.where(b.valid, talbot_weights(torch.stack([Mp * ph_p, Mc * ph_b * b.jac], -1))[:, 0], zero)
    w_c = ph_c * c.W * m_c
    w_p = finite_or_zero(ph_b * b.jac * q.W * m_p, guards, "restir_pt.temporal_weight")
    if cv is not None and cv.output_F:
        out.F[idx] = _temporal_F(cv, c, q, Mc, Mp, m_c, m_p, a, b, guards)
    if cv is not None and not cv.resample:  # STCV: keep the fresh sample and W, accumulate M
        out.M[idx] = Mc + Mp
        return out, ok
    u = Sampler.uniform(rp.sampler.key(pix[idx], int(Stream.TEMPORAL_REUSE)), 0, Dim.RESERVOIR, 1)[:, 0]
    total, sample, f = resample_paths(u, [w_c, w_p], [c.sample, b.sample], [c.f, b.f], guards)
    W = safe_div(total, path_target(f))
    W = torch.where(torch.isfinite(W) & (W > 0), W, torch.zeros_like(W))
    out.sample.scatter_(idx, sample)
    out.f[idx], out.W[idx], out.M[idx] = f, W, Mc + Mp
    return out, ok


def _temporal_F(cv: CVRules, c: PathReservoir, q: PathReservoir, Mc, Mp, m_c, m_p, a, b, guards) -> torch.Tensor:
    """Temporal update of the accumulated estimate F (module docstring). Non-finite: keep F_c."""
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
    if guards is not None:
        guards.add("restcv.temporal", bad.sum())
    return torch.where(bad.unsqueeze(-1), c.F, F)
