"""Shift mappings (torch_restcv.shift): identity on the own pixel, T^-1(T(x)) = x, J J^-1 = 1,
the geometry factor of J against a finite-difference solid-angle estimate, the hybrid shift's whole J
against finite differences of the shift map in primary sample space (the identity and round-trip
tests alone pass for an inverted J or one without the pdf ratio; that one does not), and failure cases."""
import math

import pytest
import torch

import torch_restcv as trc
from torch_restcv.integrators.restir_pt import generate_candidates
from torch_restcv.sampling import Sampler
from torch_restcv.shift import PathSample, RcRule, reconnection_geometry, shift, shift_paths
from torch_restcv.testing.shift_checks import primary_at_centres

W = H = 16


def _setup(variant):
    scene = trc.scenes.cornell_box(variant, width=W, height=H)
    r = trc.Renderer(scene, trc.RenderConfig(width=W, height=H, max_depth=6, aovs=[]))
    ctx, _, prim = primary_at_centres(r, W, H)
    return ctx, prim


@pytest.fixture(scope="module", params=["diffuse", "glossy"])
def setup(request):
    return _setup(request.param)


def _close(f, f_ref, jac, jac_ref, strict=True):
    """f and J agree to float32 precision; without the near-field rule (reconnection mode) very short
    edges (and sharp glossy lobes) lose float32 precision, so there 95% of lanes must agree to 1%."""
    ef = ((f - f_ref).abs() / (f_ref.abs() + 1e-5)).amax(-1)
    ej = (jac - jac_ref).abs() / jac_ref
    if strict:
        assert float(ef.max()) < 2e-3 and float(ej.max()) < 5e-3
    else:
        assert float((ef < 1e-2).float().mean()) > 0.95 and float((ej < 1e-2).float().mean()) > 0.95


def _samples(ctx, prim, rule, frames=3):
    out = [generate_candidates(ctx, prim, Sampler(3, f), 6, rule).reservoir for f in range(frames)]
    return out


@pytest.mark.parametrize("mode", ["hybrid", "reconnection", "random_replay"])
def test_shift_to_own_pixel_is_identity(setup, mode):
    ctx, prim = setup
    rule = RcRule(mode)
    for res in _samples(ctx, prim, rule, 2):
        ok = res.W > 0
        f, jac, valid = shift(res.sample, prim, ctx, rule)
        if mode != "reconnection":
            assert bool(valid[ok].all())
        ok = ok & valid
        assert float(ok.float().mean()) > 0.5
        _close(f[ok], res.f[ok], jac[ok], torch.ones_like(jac[ok]), strict=mode != "reconnection")


@pytest.mark.parametrize("mode", ["hybrid", "reconnection", "random_replay"])
def test_round_trip_and_jacobian_product(setup, mode):
    ctx, prim = setup
    rule = RcRule(mode)
    pix = torch.arange(W * H)
    n_checked = 0
    for step in (1, W, 3 * W - 2):
        dst = (pix + step) % (W * H)
        for res in _samples(ctx, prim, rule, 2):
            a = shift_paths(ctx, res.sample, prim[dst], rule)
            b = shift_paths(ctx, a.sample, prim, rule)
            m = (res.W > 0) & a.valid
            n_checked += int(m.sum())
            # T_{j->i}(T_{i->j}(x)) == x where defined: the inverse shift succeeds and gives f_i(x) back.
            assert bool(b.valid[m].all())
            prod = a.jac[m] * b.jac[m]
            _close(b.f[m], res.f[m], prod, torch.ones_like(prod), strict=mode != "reconnection")
            # The reverse shift of a failed forward shift is irrelevant; failures are exact zeros.
            assert bool((a.f[~a.valid] == 0).all()) and bool((a.jac[~a.valid] == 0).all())
    assert n_checked > 100


def _solid_angle(o, a, b, c):
    """Solid angle of triangle (a, b, c) seen from o (Van Oosterom & Strackee 1983), float64."""
    ra, rb, rc = a - o, b - o, c - o
    la, lb, lc = (torch.linalg.norm(v, dim=-1) for v in (ra, rb, rc))
    num = (ra * torch.cross(rb, rc, dim=-1)).sum(-1).abs()
    den = la * lb * lc + (ra * rb).sum(-1) * lc + (ra * rc).sum(-1) * lb + (rb * rc).sum(-1) * la
    return 2.0 * torch.atan2(num, den)


def test_geometry_factor_matches_finite_difference_solid_angle():
    """dw'/dw of the reconnection mapping (x_r fixed in area) is the ratio of |cos|/d^2 factors."""
    g = torch.Generator().manual_seed(0)
    n = 200
    p_r = torch.randn(n, 3, generator=g, dtype=torch.float64)
    nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    pk = p_r + torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1) * (0.5 + torch.rand(n, 1, generator=g, dtype=torch.float64) * 3)
    pk2 = p_r + torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1) * (0.5 + torch.rand(n, 1, generator=g, dtype=torch.float64) * 3)
    # A tiny square patch dA around x_r in its tangent plane (two triangles).
    t1 = torch.nn.functional.normalize(torch.cross(nrm, torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1), dim=-1)
    t2 = torch.cross(nrm, t1, dim=-1)
    h = 1e-3
    c = [p_r + h * (sx * t1 + sy * t2) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]

    def omega(o):
        return _solid_angle(o, c[0], c[1], c[2]) + _solid_angle(o, c[0], c[2], c[3])

    _, _, _, geo1 = reconnection_geometry(pk.float(), p_r.float(), nrm.float())
    _, _, _, geo2 = reconnection_geometry(pk2.float(), p_r.float(), nrm.float())
    keep = (geo1 > 1e-3) & (geo2 > 1e-3)
    fd = (omega(pk2) / omega(pk))[keep]
    assert torch.allclose((geo2 / geo1).double()[keep], fd, rtol=1e-3)


def test_failure_cases_give_zero(setup, monkeypatch):
    ctx, prim = setup
    rule = RcRule()
    res = _samples(ctx, prim, rule, 1)[0]
    ok = res.W > 0

    def is_failure(f, jac, valid, mask):
        return bool((~valid[mask]).all()) and bool((f[mask] == 0).all()) and bool((jac[mask] == 0).all())

    # Empty sample (W = 0 / n = 0) and invalid destination.
    empty = PathSample.empty(W * H, prim.p.device)
    assert is_failure(*shift(empty, prim, ctx, rule), torch.ones(W * H, dtype=torch.bool))
    bad_dst = prim.where(torch.zeros(W * H, dtype=torch.bool), prim)
    bad_dst.valid[:] = False
    assert is_failure(*shift(res.sample, bad_dst, ctx, rule), ok)
    # Near field: the same samples shifted with a near-field distance longer than the box fail where they reconnect.
    rc = ok & (res.sample.rc > 0)
    assert bool(rc.any())
    assert is_failure(*shift(res.sample, prim, ctx, RcRule("hybrid", 0.2, 10.0)), rc)
    # Reconnection-only shift of a sample whose rc vertex is not x_2.
    not2 = ok & (res.sample.rc != 2)
    if bool(not2.any()):
        assert is_failure(*shift(res.sample, prim, ctx, RcRule("reconnection")), not2)
    # Jacobian-ratio rejection: threshold 0 keeps only |log J| ~ 0.
    pix = torch.arange(W * H)
    f, jac, valid = shift(res.sample, prim[(pix + 5) % (W * H)], ctx, RcRule("hybrid", jacobian_reject=0.01))
    assert bool((torch.maximum(jac[valid], 1 / jac[valid]) <= 1.01 + 1e-6).all())
    # Blocked reconnection: every visibility ray occluded -> every reconnecting shift fails.
    monkeypatch.setattr(ctx.intersector, "visible", lambda p0, n0, p1, n1, mask=None: torch.zeros(p0.shape[0], dtype=torch.bool))
    assert is_failure(*shift(res.sample, prim, ctx, rule), rc)


def test_delta_lobes_are_never_reconnected():
    """Smooth plastic / no rough vertex: the rc rule never picks an edge next to a delta lobe, so the
    rc vertex of every sample on the smooth-plastic box is beyond it, and shifts stay exact on the own pixel."""
    ctx, prim = _setup("plastic")
    rule = RcRule()
    res = _samples(ctx, prim, rule, 1)[0]
    ok = res.W > 0
    f, jac, valid = shift(res.sample, prim, ctx, rule)
    assert bool(valid[ok].all())
    assert torch.allclose(f[ok], res.f[ok], rtol=2e-3, atol=1e-5)


# ---- J of the hybrid shift against finite differences of the shift map ---------------------------
def _cosine_hemisphere_inverse(v: torch.Tensor) -> torch.Tensor:
    """Random numbers (N, 2) that ``square_to_cosine_hemisphere`` maps to the local directions ``v`` (N, 3):
    project to the disk (Malley), then invert the Shirley-Chiu concentric map wedge by wedge."""
    x, y = v[:, 0], v[:, 1]
    rho = torch.sqrt(x * x + y * y)
    horiz = x.abs() >= y.abs()                      # wedge |r1| >= |r2|: point = r1 (cos phi, sin phi)
    r1_h = torch.copysign(rho, x)
    r2_h = (4.0 / math.pi) * torch.atan(y / torch.where(x == 0, torch.ones_like(x), x)) * r1_h
    r2_v = torch.copysign(rho, y)                   # wedge |r2| > |r1|: phi = pi/2 - (pi/4) r1 / r2
    r1_v = (4.0 / math.pi) * torch.atan(x / torch.where(y == 0, torch.ones_like(y), y)) * r2_v
    r1, r2 = torch.where(horiz, r1_h, r1_v), torch.where(horiz, r2_h, r2_v)
    return torch.stack([(r1 + 1.0) / 2.0, (r2 + 1.0) / 2.0], -1)


def _local(w, n):
    from torch_restcv.sampling import coordinate_system, to_local

    s, t = coordinate_system(n)
    return to_local(w, s, t, n)


def _shift_map(u, x1, n1, x1_dst, n1_dst, tri):
    """The hybrid shift's map on the first bounce of a path reconnected at x_2, in primary sample space,
    float64: u (N, 2) -> direction at the source x_1 -> x_2 on the plane of triangle ``tri`` (N, 3, 3) ->
    direction x'_1 -> x_2 at the destination -> the random numbers u' that sample it there (N, 2)."""
    from torch_restcv.materials._warp import square_to_cosine_hemisphere
    from torch_restcv.sampling import coordinate_system, to_world

    s, t = coordinate_system(n1)
    w = to_world(square_to_cosine_hemisphere(u), s, t, n1)
    ng = torch.nn.functional.normalize(torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1), dim=-1)
    tt = ((tri[:, 0] - x1) * ng).sum(-1) / (w * ng).sum(-1)
    x2 = x1 + tt.unsqueeze(-1) * w
    w_dst = torch.nn.functional.normalize(x2 - x1_dst, dim=-1)
    return _cosine_hemisphere_inverse(_local(w_dst, n1_dst)), x2


def _fd_jacobian(u, args, h):
    """|det d u'/d u| by central differences with step h."""
    cols = []
    for a in range(2):
        e = torch.zeros_like(u)
        e[:, a] = h
        cols.append((_shift_map(u + e, *args)[0] - _shift_map(u - e, *args)[0]) / (2 * h))
    return (cols[0][:, 0] * cols[1][:, 1] - cols[0][:, 1] * cols[1][:, 0]).abs()


def test_hybrid_jacobian_matches_finite_differences_of_the_shift_map():
    """J returned by the hybrid shift is |det du'/du| of the shift map in primary sample space.

    Diffuse Cornell box, samples whose rc vertex is x_2 (reconnection from the destination's primary hit
    x'_1): the map u -> u' (u: the source's random numbers of the first bounce, u': those that sample the
    reconnection direction at x'_1) is evaluated in float64 from scene data only (cosine warp, the plane
    of x_2's triangle, the inverse concentric map), and differentiated by central differences. With a
    Lambertian x_2 the factor p'(w_r) / p(w_r) is 1, so J = [geometry ratio] x [pdf ratio at x_1]; the
    test checks that the comparison has the power to catch 1 / J and J without the pdf ratio (each must
    fail the same tolerance on most lanes)."""
    from torch_restcv.sampling import Dim

    ctx, prim = _setup("diffuse")
    rule = RcRule("hybrid")
    pix = torch.arange(W * H)
    rows = []
    for f in range(3):
        res = generate_candidates(ctx, prim, Sampler(3, f), 6, rule).reservoir
        for step in (1, W + 3, 5 * W - 4):
            dst = (pix + step) % (W * H)
            a = shift_paths(ctx, res.sample, prim[dst], rule)
            # x_2 reached by the BSDF sample of the first bounce (not an NEE end at x_2).
            by_bsdf = (res.sample.n >= 3) | ~res.sample.nee_end
            m = torch.nonzero((res.W > 0) & a.valid & (res.sample.rc == 2) & by_bsdf).flatten()
            ps = res.sample[m]
            u = Sampler.uniform(ps.key, 0, Dim.BSDF_LOBE, 3)[:, 1:3].double()
            tri = ctx.geometry.vertices[ps.rc_prim].double()
            b = ps.rc_bary.double()
            xr = (1 - b[:, :1] - b[:, 1:]) * tri[:, 0] + b[:, :1] * tri[:, 1] + b[:, 1:] * tri[:, 2]
            args = (prim.p[m].double(), prim.ns[m].double(), prim.p[dst[m]].double(), prim.ns[dst[m]].double(), tri)
            _, x2 = _shift_map(u, *args)
            # Geometry ratio alone, for the power check: |cos'_r| / d'^2 over |cos_r| / d^2 (face normal at x_r).
            ng = ctx.geometry.face_normal[ps.rc_prim].double()

            def geo(x):
                dv = xr - x
                d2 = (dv * dv).sum(-1)
                return ((dv * ng).sum(-1).abs() / d2.sqrt()) / d2

            rows.append(dict(jac=a.jac[m].double(), fd=_fd_jacobian(u, args, 1e-5), fd2=_fd_jacobian(u, args, 2e-5),
                             hit=(x2 - xr).norm(dim=-1), geo=geo(args[2]) / geo(args[0])))
    cat = {k: torch.cat([r[k] for r in rows]) for k in rows[0]}
    # The map reproduces the stored sample (u hits x_r), and the FD is converged (away from the
    # concentric map's wedge seams, where two step sizes disagree).
    use = (cat["hit"] < 1e-4) & ((cat["fd"] - cat["fd2"]).abs() < 1e-4 * cat["fd"])
    n = int(use.sum())
    assert n > 200 and n > 0.8 * len(use), (n, len(use))
    jac, fd, g = cat["jac"][use], cat["fd"][use], cat["geo"][use]
    informative = (fd.log().abs() > 0.1) & ((fd / g).log().abs() > 0.1)   # lanes where the wrong Js differ
    assert int(informative.sum()) > 50

    def agree(j):
        return ((j - fd).abs() / fd < 1e-3).float()

    print(f"hybrid J vs finite differences: {n} lanes, {float(agree(jac).mean()):.3f} agree to 1e-3, "
          f"median rel err {float(((jac - fd).abs() / fd).median()):.2e}")
    assert float(agree(jac).mean()) > 0.99
    assert float(agree(1.0 / jac)[informative].mean()) < 0.05         # inverted J is caught
    assert float(agree(g)[informative].mean()) < 0.05                 # J without the pdf ratio is caught
