"""Environment emitters (torch_restcv/sampling/environment.py): Mitsuba 3's ``envmap`` lookup, the
importance sampler's density, the loader, and ``pt`` against a converged Mitsuba render of a tiny
scene lit by a procedural environment EXR (written by the test, nothing downloaded)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.errors import SceneError
from torch_restcv.io.exr import write_rgb_exr

from conftest import mitsuba_passes
from torch_restcv.sampling.environment import Environment, make_envmap
from torch_restcv.sampling.lights import luminance
from torch_restcv.scene import load_scene


def sky(H: int = 16, W: int = 32, sun=(0.35, 0.3), sun_size: float = 0.06, sun_power: float = 60.0) -> np.ndarray:
    """Procedural lat-long sky (H, W, 3): a blue gradient, a dark ground and a bright sun blob at (u, v)."""
    v = (np.arange(H) + 0.5)[:, None] / H
    u = (np.arange(W) + 0.5)[None, :] / W
    img = np.zeros((H, W, 3))
    img[...] = np.where(v[..., None] < 0.5, [0.3, 0.5, 1.0] * (1.2 - v[..., None]), [0.15, 0.1, 0.05])
    du = np.minimum(abs(u - sun[0]), 1 - abs(u - sun[0]))
    blob = np.exp(-((du / sun_size) ** 2 + ((v - sun[1]) / sun_size) ** 2))
    img += sun_power * blob[..., None] * np.array([1.0, 0.9, 0.7])
    return img.astype(np.float32)


def write_sky(path: Path, img: np.ndarray) -> Path:
    """A plain RGB EXR, as light probes are (``write_exr``'s named layers are not what Mitsuba reads)."""
    return write_rgb_exr(path, img)


def _rotation(axis, angle_deg) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a /= np.linalg.norm(a)
    t = math.radians(angle_deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K
    return m


def _dirs(n: int, seed: int) -> torch.Tensor:
    d = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return (d / d.norm(dim=1, keepdim=True)).to(torch.float32)


def _env(img=None, scale=1.0, to_world=None) -> Environment:
    return Environment("cpu", envmap=make_envmap(sky() if img is None else img, scale, to_world))


# ---- Lookup against Mitsuba -------------------------------------------------------------------------
def test_eval_matches_mitsuba(mi):
    rng = np.random.default_rng(0)
    img = (rng.random((7, 11, 3)) * 3).astype(np.float32)
    m = _rotation([0.3, 1.0, 0.2], 40.0)
    em = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(img), "scale": 1.7,
                       "to_world": mi.ScalarTransform4f(m)})
    d = _dirs(300, 1)
    ours = _env(img, 1.7, m).eval(d).numpy()
    ref = np.empty_like(ours)
    for i, di in enumerate(d.numpy().astype(np.float64)):
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(-di)
        ref[i] = np.array(em.eval(si))
    assert np.abs(ours - ref).max() < 1e-4 * max(1.0, np.abs(ref).max())
    # Not the identity lookup by accident: a different rotation changes the values
    assert np.abs(_env(img, 1.7).eval(d).numpy() - ref).max() > 0.1


def test_constant_environment_is_not_sampled():
    env = Environment.constant(torch.tensor([0.1, 0.2, 0.3]))
    d = _dirs(5, 2)
    assert torch.allclose(env.eval(d), torch.tensor([0.1, 0.2, 0.3]).expand(5, 3))
    assert not env.samplable and (env.pdf(d) == 0).all()


# ---- The importance sampler --------------------------------------------------------------------------
def test_pdf_integrates_to_one():
    env = _env(to_world=_rotation([1, 0.5, 0], 30))
    n = 400_000
    d = _dirs(n, 3)
    est = env.pdf(d).double() * 4 * math.pi      # E_uniform[p / (1 / 4 pi)] = integral of p = 1
    se = float(est.std()) / math.sqrt(n)
    assert abs(float(est.mean()) - 1.0) < 4.5 * se, (float(est.mean()), se)


@pytest.mark.parametrize("which", ["one", "hemisphere", "y2", "radiance"])
def test_samples_follow_pdf(which):
    """E_sample[g(d) / p(d)] = integral of g over the sphere for several g (sample/pdf consistency:
    a density off by a factor anywhere shows up as bias), with the returned pdf equal to pdf(d)."""
    env = _env(to_world=_rotation([0.2, 1, 0.1], 75))
    n = 200_000
    u = torch.rand(n, 3, generator=torch.Generator().manual_seed(4))
    d, Le, pdf = env.sample(u)
    assert torch.allclose(d.norm(dim=1), torch.ones(n), atol=1e-5)
    agree = torch.isclose(pdf, env.pdf(d), rtol=1e-4)
    assert agree.float().mean() > 0.999                  # cell boundaries aside
    assert torch.allclose(Le, env.eval(d))
    g = {"one": lambda x: torch.ones_like(x[:, 0]), "hemisphere": lambda x: (x[:, 0] > 0).float(),
         "y2": lambda x: x[:, 1] ** 2, "radiance": lambda x: luminance(env.eval(x))}[which]
    est = (g(d) / pdf).double()
    mean, se = float(est.mean()), float(est.std()) / math.sqrt(n)
    if which == "radiance":   # reference: uniform sphere sampling, with its own standard error
        du = _dirs(2_000_000, 5)
        ref_s = g(du).double() * 4 * math.pi
        exact, se = float(ref_s.mean()), math.hypot(se, float(ref_s.std()) / math.sqrt(du.shape[0]))
        # importance sampling of the luminance is nearly exact: far less spread than uniform sampling
        assert float(est.std()) < 0.2 * float(ref_s.std())
    else:
        exact = {"one": 4 * math.pi, "hemisphere": 2 * math.pi, "y2": 4 * math.pi / 3}[which]
    assert abs(mean - exact) < 4.5 * se, (mean, exact, se)


def test_sampler_concentrates_on_the_sun():
    env = _env()
    d, _, _ = env.sample(torch.rand(50_000, 3, generator=torch.Generator().manual_seed(6)))
    lum = luminance(env.eval(d))
    # more than half of the samples land where the sky is brighter than 5 (the sun blob)
    assert float((lum > 5).float().mean()) > 0.5


# ---- Loader --------------------------------------------------------------------------------------------
SPHERE = '''<shape type="sphere"><point name="center" x="0" y="0.5" z="0"/><float name="radius" value="0.5"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.3, 0.6, 0.3"/></bsdf></shape>'''
# A box is exact in both renderers (our spheres are tessellated: a bias of ~0.3 % under point lights)
BOX = '''<shape type="cube"><transform name="to_world"><scale value="0.3"/><rotate y="1" angle="30"/>
        <translate y="0.3"/></transform><bsdf type="diffuse"><rgb name="reflectance" value="0.3, 0.6, 0.3"/></bsdf></shape>'''


def _xml(tmp_path: Path, emitters: str, name: str = "scene.xml", obj: str = SPHERE) -> Path:
    p = tmp_path / name
    p.write_text(f'''<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective"><float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0, 1.2, 3.2" target="0, 0.2, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
            <rfilter type="box"/></film></sensor>
    <shape type="rectangle"><bsdf type="diffuse"><rgb name="reflectance" value="0.6, 0.5, 0.4"/></bsdf>
        <transform name="to_world"><scale value="2"/><rotate x="1" angle="-90"/></transform></shape>
    {obj}
    {emitters}
</scene>
''')
    return p


ENVMAP = '''<emitter type="envmap"><string name="filename" value="sky.exr"/><float name="scale" value="{scale}"/>
        <transform name="to_world"><rotate y="1" angle="{angle}"/></transform></emitter>'''


def test_loader_reads_envmap(tmp_path):
    write_sky(tmp_path / "sky.exr", sky())
    sc = load_scene(_xml(tmp_path, ENVMAP.format(scale=0.5, angle=30)))
    assert sc.envmap is not None and sc.env_radiance is None
    assert np.allclose(sc.envmap.data.numpy(), sky()) and sc.envmap.scale == 0.5
    assert sc.features().has_environment
    assert np.allclose(sc.envmap.to_world.numpy(), _rotation([0, 1, 0], 30), atol=1e-6)


def test_loader_envmap_from_dict_data():
    base = {"type": "scene", "floor": {"type": "rectangle"}}
    sc = trc.load_scene({**base, "sky": {"type": "envmap", "data": sky(), "scale": 2.0}})
    assert np.allclose(sc.envmap.data.numpy(), sky()) and sc.envmap.scale == 2.0
    for bad, msg in (({"data": np.ones((2, 4, 3))}, "at least"), ({"data": sky(), "scale": -1.0}, "scale"),
                     ({}, "exactly one"), ({"data": sky(), "to_world": np.diag([1.0, 2.0, 1.0, 1.0])}, "rotation"),
                     ({"data": sky(), "radiance": 1.0}, "unknown")):
        with pytest.raises(SceneError, match=msg):
            trc.load_scene({**base, "sky": {"type": "envmap", **bad}})


@pytest.mark.parametrize("bad", ["nan", "negative", "missing", "two"])
def test_loader_rejects_bad_envmaps(tmp_path, bad):
    img = sky()
    if bad == "nan":
        img[3, 4, 1] = np.nan
    if bad == "negative":
        img[2, 2, 0] = -1.0
    if bad != "missing":
        write_sky(tmp_path / "sky.exr", img)
    extra = '<emitter type="constant"><rgb name="radiance" value="1"/></emitter>' if bad == "two" else ""
    with pytest.raises(SceneError, match="sky.exr" if bad != "two" else "one environment"):
        load_scene(_xml(tmp_path, ENVMAP.format(scale=1, angle=0) + extra))


def test_rgbe_envmap_reads_like_mitsuba(mi, tmp_path):
    """A Radiance .hdr written by Mitsuba (run-length scanlines; and a narrow one, flat) reads as Mitsuba reads it."""
    from torch_restcv.io.rgbe import read_rgbe

    for W in (40, 6):
        img = sky(H=5, W=W)
        p = tmp_path / f"sky{W}.hdr"
        mi.Bitmap(img).write(str(p))
        ours, theirs = read_rgbe(p), np.array(mi.Bitmap(str(p)), dtype=np.float32)
        assert ours.shape == theirs.shape == img.shape
        assert np.allclose(ours, theirs, rtol=1e-6, atol=0), np.abs(ours - theirs).max()
        assert np.abs(ours - img).max() < 0.01 * img.max()       # 8-bit mantissas
    sc = load_scene(_xml(tmp_path, ENVMAP.format(scale=1, angle=0).replace("sky.exr", "sky40.hdr")))
    assert np.allclose(sc.envmap.data.numpy(), read_rgbe(tmp_path / "sky40.hdr"))
    (tmp_path / "bad.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 5 +X 40\n\x02\x02\x00")
    with pytest.raises(SceneError, match="bad.hdr"):
        load_scene(_xml(tmp_path, ENVMAP.format(scale=1, angle=0).replace("sky.exr", "bad.hdr")))


# ---- pt against Mitsuba ------------------------------------------------------------------------------------
def _block_z_test(ours, ref, ref_var, label: str, block: int = 4):
    m = ours.color.numpy().astype(np.float64)
    var = ours.variance.numpy().astype(np.float64) + ref_var
    diff = m - ref
    assert np.isfinite(m).all() and ref.mean() > 0.01
    z_all = diff.sum() / math.sqrt(var.sum())
    H, W, C = diff.shape
    d = diff.reshape(H // block, block, W // block, block, C).sum((1, 3))
    v = var.reshape(H // block, block, W // block, block, C).sum((1, 3))
    ok = v > 0                                   # blocks that see only the black background
    assert np.all(np.abs(d[~ok]) < 1e-6) and ok.mean() > 0.5
    z = d[ok] / np.sqrt(v[ok])
    print(f"\n[{label}] image z {z_all:+.2f}, worst {block}x{block} block |z| {np.abs(z).max():.2f}, "
          f"block mean z^2 {np.mean(z ** 2):.2f} over {z.size} block-channels")
    # 48 block-channels: Bonferroni 4.5 sigma; a wrong mapping (rotated sky, missed sun) moves the
    # sunlit floor and the sphere's shading by many sigma
    assert abs(z_all) < 4.5, f"image total differs by {z_all:.2f} standard errors"
    assert np.abs(z).max() < 4.5, f"worst block differs by {np.abs(z).max():.2f} standard errors"
    assert float(np.mean(z ** 2)) < 1.0 + 5.0 * math.sqrt(2.0 / z.size) + 0.25


@pytest.mark.slow
def test_pt_envmap_matches_mitsuba(mi, tmp_path):
    write_sky(tmp_path / "sky.exr", sky())
    path = _xml(tmp_path, ENVMAP.format(scale=0.8, angle=35))
    ref, ref_var = mitsuba_passes(mi, path, passes=16, spp=64)
    scene = load_scene(path)
    cfg = trc.RenderConfig(method="pt", width=16, height=16, max_depth=3, jitter=True, seed=11, aovs=[])
    ours = trc.render_reference(scene, cfg, spp=512, passes=32)
    _block_z_test(ours, ref, ref_var, "envmap pt vs Mitsuba")


# ---- Reuse methods stay unbiased under an envmap (ReSTIR DI resamples environment directions; ReSTIR PT's
# longer paths sample it in NEE and resample their environment ends: tests/test_env_paths.py) ----
@pytest.mark.slow
def test_restir_pt_envmap_unbiased(tmp_path):
    from test_restir_pt import settings

    from torch_restcv.integrators import FrameInputs
    from torch_restcv.integrators.restir_pt import ReSTIRPT
    from torch_restcv.numerics import GuardStats
    from torch_restcv.sampling import Sampler
    from torch_restcv.scene.camera import generate_rays

    write_sky(tmp_path / "sky.exr", sky())
    scene = load_scene(_xml(tmp_path, ENVMAP.format(scale=0.8, angle=35)))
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
    a bright sun made too heavy-tailed for 24 frames; bright suns: tests/test_env_reuse.py for ReSTIR
    DI, tests/test_env_paths.py for ReSTIR PT's environment ends)."""
    write_sky(tmp_path / "sky.exr", sky(sun_power=3.0, sun_size=0.15))
    area = ('<shape type="rectangle"><emitter type="area"><rgb name="radiance" value="4"/></emitter><transform '
            'name="to_world"><scale value="0.3"/><rotate x="1" angle="90"/><translate y="1.8"/></transform></shape>')
    scene = load_scene(_xml(tmp_path, ENVMAP.format(scale=0.5, angle=35) + area))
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
