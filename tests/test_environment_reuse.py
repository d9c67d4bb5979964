"""The reuse methods under an environment map (ReSTIR DI resamples environment directions, ReSTIR PT's
longer paths sample it in NEE and resample their environment ends): ``restir_pt``'s reuse passes, and
sequences of ``restir_di`` / ``restcv_di`` / ``restir_pt`` with temporal + spatial reuse, against
converged ``pt`` on the floor-and-sphere scene of torch_restcv.testing.scenes lit by a procedural sky
(4 x 4 block sums, standard errors from the spread of independent frames / sequences). The bright-sun
cases: tests/test_environment_di.py (ReSTIR DI's environment candidates) and
tests/test_environment_paths.py (ReSTIR PT's environment-ended paths); the lookup, the sampler and
``pt`` against Mitsuba: tests/test_environment.py."""
from __future__ import annotations

import pytest
import torch

import torch_restcv as trc
from torch_restcv.scene import load_scene
from torch_restcv.testing.scenes import ENVMAP, scene_xml, sky, write_sky


# ---- Reuse methods stay unbiased under an envmap (ReSTIR DI resamples environment directions; ReSTIR PT's
# longer paths sample it in NEE and resample their environment ends: tests/test_environment_paths.py) ----
@pytest.mark.slow
def test_restir_pt_envmap_unbiased(tmp_path):
    from torch_restcv.testing.restir_pt_runs import settings
    from torch_restcv.integrators import FrameInputs
    from torch_restcv.integrators.restir_pt import ReSTIRPT
    from torch_restcv.numerics import GuardStats
    from torch_restcv.sampling import Sampler
    from torch_restcv.scene.camera import generate_rays

    write_sky(tmp_path / "sky.exr", sky())
    scene = load_scene(scene_xml(tmp_path, ENVMAP.format(scale=0.8, angle=35)))
    n, depth, W = 48, 4, 16
    cfg = trc.RenderConfig(method="pt", width=W, height=W, max_depth=depth, jitter=False, seed=3, aovs=[])
    ref = trc.render_reference(scene, cfg, spp=1024, passes=32)
    r = trc.Renderer(scene, cfg)
    pix = torch.arange(W * W)
    o, d = generate_rays(scene.camera, torch.stack([(pix % W).float() + 0.5, (pix // W).float() + 0.5], -1), W, W)
    hit = r.ctx.intersector.intersect(o, d)
    pt = ReSTIRPT(r.ctx, settings(candidates=2, spatial=True), depth)

    def frame(i):
        inputs = FrameInputs(hit=hit, o=o, d=d, camera=scene.camera, prev_camera=None, prev_ctx=None,
                             sampler=Sampler(21, i), guards=GuardStats(), width=W, height=W)
        return pt.render(inputs, None).color

    frames = torch.stack([frame(i) for i in range(n)]).double()
    b = 4
    x = frames.view(n, W // b, b, W // b, b, 3).sum((2, 4)).reshape(n, -1)
    rb = ref.color.double().view(W // b, b, W // b, b, 3).sum((1, 3)).reshape(-1)
    rv = ref.variance.double().view(W // b, b, W // b, b, 3).sum((1, 3)).reshape(-1)
    diff, var = x.mean(0) - rb, x.var(0) / n + rv
    # blocks that see only the sky are exact in both (their spread is float rounding): compared as such
    exact = var <= (1e-5 * rb.abs() + 1e-7) ** 2
    assert bool((diff.abs() <= 1e-4 * rb.abs() + 1e-6)[exact].all())
    zb = diff[~exact] / torch.sqrt(var[~exact])
    tot = x.sum(1)
    z_all = float((tot.mean() - rb.sum()) / torch.sqrt(tot.var() / n + rv.sum()))
    print(f"\n[restir_pt envmap] z_all {z_all:+.2f}, worst block |z| {float(zb.abs().max()):.2f}")
    assert float(frames.mean()) > 0.01
    assert abs(z_all) < 4.0 and float(zb.abs().max()) < 4.5


@pytest.mark.slow
@pytest.mark.parametrize("method, depth", [("restir_di", 2), ("restcv_di", 2), ("restir_pt", 3)])
def test_reuse_methods_envmap_unbiased(tmp_path, method, depth):
    """Sequences with temporal + spatial reuse under an envmap and an area light: the mean of independent
    last frames matches pt (4 x 4 block sums, standard errors from the sequences' spread). A dim sun
    (written when ReSTIR PT's paths of length >= 3 reached the sky by BSDF sampling only, whose estimates
    a bright sun made too heavy-tailed for 24 frames; bright suns: tests/test_environment_di.py for ReSTIR
    DI, tests/test_environment_paths.py for ReSTIR PT's environment ends)."""
    write_sky(tmp_path / "sky.exr", sky(sun_power=3.0, sun_size=0.15))
    area = ('<shape type="rectangle"><emitter type="area"><rgb name="radiance" value="4"/></emitter><transform '
            'name="to_world"><scale value="0.3"/><rotate x="1" angle="90"/><translate y="1.8"/></transform></shape>')
    scene = load_scene(scene_xml(tmp_path, ENVMAP.format(scale=0.5, angle=35) + area))
    W, nseq, frames = 16, 24, 3
    ref = trc.render_reference(scene, trc.RenderConfig(method="pt", width=W, height=W, max_depth=depth, seed=9,
                                                       aovs=[]), spp=1024, passes=32)
    out = []
    for s in range(nseq):
        r = trc.Renderer(scene, trc.RenderConfig(method=method, width=W, height=W, max_depth=depth, seed=100 + s,
                                                 aovs=[], threads=1))
        for _ in range(frames):
            fr = r.render_frame()
        out.append(fr.color.double())
    x = torch.stack(out)
    b = 4
    bl = x.view(nseq, W // b, b, W // b, b, 3).sum((2, 4)).reshape(nseq, -1)
    rb = ref.color.double().view(W // b, b, W // b, b, 3).sum((1, 3)).reshape(-1)
    rv = ref.variance.double().view(W // b, b, W // b, b, 3).sum((1, 3)).reshape(-1)
    diff, var = bl.mean(0) - rb, bl.var(0) / nseq + rv
    # blocks that see only the sky are exact in both (their spread is float rounding): compared as such
    exact = var <= (1e-5 * rb.abs() + 1e-7) ** 2
    assert bool((diff.abs() <= 1e-4 * rb.abs() + 1e-6)[exact].all())
    zb = diff[~exact] / torch.sqrt(var[~exact])
    tot = bl.sum(1)
    z_all = float((tot.mean() - rb.sum()) / torch.sqrt(tot.var() / nseq + rv.sum()))
    print(f"\n[{method} envmap] z_all {z_all:+.2f}, worst block |z| {float(zb.abs().max()):.2f}")
    assert abs(z_all) < 4.0 and float(zb.abs().max()) < 4.5
