"""Differentiable shading (torch_restcv.diff): ties to the renderer, autograd vs finite differences, CV merge."""
import pytest
import torch

import torch_restcv as trc
from torch_restcv.diff import scene_parameters, spatial_cv_merge, trace_paths, with_parameters


def _cfg(**kw):
    base = dict(width=16, height=16, spp=4, max_depth=5, seed=3)
    base.update(kw)
    return trc.RenderConfig(**base)


@pytest.mark.parametrize("variant, kw", [("diffuse", {}), ("glossy", {"max_depth": 8}),
                                         ("plastic", {"jitter": True, "spp": 3, "max_depth": 8})])
def test_differentiable_image_equals_renderer(variant, kw):
    """At the traced parameters the event sum is the renderer's pt frame (same seed, same frame)."""
    scene = trc.scenes.cornell_box(variant, width=16, height=16)
    cfg = _cfg(**kw)
    ref = trc.Renderer(scene, cfg).render_frame(2).color
    rec = trace_paths(scene, cfg, frame=2)
    img = rec.image()
    assert ref.abs().max() > 0
    torch.testing.assert_close(img, ref, rtol=1e-5, atol=1e-6)
    # Glossy / plastic materials are held fixed: only the untextured diffuse ones are parameters.
    assert rec.differentiable.tolist() == [True] * 8 if variant == "diffuse" else not all(rec.differentiable.tolist())


def _loss(img, target):
    return ((img.double() - target) ** 2).mean()


def test_autograd_matches_finite_differences_of_the_renderer():
    """d loss / d (reflectance, emission) by autograd vs central differences of real renders.

    Russian roulette is off, so a change of a diffuse reflectance or of the emitter's radiance leaves
    every sampling decision as it was (cosine sampling ignores rho; the single light's selection pdf
    ignores its radiance): the renderer's image is then exactly the recorded polynomial and both
    derivatives must agree to the finite-difference error.
    """
    scene = trc.scenes.cornell_box("diffuse", width=16, height=16)
    cfg = _cfg(russian_roulette=False)
    rec = trace_paths(scene, cfg)
    gen = torch.Generator().manual_seed(0)
    target = rec.image().double() * 0.6 + 0.05 * torch.rand(16, 16, 3, generator=gen, dtype=torch.float64)
    rho = rec.reflectance.clone().double().requires_grad_(True)
    le = rec.emission.clone().double().requires_grad_(True)
    loss = _loss(rec.image(rho, le), target)
    g_rho, g_le = torch.autograd.grad(loss, (rho, le))
    assert torch.isfinite(g_rho).all() and torch.isfinite(g_le).all()
    assert g_rho[:7].abs().min() > 0                      # every wall and box material matters
    assert g_le.abs().min() > 0

    def render_loss(r, e):
        s = with_parameters(scene, rec, r, e)
        return _loss(trc.Renderer(s, cfg).render_frame(0).color, target)

    light = scene.material_names.index("light.bsdf")       # reflectance 0: culled, no gradient (documented)
    for trial in range(3):
        v = torch.rand(rho.shape, generator=gen, dtype=torch.float64) * 2 - 1
        v[light] = 0
        h = 1e-2
        fd = (render_loss(rec.reflectance + h * v, rec.emission) - render_loss(rec.reflectance - h * v, rec.emission)) / (2 * h)
        ad = (g_rho * v).sum()
        assert float(fd) == pytest.approx(float(ad), rel=2e-3, abs=1e-7), trial
    v = torch.tensor([[1.0, -0.5, 0.25]], dtype=torch.float64)
    h = 0.05                                               # radiance ~ 10: a small relative step
    fd = (render_loss(rec.reflectance, rec.emission + h * v) - render_loss(rec.reflectance, rec.emission - h * v)) / (2 * h)
    assert float(fd) == pytest.approx(float((g_le * v).sum()), rel=2e-3, abs=1e-7)


def test_gradcheck_event_sum_float64():
    """torch.autograd.gradcheck of the recorded image (no in-place op or host round trip on the path)."""
    scene = trc.scenes.cornell_box("diffuse", width=8, height=8)
    rec = trace_paths(scene, _cfg(width=8, height=8, spp=2, max_depth=4))
    rho = rec.reflectance.double().requires_grad_(True)
    le = rec.emission.double().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda r, e: rec.image(r, e), (rho, le), eps=1e-6, atol=1e-6)


def test_scene_parameters_and_round_trip():
    scene = trc.scenes.cornell_box("diffuse", width=8, height=8)
    rho, diff, em, group = scene_parameters(scene)
    assert rho.shape == (8, 3) and diff.all() and em.shape == (1, 3)
    assert torch.allclose(em[0], torch.tensor([17.0, 12.0, 4.0]))
    assert (group >= 0).sum() == (scene.emission.amax(-1) > 0).sum()
    rec = trace_paths(scene, _cfg(width=8, height=8, spp=1))
    s2 = with_parameters(scene, rec, rho * 0.5, em * 2)
    rho2, _, em2, _ = scene_parameters(s2)
    assert torch.allclose(rho2, rho * 0.5) and torch.allclose(em2, em * 2)
    with pytest.raises(ValueError, match="reflectance"):
        rec.image(rho[:3], em)


def _merge_inputs(P=6, N=3, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=dtype)  # noqa: E731
    F = r(P, 3)
    jj = torch.randint(0, P, (P, N), generator=g)
    valid = torch.rand(P, N, generator=g) < 0.7
    return F, jj, r(P, N, 3), r(P, N, 3), r(P, 3) + 0.05, valid


def test_cv_merge_matches_the_integrators_update_round():
    """spatial_cv_merge == integrators.passes.spatial_update for the same pairs, ratios and differences."""
    from torch_restcv.cv import albedo_ratio
    from torch_restcv.integrators.passes import SpatialLinks, spatial_update

    F, jj, S_i, S_j, rho, valid = _merge_inputs(dtype=torch.float32)
    P, N = jj.shape
    k = 1.6
    out = spatial_cv_merge(F, F[jj], S_i, S_j, rho, rho[jj], valid, k, 2.0)
    pairs, D_sum = [], torch.zeros(P, 3)
    for n in range(N):
        gi = torch.nonzero(valid[:, n]).flatten()
        r = albedo_ratio(rho[gi], rho[jj[gi, n]])
        D_sum[gi] += S_i[gi, n] - r * S_j[gi, n]
        pairs.append((gi, jj[gi, n], r, torch.ones(gi.numel(), dtype=torch.bool), None))
    ref = spatial_update(F, SpatialLinks(pairs=pairs, D_sum=D_sum, n_valid=valid.float().sum(1)), k)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)


def test_cv_merge_gradcheck_k_and_clamp():
    F, jj, S_i, S_j, rho, valid = _merge_inputs()
    rho_j = rho[jj].clone()
    rho_j[0, 0] = torch.tensor([0.0, 0.3, 0.01], dtype=torch.float64)    # a zero albedo (r = 1) and a clamped ratio
    k = torch.tensor(1.6, dtype=torch.float64, requires_grad=True)
    clamp = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    F_i = F.clone().requires_grad_(True)
    fn = lambda k_, c_, f_: spatial_cv_merge(f_, F[jj], S_i, S_j, rho, rho_j, valid, k_, c_)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (k, clamp, F_i), eps=1e-6, atol=1e-7)
    out = fn(k, clamp, F_i)
    gk, gc = torch.autograd.grad(out.sum(), (k, clamp))
    assert torch.isfinite(gk) and gk != 0 and torch.isfinite(gc) and gc != 0   # some ratio is clamped


def test_cv_merge_rejects_bad_shapes():
    F, jj, S_i, S_j, rho, valid = _merge_inputs()
    with pytest.raises(ValueError, match="spatial_cv_merge"):
        spatial_cv_merge(F, F, S_i, S_j, rho, rho[jj], valid, 1.0)
