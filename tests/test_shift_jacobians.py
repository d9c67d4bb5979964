"""Finite-difference Jacobians of every shift case (torch_restcv.shift), in the measure of the code's J.

The shifts' integrands are in primary sample space (PSS), so the J that ``shift_paths`` returns must be
|det du'/du| of the shift map u -> u' on the random numbers of the source path (u) and of the offset path
(u': the numbers with which the destination's path tracer would have sampled it). The tests build that
map from the renderer's own pieces (its float32 prefix replay for the vertex positions, its BSDF
``sample`` run in float64 for the directions, the plane of x_r's triangle), invert ``sample``
numerically (Newton) for u', and differentiate by central differences; no factor of J is re-derived.

For a path reconnected at x_r = x_{k+1} (k >= 1) the map keeps the numbers of x_1 .. x_{k-1} (replayed)
and of x_{r+1} .. x_n (the reused suffix) and changes two pairs: u_k of x_k, which sampled w_k = x_k ->
x_r, and u_r of x_r, which sampled w_r = x_r -> x_{r+1}. u'_k depends on u_k alone (x_r moves with it,
x'_k does not), u'_r on u_k and u_r, so du'/du is block triangular and

    J = |det du'_k/du_k| |det du'_r/du_r|
      = ([|cos'_r| / d'^2] / [|cos_r| / d^2]) (p'(w'_k) / p(w_k)) (p(w_r | -w'_k) / p(w_r | -w_k))

(geometry ratio, pdf ratio at x_k, pdf ratio at the rc vertex x_r; the last block exists where x_{r+1}
was sampled by the BSDF at x_r, the lanes tested here). Each block is differentiated on its own, with
x_r's BSDF (texture lookups, normal map) at the stored x_r. Random replay keeps every number: J = 1.
The glossy surfaces are single-lobe rough conductors, so the lobe number is kept too; with a multi-lobe
BSDF (plastic) the code's J takes the lobe-mixture density, which is the determinant of no single map.

Each test also checks that it DISCRIMINATES: 1 / J and J without a pdf ratio (the ratios the code uses:
its cached ``jac_pk`` / ``jac_pr`` / ``jac_geo`` of the source and of the shifted sample) disagree with
the finite difference on most lanes, so the test fails if the code computed either of them.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.accel import offset_ray_origin
from torch_restcv.integrators.restir_pt import generate_candidates
from torch_restcv.materials.record import MaterialKind
from torch_restcv.sampling import Dim, Sampler, coordinate_system, to_local, to_world
from torch_restcv.scene.builtin import cornell_box_dict
from torch_restcv.shift import RcRule, shift_paths
from torch_restcv.testing.shift_checks import primary_at_centres

W = H = 16
DEPTH = 6
F64 = torch.float64
STEPS = (1, W + 3, 5 * W - 4)       # destination pixel = source pixel + step (mod W H)
# |J - J_fd| / J_fd per lane. J_fd is float64 (its two step sizes agree to 1e-4); J is float32, and its
# cached source pdf p(w_k) is the density of the sampled ray, which leaves from the offset origin
# x_k + ~2e-5 n_g (accel.RAY_EPS) and so misses the direction x_k -> x_r by ~2e-5 / d rad (2e-4 at the
# near-field distance 0.1): at grazing cosines that moves p by ~1e-3. The wrong Js are off by >= 10 %.
TOL = 3e-3


# ---- Scenes ---------------------------------------------------------------------------------------
def _conductor(alpha, **extra):
    return {"type": "twosided", "bsdf": {"type": "roughconductor", "distribution": "ggx", "alpha": alpha,
                                         "material": "Al", **extra}}


def _scene(name: str) -> dict:
    """Scene dicts (Cornell box geometry). ``glossy``: the built-in glossy box (GGX gold tall box, alpha
    0.15, aluminium back wall, alpha 0.3) with a gold floor of alpha 0.12 and copper / aluminium side
    walls of alpha 0.3 / 0.4: a path whose x_1 is on the floor or the tall box (not rough for the rc rule's
    0.2) reconnects at x_3 or later, the rest mostly at x_2; ``all_glossy``: rough conductors (alpha
    0.3-0.5) everywhere; ``textured``: floor and back wall of a conductor with a bitmap roughness and a
    checkerboard reflectance; ``normalmap`` / ``bumpmap``: floor and back wall of a normal- / bump-mapped
    rough copper."""
    if name in ("glossy", "all_glossy"):
        d = cornell_box_dict("glossy", W, H, DEPTH)
        d["floor"]["bsdf"] = _conductor(0.12, material="Au")
        d["red_wall"]["bsdf"] = _conductor(0.3, material="Cu")
        d["green_wall"]["bsdf"] = _conductor(0.4)
        if name == "all_glossy":
            for k, a in (("floor", 0.3), ("tall_box", 0.35), ("ceiling", 0.5), ("short_box", 0.4)):
                d[k]["bsdf"] = _conductor(a)
        return d
    d = cornell_box_dict("diffuse", W, H, DEPTH)
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:16, 0:16] / 16.0
    inner = {"type": "roughconductor", "distribution": "ggx", "alpha": 0.3, "material": "Cu"}
    if name == "textured":
        alpha = {"type": "bitmap", "data": (0.25 + 0.3 * rng.random((7, 5))).astype(np.float32), "raw": True}
        board = {"type": "checkerboard", "color0": [0.9, 0.6, 0.3], "color1": [0.3, 0.5, 0.9],
                 "to_uv": [[4, 0, 0], [0, 4, 0], [0, 0, 1]]}
        mat = _conductor(alpha, specular_reflectance=board)
    elif name == "normalmap":
        tilt = np.stack([0.5 * np.sin(2 * np.pi * xx), 0.5 * np.cos(2 * np.pi * yy), np.ones_like(xx)], -1)
        nmap = ((tilt / np.linalg.norm(tilt, axis=-1, keepdims=True) + 1) / 2).astype(np.float32)
        mat = {"type": "normalmap", "normalmap": {"type": "bitmap", "data": nmap, "raw": True}, "bsdf": inner}
    else:
        bumps = (0.5 + 0.5 * np.sin(2 * np.pi * xx) * np.sin(2 * np.pi * yy)).astype(np.float32)
        mat = {"type": "bumpmap", "scale": 0.25, "tex": {"type": "bitmap", "data": bumps, "raw": True}, "bsdf": inner}
    d["floor"]["bsdf"] = mat
    d["back"]["bsdf"] = mat
    return d


_CACHE: dict = {}


def _setup(name: str):
    """``(ctx, prim)``: the scene's context and pixel-centre primary hits (W H,), cached per module."""
    if name not in _CACHE:
        r = trc.Renderer(trc.load_scene(_scene(name)), trc.RenderConfig(width=W, height=H, max_depth=DEPTH, aovs=[]))
        ctx, _, prim = primary_at_centres(r, W, H)
        _CACHE[name] = (ctx, prim)
    return _CACHE[name]


# ---- The renderer's sampling in float64 -------------------------------------------------------------
@dataclass
class _V:
    """A path vertex in float64 (N lanes): position p, shading frame (s, t, ns) (N, 3), face normal ng,
    the renderer's BSDF there (``SurfaceBSDF`` cast to float64)."""

    p: torch.Tensor
    ns: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    ng: torch.Tensor
    bsdf: object

    @staticmethod
    def of(ctx, prim, bary):
        si = ctx.stages.interaction(ctx, prim, bary)
        ns = si.ns.double()
        s, t = coordinate_system(ns)
        return _V(si.p.double(), ns, s, t, si.ng.double(), ctx.materials.at(si, in_range=True).to(dtype=F64))

    def rep(self, idx):
        return _V(self.p[idx], self.ns[idx], self.s[idx], self.t[idx], self.ng[idx], self.bsdf[idx])


def _unit(v):
    return v / v.norm(dim=-1, keepdim=True)


def _sample(v: _V, wo, u0, u):
    """World direction (M, 3) that the BSDF of ``v`` samples from the world direction ``wo`` (M, 3) with
    the lobe number ``u0`` (M,) and the direction numbers ``u`` (M, 2); NaN where the sample is invalid."""
    bs = v.bsdf.sample(to_local(wo, v.s, v.t, v.ns), u0, u)
    w = _unit(to_world(bs.wi, v.s, v.t, v.ns))
    return torch.where(bs.valid.unsqueeze(-1), w, torch.full_like(w, float("nan")))


def _invert(v: _V, wo, u0, w, guess=None, grid=20, iters=10):
    """Numbers u (M, 2) with which ``v`` samples ``w`` from ``wo`` (the destination's u'), and the
    residual |sample(u) - w| (M,): a grid search (or ``guess``), then Newton steps with central-difference
    derivatives of ``sample`` (float64 throughout; one batched ``sample`` call per step)."""
    m = w.shape[0]
    e1, e2 = coordinate_system(w)
    if guess is None:
        g = (torch.arange(grid, dtype=F64) + 0.5) / grid
        cand = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)          # (G^2, 2)
        idx = torch.arange(m).repeat_interleave(cand.shape[0])
        c = (_sample(v.rep(idx), wo[idx], u0[idx], cand.repeat(m, 1)) * w[idx]).sum(-1)
        u = cand[torch.nan_to_num(c, nan=-2.0).view(m, -1).argmax(-1)]
    else:
        u = guess.clone()
    eps = 1e-7
    five = torch.arange(m).repeat(5)
    v5, wo5, u05 = v.rep(five), wo[five], u0[five]
    d_u = torch.tensor([[0, 0], [eps, 0], [-eps, 0], [0, eps], [0, -eps]], dtype=F64).repeat_interleave(m, 0)
    for _ in range(iters):
        d = _sample(v5, wo5, u05, u.repeat(5, 1) + d_u).view(5, m, 3)
        r = torch.stack([(d * e1).sum(-1), (d * e2).sum(-1)], -1)                        # (5, M, 2)
        jm = torch.stack([(r[1] - r[2]) / (2 * eps), (r[3] - r[4]) / (2 * eps)], -1)       # (M, 2, 2)
        det = jm[:, 0, 0] * jm[:, 1, 1] - jm[:, 0, 1] * jm[:, 1, 0]
        det = torch.where(det.abs() > 1e-300, det, torch.ones_like(det))
        step = torch.stack([jm[:, 1, 1] * r[0, :, 0] - jm[:, 0, 1] * r[0, :, 1],
                            jm[:, 0, 0] * r[0, :, 1] - jm[:, 1, 0] * r[0, :, 0]], -1) / det.unsqueeze(-1)
        u = (u - torch.nan_to_num(step).clamp(-0.05, 0.05)).clamp(1e-6, 1 - 1e-6)
    d = _sample(v, wo, u0, u)
    return u, torch.nan_to_num((d - w).norm(dim=-1), nan=1.0)


def _fd_det(fmap, u, hs=(1e-5, 2e-5)):
    """|det d fmap / d u| (M,) by central differences, for each step of ``hs``, and the largest Newton
    residual met. ``fmap(u (B, 2), idx (B,)) -> (u' (B, 2), residual (B,))`` evaluates the map on lanes
    ``idx``; all 4 len(hs) points are evaluated in one batch."""
    m = u.shape[0]
    e = torch.tensor([[h * sx, h * sy] for h in hs for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1))], dtype=F64)
    n = e.shape[0]
    up, res = fmap(u.repeat(n, 1) + e.repeat_interleave(m, 0), torch.arange(m).repeat(n))
    up = up.view(len(hs), 4, m, 2)
    dets = []
    for j, h in enumerate(hs):
        cu, cv = (up[j, 0] - up[j, 1]) / (2 * h), (up[j, 2] - up[j, 3]) / (2 * h)
        dets.append((cu[:, 0] * cv[:, 1] - cu[:, 1] * cv[:, 0]).abs())
    return dets, res.view(n, m).amax(0)


# ---- Paths: the renderer's prefix replay ----------------------------------------------------------
def _replay(ctx, hits, key, nb: int):
    """Vertices x_1 .. x_{nb+1} of paths from the primary hits ``hits`` (M lanes) replayed with the
    uniforms of ``key`` by the renderer's own float32 stages (as candidate generation and the shift's
    prefix replay do): a list of ``(prim, bary, wo, ok)`` per vertex, ``wo`` the world direction to the
    previous vertex."""
    prim, bary, wo, ok = hits.prim, hits.bary, hits.wo, hits.valid.clone()
    out = [(prim, bary, wo, ok)]
    for b in range(nb):
        v = ctx.stages.shade(ctx, ctx.stages.interaction(ctx, prim, bary), wo)
        bs, d = ctx.stages.sample_bsdf(v, key, b)
        tmax = torch.where(ok, torch.full_like(bs.pdf, float("inf")), torch.full_like(bs.pdf, -1.0))
        hit = ctx.intersector.intersect(offset_ray_origin(v.si.p, v.si.ng, d), d, tmax)
        ok = ok & bs.valid & hit.valid
        prim = torch.where(hit.valid, hit.prim, prim)
        bary = torch.where(hit.valid.unsqueeze(-1), hit.bary, bary)
        wo = -d
        out.append((prim, bary, wo, ok))
    return out


def _cat(parts):
    """Concatenate a list of records of the same dataclass type (``PathSample``) lane-wise."""
    return type(parts[0])(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(parts[0])})


def _lanes(ctx, prim, rule, frames, select):
    """Reservoir samples of ``frames`` frames (path lengths >= 3) shifted to the pixels ``STEPS`` further
    on, kept where the shift succeeded and ``select(sample)``: a dict of the source samples
    ``ps``, source and destination pixels, the code's J and the shifted samples ``out`` (M lanes)."""
    pix = torch.arange(W * H)
    rows = []
    for f in range(frames):
        res = generate_candidates(ctx, prim, Sampler(7, f), DEPTH, rule, direct="none").reservoir
        for step in STEPS:
            dst = (pix + step) % (W * H)
            a = shift_paths(ctx, res.sample, prim[dst], rule)
            m = torch.nonzero((res.W > 0) & a.valid & select(res.sample)).flatten()
            rows.append(dict(ps=res.sample[m], src=m, dst=dst[m], jac=a.jac[m], out=a.sample[m]))
    return {k: _cat([r[k] for r in rows]) if k in ("ps", "out") else torch.cat([r[k] for r in rows])
            for k in rows[0]}


def _reconnection_fd(ctx, prim, ps, src, dst):
    """Finite-difference J of the shift of samples ``ps`` (M lanes, rc vertex x_r = x_{k+1}, x_{r+1}
    sampled by the BSDF at x_r) from pixels ``src`` to ``dst``: ``(J_fd (M,), J_fd with twice the step
    (M,), ok (M,))``, ``ok`` where the map reproduces the stored sample (x_r, w_r), Newton converged and
    both reconnection edges are at least ``RcRule().distance`` long."""
    key, k = ps.key, ps.rc - 1
    kmax = int(k.max())

    def x_k(hits):   # x_k of each lane (its own k) after the replay: (prim, bary, wo, ok)
        vs = _replay(ctx, hits, key, kmax - 1)
        return [torch.stack([v[i] for v in vs])[k - 1, torch.arange(len(k))] for i in range(4)]

    xs, xd = x_k(prim[src]), x_k(prim[dst])                 # source x_k, offset x'_k
    vk, vdk = _V.of(ctx, xs[0], xs[1]), _V.of(ctx, xd[0], xd[1])
    wo_k, wo_dk = xs[2].double(), xd[2].double()
    vr = _V.of(ctx, ps.rc_prim, ps.rc_bary)
    tri = ctx.geometry.vertices[ps.rc_prim].double()        # (M, 3, 3) x_r's triangle
    b = ps.rc_bary.double()
    x_r = (1 - b[:, :1] - b[:, 1:]) * tri[:, 0] + b[:, :1] * tri[:, 1] + b[:, 1:] * tri[:, 2]
    ng = ctx.geometry.face_normal[ps.rc_prim].double()
    u_k = Sampler.uniform(key, k - 1, Dim.BSDF_LOBE, 3).double()   # numbers of x_k (lobe, 2 direction)
    u_r = Sampler.uniform(key, k, Dim.BSDF_LOBE, 3).double()       # numbers of x_r

    # Block of x_k: u_k -> w_k at x_k -> x_r on its triangle's plane -> w'_k = x'_k -> x_r -> u'_k.
    def hit_plane(u, i):
        w = _sample(vk.rep(i), wo_k[i], u_k[i, 0], u)
        t = ((tri[i, 0] - vk.p[i]) * ng[i]).sum(-1) / (w * ng[i]).sum(-1)
        return vk.p[i] + t.unsqueeze(-1) * w

    lanes = torch.arange(len(k))
    uk_dst, r0 = _invert(vdk, wo_dk, u_k[:, 0], _unit(x_r - vdk.p))
    det_k, worst_k = _fd_det(lambda u, i: _invert(vdk.rep(i), wo_dk[i], u_k[i, 0], _unit(hit_plane(u, i) - vdk.p[i]),
                                                  guess=uk_dst[i], iters=4), u_k[:, 1:])
    # Block of x_r: u_r -> w_r from -w_k -> u'_r that samples the same w_r from -w'_k.
    wo_r, wo_dr = _unit(vk.p - x_r), _unit(vdk.p - x_r)
    w_r = _sample(vr, wo_r, u_r[:, 0], u_r[:, 1:])
    ur_dst, r1 = _invert(vr, wo_dr, u_r[:, 0], w_r)
    det_r, worst_r = _fd_det(lambda u, i: _invert(vr.rep(i), wo_dr[i], u_r[i, 0],
                                                  _sample(vr.rep(i), wo_r[i], u_r[i, 0], u), guess=ur_dst[i], iters=4),
                             u_r[:, 1:])
    # The float64 map reproduces the stored sample: u_k hits x_r, u_r samples rc_wi (which the float32
    # path tracer sampled from float32 positions: up to ~1e-3 off in the sharp gold lobes).
    same = ((hit_plane(u_k[:, 1:], lanes) - x_r).norm(dim=-1) < 1e-4) & ((w_r - ps.rc_wi.double()).norm(dim=-1) < 2e-3)
    conv = torch.stack([r0, r1, worst_k, worst_r]).amax(0) < 1e-9
    # Edges shorter than the hybrid rule's near-field distance (only the reconnection rule has them) are
    # left out: there the ray offset of TOL's comment moves the code's p(w_k) by more than TOL.
    far = ((x_r - vk.p).norm(dim=-1) >= RcRule().distance) & ((x_r - vdk.p).norm(dim=-1) >= RcRule().distance)
    return det_k[0] * det_r[0], det_k[1] * det_r[1], same & conv & far & xs[3] & xd[3]


def _pdf(v: _V, wo, wi):
    """(M,) the renderer's BSDF density at ``v`` of world ``wi`` seen from world ``wo`` (float64)."""
    return v.bsdf.eval_pdf(to_local(wo, v.s, v.t, v.ns), to_local(wi, v.s, v.t, v.ns))[1]


def _agree(j, fd, use):
    """Fraction of the lanes ``use`` where ``j`` equals the finite difference ``fd`` to ``TOL``."""
    return float((((j - fd).abs() / fd) < TOL)[use].float().mean())


# ---- Reconnection shifts: hybrid at a glossy x_r that is not last, the reconnection rule alone, ----
# ---- reconnection into a textured / normal-mapped / bump-mapped x_r --------------------------------
RC_CASES = {
    # id: (scene, RcRule mode, frames)
    "hybrid-glossy-xr-not-last": ("glossy", "hybrid", 6),
    "reconnection-rule": ("glossy", "reconnection", 3),
    "textured-xr": ("textured", "hybrid", 4),
    "normalmap-xr": ("normalmap", "hybrid", 4),
    "bumpmap-xr": ("bumpmap", "hybrid", 4),
}


@pytest.mark.parametrize("case", list(RC_CASES))
def test_reconnection_jacobian_matches_finite_differences(case):
    """J of a reconnecting shift is |det du'/du| of the shift map (module docstring):

        J = [|cos'_r| / d'^2] / [|cos_r| / d^2] * p'(w'_k) / p(w_k) * p(w_r | -w'_k) / p(w_r | -w_k)

    on samples whose rc vertex x_r is a rough conductor (glossy: p(w_r | .) depends on the incoming
    direction) that is NOT the last vertex, with x_{r+1} sampled by x_r's BSDF (r < n, not an NEE end
    at x_{r+1}), shifted to pixels 1, W + 3 and 5 W - 4 further on. Cases: the hybrid rule in a box of
    rough conductors whose gold floor and box (alpha 0.12 / 0.15, below the rule's 0.2) make x_r = x_3 or
    x_4 (replayed prefix) on some lanes and x_2 on the rest; ``RcRule("reconnection")`` (x_r = x_2 always,
    no roughness or near-field rule) in the same box; x_r on a conductor with a bitmap roughness and a
    checkerboard reflectance; x_r on a normal-mapped and on a bump-mapped conductor. The code's J must
    match the finite difference on 97 % of the usable lanes (the map reproduces the stored x_r and w_r,
    Newton converged, two step sizes agree, edges >= 0.1), and each wrong J (1 / J; J without x_r's pdf
    ratio, the mutation that passed the other shift tests; J without x_k's pdf ratio; the geometry ratio
    alone) must fail on most lanes."""
    scene, mode, frames = RC_CASES[case]
    ctx, prim = _setup(scene)
    rule = RcRule(mode)

    def select(s):   # x_r a rough conductor, not last, x_{r+1} sampled by its BSDF
        kind = ctx.materials.at(ctx.stages.interaction(ctx, s.rc_prim, s.rc_bary), in_range=True).kind
        bsdf_next = (s.rc >= 2) & (s.rc < s.n) & ~(s.nee_end & (s.n == s.rc + 1))
        return bsdf_next & (kind == int(MaterialKind.ROUGH_CONDUCTOR))

    lanes = _lanes(ctx, prim, rule, frames, select)
    ps, out = lanes["ps"], lanes["out"]
    fd, fd2, ok = _reconnection_fd(ctx, prim, ps, lanes["src"], lanes["dst"])
    # Usable: ok, and the two steps agree (not within a step of a seam of the samplers' concentric maps).
    # The rest are mostly shifts into the far tail of the sharp gold lobes, whose u' lies within a step of
    # the unit square's edge.
    use = ok & ((fd - fd2).abs() < 1e-4 * fd)
    n = int(use.sum())
    assert n >= 30 and n > 0.7 * len(use), (n, len(use))
    jac = lanes["jac"].double()
    # The ratios the code multiplies (cached on the source sample and on the shifted one).
    geo, pk, pr = ((getattr(out, a) / getattr(ps, a)).double() for a in ("jac_geo", "jac_pk", "jac_pr"))
    print(f"{case}: {n} of {len(use)} lanes, rc {torch.bincount(ps.rc[use]).tolist()}, J agrees on "
          f"{_agree(jac, fd, use):.3f}, median rel err {float(((jac - fd).abs() / fd)[use].median()):.1e}")
    assert _agree(jac, fd, use) > 0.97
    if case == "hybrid-glossy-xr-not-last":   # the replayed prefix (x_r = x_3, x_4) is tested too
        deep = use & (ps.rc >= 3)
        assert int(deep.sum()) >= 5 and _agree(jac, fd, deep) > 0.9
    wrongs = {"1 / J": 1.0 / jac, "J without p(w_r | -w'_k) / p(w_r | -w_k)": jac / pr,
              "J without p'(w'_k) / p(w_k)": jac / pk, "geometry ratio alone": geo}
    print("  wrong Js agree on " + ", ".join(f"{k}: {_agree(v, fd, use):.3f}" for k, v in wrongs.items()))
    for name, wrong in wrongs.items():
        assert _agree(wrong, fd, use) < 0.2, name


# ---- Random replay -------------------------------------------------------------------------------
def _sphere_density(v: _V, wo, u, hs=(1e-5, 2e-5)):
    """|dw/du| (M,) of the BSDF sampling map u -> w at ``v`` from ``wo``: the solid angle its image covers
    per unit of primary sample space (u (M, 3): lobe number, 2 direction numbers), by central
    differences, for each step of ``hs``."""
    out = []
    for h in hs:
        d = []
        for a in range(2):
            e = torch.zeros_like(u[:, 1:])
            e[:, a] = h
            d.append((_sample(v, wo, u[:, 0], u[:, 1:] + e) - _sample(v, wo, u[:, 0], u[:, 1:] - e)) / (2 * h))
        out.append(torch.linalg.cross(d[0], d[1], dim=-1).norm(dim=-1))
    return out


def test_random_replay_jacobian_matches_finite_differences():
    """Random replay samples every direction w'_b of the offset path with the source's numbers u_b, so
    in primary sample space u' = u and J = 1. In solid angle the map w_b -> w'_b (x_b, x'_b fixed by the
    earlier bounces: block triangular again) has

        |det dw'/dw| = prod_b |dw'_b/du_b| / |dw_b/du_b| = prod_b p(w_b) / p'(w'_b),

    the pdf ratio of the replayed directions, and J = 1 = |det dw'/dw| prod_b p'(w'_b) / p(w_b). On a box
    of rough conductors (p depends on the incoming direction, so the ratio is not 1) the test
    differentiates the renderer's sampling maps at every replayed vertex of the source and the offset
    path (float64, central differences) and checks that this solid-angle Jacobian is the pdf ratio of
    the code's densities, and that the code's J converted with it, J prod_b p(w_b) / p'(w'_b), equals it.
    Discrimination: J = the pdf ratio (the solid-angle Jacobian taken for the PSS one) and J = its inverse
    must fail on most lanes."""
    ctx, prim = _setup("all_glossy")
    rule = RcRule("random_replay")
    lanes = _lanes(ctx, prim, rule, 2, lambda s: s.n >= 3)
    ps = lanes["ps"]
    nsc = torch.where(ps.nee_end, ps.n - 2, ps.n - 1)          # replayed BSDF samples (bounces 0 .. nsc - 1)
    path_s = _replay(ctx, prim[lanes["src"]], ps.key, int(nsc.max()))
    path_d = _replay(ctx, prim[lanes["dst"]], ps.key, int(nsc.max()))
    m = len(nsc)
    log_fd = [torch.zeros(m, dtype=F64), torch.zeros(m, dtype=F64)]   # log |det dw'/dw| for both steps
    log_ratio = torch.zeros(m, dtype=F64)                              # log prod_b p(w_b) / p'(w'_b)
    ok = torch.ones(m, dtype=torch.bool)
    for b in range(int(nsc.max())):
        live = nsc > b
        (ps_, bs_, wos, oks), (pd_, bd_, wod, okd) = path_s[b], path_d[b]
        ok = ok & (~live | (oks & okd))
        vs, vd = _V.of(ctx, ps_, bs_), _V.of(ctx, pd_, bd_)
        wos, wod = wos.double(), wod.double()
        u = Sampler.uniform(ps.key, b, Dim.BSDF_LOBE, 3).double()
        ds, dd = _sphere_density(vs, wos, u), _sphere_density(vd, wod, u)
        ratio = _pdf(vs, wos, _sample(vs, wos, u[:, 0], u[:, 1:])) / _pdf(vd, wod, _sample(vd, wod, u[:, 0], u[:, 1:]))
        for j in range(2):
            log_fd[j] = log_fd[j] + torch.where(live, torch.log(dd[j] / ds[j]), torch.zeros_like(ratio))
        log_ratio = log_ratio + torch.where(live, torch.log(ratio), torch.zeros_like(ratio))
    fd, fd2 = log_fd[0].exp(), log_fd[1].exp()
    use = ok & torch.isfinite(fd) & torch.isfinite(log_ratio) & ((fd - fd2).abs() < 1e-4 * fd)
    n = int(use.sum())
    assert n >= 100 and n > 0.8 * len(use), (n, len(use))
    ratio, jac = log_ratio.exp(), lanes["jac"].double()
    print(f"random replay: {n} of {len(use)} lanes, up to {int(nsc.max())} replayed bounces, pdf ratio = solid-angle "
          f"FD on {_agree(ratio, fd, use):.3f}, |log ratio| > 0.1 on {float((log_ratio.abs() > 0.1)[use].float().mean()):.2f},"
          f" J = 1 on {float(((jac - 1).abs() < 1e-6)[use].float().mean()):.2f}")
    assert _agree(ratio, fd, use) > 0.97                     # the solid-angle Jacobian is the pdf ratio
    assert _agree(jac * ratio, fd, use) > 0.97               # J (PSS) = |det dw'/dw| p'/p = 1
    for name, wrong in (("J = pdf ratio", ratio), ("J = 1 / pdf ratio", 1.0 / ratio)):
        assert _agree(wrong * ratio, fd, use) < 0.2, name
