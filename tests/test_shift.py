"""Shift mappings (torch_restcv.shift): identity on the own pixel, T^-1(T(x)) = x, J J^-1 = 1,
the geometry factor of J against a finite-difference solid-angle estimate, and failure cases."""
import math

import pytest
import torch

import torch_restcv as trc
from torch_restcv.integrators.restir_pt import generate_candidates, primary_hits
from torch_restcv.sampling import Sampler
from torch_restcv.scene.camera import generate_rays
from torch_restcv.shift import PathSample, RcRule, reconnection_geometry, shift, shift_paths

W = H = 16


def _setup(variant):
    scene = trc.scenes.cornell_box(variant, width=W, height=H)
    r = trc.Renderer(scene, trc.RenderConfig(width=W, height=H, max_depth=6, aovs=[]))
    pix = torch.arange(W * H)
    xy = torch.stack([(pix % W).float() + 0.5, (pix // W).float() + 0.5], -1)
    o, d = generate_rays(r.camera, xy, W, H)
    prim = primary_hits(r.ctx, r.ctx.intersector.intersect(o, d), o, d)
    return r.ctx, prim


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
