"""Participating media in ``pt`` against Mitsuba 3's ``volpath`` (scalar_rgb), and the media building blocks.

* Deterministic parts compared exactly: the ``.vol`` reader against ``mi.VolumeGrid``, grid lookups
  against ``gridvolume.eval``, phase-function sampling / evaluation against Mitsuba's ``hg`` and
  ``isotropic`` for the same uniforms.
* Estimators: ratio tracking's mean against exp(-integral of sigma_t) on a known grid, delta
  tracking's exit weight likewise, phase pdfs integrating to 1 and sampling distributed as the pdf.
* Renders: independent passes of ours and of Mitsuba's volpath on small scenes built here (a
  homogeneous sphere behind a null or a dielectric boundary, thick / thin, isotropic / hg, max_depth
  2 and 3, a point light, the camera inside a medium, a grid medium from a .vol file written here),
  compared per 4 x 4 block and in total by z-scores from both sides' standard errors, Holm-Bonferroni
  over the blocks and channels of each image. The hg case also shows that a flipped sign convention
  is rejected by the same bound.
* Scenes without media run none of it; the reuse methods refuse media with a ConfigError.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.errors import ConfigError, SceneError
from torch_restcv.media import GridVolume, Medium, ConstVolume, free_flight, read_vol, transmittance, write_vol
from torch_restcv.media.phase import phase_pdf, sample_phase
from torch_restcv.testing.checkout import REPO
from torch_restcv.testing.mitsuba_ref import mitsuba_passes
from torch_restcv.testing.stats import holm_reject, p_values, z_scores_of_means

ALPHA = 0.01
PASSES = 16
RES = 16
BLOCK = 4


# ---- scenes ---------------------------------------------------------------------------------------
def homogeneous(sigma_t: float = 3.0, albedo: str = "0.8,0.6,0.4", phase: str = "", mid: str = "med") -> str:
    return (f'<medium type="homogeneous" id="{mid}"><rgb name="albedo" value="{albedo}"/>'
            f'<float name="sigma_t" value="{sigma_t}"/>{phase}</medium>')


def hg(g: float) -> str:
    return f'<phase type="hg"><float name="g" value="{g}"/></phase>'


def volpath_scene(medium: str, boundary: str = '<bsdf type="null"/>', max_depth: int = -1, extra: str = "",
                  sensor_medium: str = "", sphere_extra: str = "") -> str:
    """A medium in a unit sphere over a diffuse floor, lit by a small area light (and ``extra``)."""
    return f'''<scene version="3.0.0">
<integrator type="volpath"><integer name="max_depth" value="{max_depth}"/></integrator>
{medium}
<shape type="sphere">{boundary}<ref id="med" name="interior"/>{sphere_extra}</shape>
<shape type="rectangle"><transform name="to_world"><scale value="4"/><translate z="-1.5"/></transform>
  <bsdf type="diffuse"><rgb name="reflectance" value="0.6,0.5,0.4"/></bsdf></shape>
<shape type="rectangle">
  <transform name="to_world"><scale value="0.7"/><rotate x="1" angle="180"/><translate x="0.5" y="0.3" z="3"/></transform>
  <emitter type="area"><rgb name="radiance" value="12,10,8"/></emitter></shape>
{extra}
<sensor type="perspective"><float name="fov" value="45"/>
  <transform name="to_world"><lookat origin="0,-4,2.5" target="0,0,-0.3" up="0,0,1"/></transform>{sensor_medium}
  <film type="hdrfilm"><integer name="width" value="{RES}"/><integer name="height" value="{RES}"/>
    <rfilter type="box"/></film>
  <sampler type="independent"/></sensor></scene>'''


def _grid_density() -> np.ndarray:
    """(8, 8, 8) density: a smooth blob plus a random part (fixed seed)."""
    rng = np.random.default_rng(2)
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, 8)] * 3, indexing="ij")
    return (3.0 * np.exp(-2 * (x ** 2 + (y - 0.3) ** 2 + z ** 2)) + 0.5 * rng.random((8, 8, 8))).astype(np.float32)


def grid_medium(path: Path) -> str:
    return ('<medium type="heterogeneous" id="med"><rgb name="albedo" value="0.8,0.7,0.6"/><float name="scale" value="1.5"/>'
            f'<volume type="gridvolume" name="sigma_t"><string name="filename" value="{path}"/>'
            '<transform name="to_world"><scale value="2"/><translate value="-1,-1,-1"/></transform></volume>'
            f'{hg(0.3)}</medium>')


def _write(tmp_path: Path, xml: str, name: str = "scene.xml") -> Path:
    p = tmp_path / name
    p.write_text(xml)
    return p


def _ours(path: Path, spp: int, seed: int = 3):
    ref = trc.render_reference(trc.load_scene(str(path)), trc.RenderConfig(jitter=True, aovs=[], seed=seed),
                               spp=spp, passes=PASSES)
    return ref.color.numpy().astype(np.float64), ref.variance.numpy().astype(np.float64)


def _rejected(ours, theirs) -> np.ndarray:
    z = z_scores_of_means(ours[0], ours[1], theirs[0], theirs[1], BLOCK)
    return holm_reject(p_values(z, PASSES - 1), ALPHA)


CASES = {
    # name: (medium, boundary, max_depth, extra, spp ours, spp Mitsuba)
    "thick": (homogeneous(3.0), '<bsdf type="null"/>', -1, "", 128, 128),
    "thin": (homogeneous(0.3), '<bsdf type="null"/>', -1, "", 128, 128),
    "hg": (homogeneous(1.5, phase=hg(0.7)), '<bsdf type="null"/>', -1, "", 256, 256),
    "max_depth_2": (homogeneous(1.5), '<bsdf type="null"/>', 2, "", 128, 128),
    "max_depth_3": (homogeneous(1.5, phase=hg(0.7)), '<bsdf type="null"/>', 3, "", 128, 128),
    "rgb_extinction": ('<medium type="homogeneous" id="med"><rgb name="albedo" value="0.9"/><volume type="constvolume" '
                       'name="sigma_t"><rgb name="value" value="0.5,1,2"/></volume></medium>',
                       '<bsdf type="null"/>', -1, "", 128, 128),
    "dielectric": (homogeneous(1.5), '<bsdf type="dielectric"/>', -1, "", 256, 256),
    "point_light": (homogeneous(1.0, phase=hg(0.7)), '<bsdf type="null"/>', -1,
                    '<emitter type="point"><point name="position" x="-1" y="-1" z="2"/><rgb name="intensity" value="5"/>'
                    '</emitter>', 128, 128),
}


@pytest.mark.parametrize("name", list(CASES))
def test_volpath_matches_mitsuba(mi, tmp_path, name):
    medium, boundary, md, extra, spp, spp_mi = CASES[name]
    path = _write(tmp_path, volpath_scene(medium, boundary, md, extra))
    ours = _ours(path, spp)
    theirs = mitsuba_passes(mi, path, PASSES, spp_mi)
    assert np.isfinite(ours[0]).all() and ours[0].sum() > 0
    assert not _rejected(ours, theirs).any(), name
    if name == "hg":   # the bound rejects Mitsuba's hg with the opposite sign of g (backward scattering)
        flipped = _write(tmp_path, volpath_scene(homogeneous(1.5, phase=hg(-0.7)), boundary, md, extra), "flipped.xml")
        assert _rejected(_ours(flipped, spp), theirs).any()


def test_camera_inside_a_medium_matches_mitsuba(mi, tmp_path):
    air = homogeneous(0.15, albedo="0.8", mid="air")
    xml = volpath_scene(air + homogeneous(1.5), sensor_medium='<ref id="air"/>',
                        sphere_extra='<ref id="air" name="exterior"/>')
    path = _write(tmp_path, xml)
    scene = trc.load_scene(str(path))
    assert scene.media.camera == scene.media.names.index("air")
    ours, theirs = _ours(path, 128), mitsuba_passes(mi, path, PASSES, 128)
    assert not _rejected(ours, theirs).any()


def test_grid_medium_matches_mitsuba(mi, tmp_path):
    vol = write_vol(tmp_path / "density.vol", _grid_density())
    path = _write(tmp_path, volpath_scene(grid_medium(vol)))
    ours, theirs = _ours(path, 128), mitsuba_passes(mi, path, PASSES, 128)
    assert not _rejected(ours, theirs).any()


# ---- volumes --------------------------------------------------------------------------------------
@pytest.mark.parametrize("channels", [1, 3])
def test_vol_reader_matches_mitsuba(mi, tmp_path, channels):
    rng = np.random.default_rng(channels)
    data = (rng.random((4, 5, 6, channels)) * 2).astype(np.float32)
    path = write_vol(tmp_path / "g.vol", data, bbox=((-1, -2, -3), (1, 2, 3)))
    grid, ref = read_vol(path), mi.VolumeGrid(str(path))
    np.testing.assert_array_equal(grid.data, np.array(ref).reshape(grid.data.shape))
    assert grid.resolution == tuple(ref.size())
    np.testing.assert_allclose(grid.bbox.reshape(-1), [-1, -2, -3, 1, 2, 3])
    assert grid.data.max() == pytest.approx(ref.max())


@pytest.mark.parametrize("filter_type", ["trilinear", "nearest"])
def test_grid_lookup_matches_mitsuba(mi, tmp_path, filter_type):
    rng = np.random.default_rng(4)
    data = (rng.random((4, 5, 6, 3)) * 2).astype(np.float32)
    path = write_vol(tmp_path / "g.vol", data)
    to_world = mi.ScalarTransform4f().translate([-1, -0.5, -1]) @ mi.ScalarTransform4f().scale([2, 1.5, 2])
    ref = mi.load_dict({"type": "gridvolume", "filename": str(path), "filter_type": filter_type, "to_world": to_world})
    ours = GridVolume(data, np.array(to_world.matrix), filter_type)
    pts = rng.uniform(-1.3, 1.3, size=(200, 3))    # outside the box too: clamped as Mitsuba's
    want = []
    for q in pts:
        it = mi.Interaction3f()
        it.p = mi.Point3f(*q)
        want.append(np.array(ref.eval(it)))
    np.testing.assert_allclose(ours.eval(torch.tensor(pts, dtype=torch.float32)).numpy(), np.array(want), atol=2e-6)


def test_bad_vol_files_are_scene_errors(tmp_path):
    good = write_vol(tmp_path / "ok.vol", np.ones((2, 2, 2), np.float32)).read_bytes()
    cases = {"magic": b"XYZ" + good[3:], "version": good[:3] + bytes([2]) + good[4:], "truncated": good[:-4],
             "header": good[:20]}
    for what, raw in cases.items():
        p = tmp_path / f"{what}.vol"
        p.write_bytes(raw)
        with pytest.raises(SceneError, match=rf"{what}\.vol"):
            read_vol(p)
    xml = volpath_scene(grid_medium(tmp_path / "truncated.vol"))
    with pytest.raises(SceneError, match=r"scene\.xml: line \d+: <volume type=\"gridvolume\" name=\"sigma_t\">.*truncated"):
        trc.load_scene(str(_write(tmp_path, xml)))


# ---- phase functions ----------------------------------------------------------------------------------
@pytest.mark.parametrize("g", [0.7, -0.4, 0.0])
def test_phase_matches_mitsuba(mi, g):
    ph = mi.load_dict({"type": "hg", "g": g} if g else {"type": "isotropic"})
    ctx = mi.PhaseFunctionContext(None)
    rng = np.random.default_rng(5)
    wi = rng.normal(size=(64, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    u = rng.random((64, 2))
    gt = torch.full((64,), g)
    wo, pdf = sample_phase(torch.tensor(wi, dtype=torch.float32), gt, torch.full((64,), g == 0),
                           torch.tensor(u, dtype=torch.float32))
    val = phase_pdf(torch.tensor(wi, dtype=torch.float32), wo, gt)
    for k in range(64):
        mei = mi.MediumInteraction3f()
        mei.wi = mi.Vector3f(*wi[k])
        mei.sh_frame = mi.Frame3f(mei.wi)
        wo_m, _, pdf_m = ph.sample(ctx, mei, 0.5, mi.Point2f(*u[k]))
        np.testing.assert_allclose(wo.numpy()[k], np.array(wo_m), atol=1e-5)
        assert pdf.numpy()[k] == pytest.approx(pdf_m, rel=1e-5)
        assert val.numpy()[k] == pytest.approx(ph.eval_pdf(ctx, mei, wo_m)[1], rel=1e-5)


def test_hg_sign_convention_and_normalisation():
    # Mitsuba's wi points back along the ray: g > 0 scatters forward, i.e. wo . (-wi) > 0 on average (= g).
    n = 200_000
    gen = torch.Generator().manual_seed(0)
    wi = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1)
    for g in (0.7, -0.4):
        wo, pdf = sample_phase(wi, torch.full((n,), g), torch.zeros(n, dtype=torch.bool), torch.rand(n, 2, generator=gen))
        mean_cos = float((wo * -wi).sum(-1).mean())
        assert abs(mean_cos - g) < 5 * (1.0 / n) ** 0.5, (g, mean_cos)
        # sampling follows the pdf: E[1 / pdf] over the sphere = 4 pi
        assert float((1.0 / pdf).mean()) == pytest.approx(4 * np.pi, rel=0.02)
        # the pdf integrates to 1 (midpoint rule in cos theta; the density depends on cos only)
        c = torch.linspace(-1, 1, 20001, dtype=torch.float64)
        c = (c[1:] + c[:-1]) / 2
        dens = phase_pdf(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(c.shape[0], 3),
                         torch.stack([torch.sqrt(1 - c * c), torch.zeros_like(c), c], -1), torch.full_like(c, g))
        assert float(2 * np.pi * dens.sum() * (2.0 / c.shape[0])) == pytest.approx(1.0, abs=1e-6)
        # the histogram of cos(wo, wi) matches the pdf (8 bins, chi-square-sized bound)
        cos = (wo * wi).sum(-1).double()
        edges = torch.linspace(-1, 1, 9, dtype=torch.float64)
        counts = torch.histc(cos, bins=8, min=-1, max=1)
        mids = [torch.linspace(float(edges[i]), float(edges[i + 1]), 2001, dtype=torch.float64) for i in range(8)]
        probs = torch.stack([2 * np.pi * torch.trapz(
            phase_pdf(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(m.shape[0], 3),
                      torch.stack([torch.sqrt((1 - m * m).clamp_min(0)), torch.zeros_like(m), m], -1),
                      torch.full_like(m, g)), m) for m in mids])
        chi2 = float(((counts - n * probs) ** 2 / (n * probs)).sum())
        assert chi2 < 30.0, (g, chi2)   # 7 dof: p ~ 1e-4


# ---- estimators ---------------------------------------------------------------------------------------
def _ramp_medium(kind: str = "heterogeneous") -> Medium:
    """sigma_t = scale * (1 + 3 x) on the unit cube (a trilinear grid represents it exactly inside the cell
    centres' range), albedo 0.5."""
    x = (np.arange(16) + 0.5) / 16
    data = np.broadcast_to((1.0 + 3.0 * x)[None, None, :], (4, 4, 16)).astype(np.float32)
    return Medium("ramp", kind, GridVolume(data.copy()), ConstVolume([0.5, 0.5, 0.5]), scale=2.0)


def test_ratio_tracking_and_free_flight_are_unbiased():
    med = _ramp_medium()
    n = 200_000
    # rays along +x through the middle of the cube: x in [x0, x1] well inside the cell-centre range
    x0, x1 = 0.1, 0.9
    o = torch.tensor([[x0, 0.5, 0.5]]).expand(n, 3).contiguous()
    d = torch.tensor([[1.0, 0.0, 0.0]]).expand(n, 3).contiguous()
    tmax = torch.full((n,), x1 - x0)
    # exact: integral of 2 (1 + 3 x) dx = 2 [(x1 - x0) + 1.5 (x1^2 - x0^2)]
    tau = 2.0 * ((x1 - x0) + 1.5 * (x1 ** 2 - x0 ** 2))
    exact = np.exp(-tau)
    keys = torch.arange(n, dtype=torch.int64) * 7919
    tr = transmittance(med, o, d, tmax, keys)[:, 0].double()
    se = float(tr.std()) / n ** 0.5
    assert abs(float(tr.mean()) - exact) < 4.5 * se, (float(tr.mean()), exact, se)
    assert abs(float(tr.mean()) - np.exp(-1.1 * tau)) > 4.5 * se    # a 10 % wrong optical depth is rejected
    sc, t, w = free_flight(med, o, d, tmax, torch.rand(n, 2), keys + 1, torch.ones(n, 3))
    exit_w = torch.where(sc, torch.zeros_like(w[:, 0]), w[:, 0]).double()
    assert abs(float(exit_w.mean()) - exact) < 4.5 * float(exit_w.std()) / n ** 0.5
    # a real collision carries the albedo (grey medium: delta tracking's weight sigma_s / sigma_t)
    np.testing.assert_allclose(w[sc].numpy(), 0.5, rtol=1e-5)
    # homogeneous media: the transmittance is exact, the free-flight exit probability is exp(-sigma_t L)
    hom = Medium("h", "homogeneous", ConstVolume([2.0, 2.0, 2.0]), ConstVolume([0.5, 0.5, 0.5]))
    np.testing.assert_allclose(transmittance(hom, o[:4], d[:4], tmax[:4], keys[:4]).numpy(), np.exp(-2.0 * 0.8), rtol=1e-6)
    sc, _, w = free_flight(hom, o, d, tmax, torch.rand(n, 2), keys, torch.ones(n, 3))
    p_exit = float((~sc).double().mean())
    assert abs(p_exit - np.exp(-1.6)) < 4.5 * (np.exp(-1.6) * (1 - np.exp(-1.6)) / n) ** 0.5


# ---- loader ---------------------------------------------------------------------------------------------
def test_loader_reads_media_and_volpath(tmp_path):
    xml = volpath_scene(homogeneous(2.0, phase=hg(0.4)), max_depth=5).replace(
        '<integer name="max_depth" value="5"/>',
        '<integer name="max_depth" value="5"/><integer name="rr_depth" value="3"/><boolean name="hide_emitters" value="true"/>')
    s = trc.load_scene(str(_write(tmp_path, xml)))
    m = s.media
    assert s.max_depth == 5 and m.rr_depth == 3 and m.hide_emitters
    (med,) = m.media
    assert (med.kind, med.phase, med.g, med.sample_emitters) == ("homogeneous", "hg", pytest.approx(0.4), True)
    np.testing.assert_allclose(med.albedo.value.numpy(), [0.8, 0.6, 0.4])
    assert m.interior.tolist() == [0, -1, -1] and m.exterior.tolist() == [-1, -1, -1]
    assert m.transition.tolist() == [True, False, False] and m.camera == -1
    # defaults as Mitsuba: albedo 0.75, sigma_t 1, isotropic phase
    s = trc.load_scene({"type": "scene", "s": {"type": "sphere", "bsdf": {"type": "null"},
                                               "interior": {"type": "homogeneous"}}})
    med = s.media.media[0]
    assert med.phase == "isotropic" and float(med.albedo.value[0]) == 0.75 and med.majorant == 1.0


@pytest.mark.parametrize("body, match", [
    ('<medium type="homogeneous" name="interior"><float name="density" value="1"/></medium>', r"'density'"),
    ('<medium type="homogeneous" name="interior"><phase type="rayleigh"/></medium>', r"rayleigh.*not supported"),
    ('<medium type="homogeneous" name="interior"><phase type="hg"><float name="g" value="1"/></phase></medium>',
     r"'g' must lie in"),
    ('<medium type="homogeneous" name="inside"/>', r"'interior' or 'exterior'"),
    ('<medium type="homogeneous" name="interior"><volume type="gridvolume" name="sigma_t">'
     '<string name="filename" value="nowhere.vol"/></volume></medium>', r"must be constant"),
    ('<medium type="heterogeneous" name="interior"><volume type="gridvolume" name="sigma_t">'
     '<string name="filename" value="nowhere.vol"/></volume></medium>', r"filename.*does not exist"),
    ('<medium type="heterogeneous" name="interior"><volume type="gridvolume" name="sigma_t">'
     '<string name="filename" value="ok.vol"/><string name="wrap_mode" value="repeat"/></volume></medium>',
     r"wrap_mode 'repeat'"),
])
def test_media_errors_name_file_and_field(tmp_path, monkeypatch, body, match):
    monkeypatch.chdir(tmp_path)
    write_vol(tmp_path / "ok.vol", np.ones((2, 2, 2), np.float32))
    path = _write(tmp_path, f'<scene version="3.0.0"><shape type="sphere"><bsdf type="null"/>{body}</shape></scene>')
    with pytest.raises(SceneError, match=r"scene\.xml: line \d+: .*" + match):
        trc.load_scene(str(path))


# ---- what scenes without media and the other methods do -------------------------------------------
def test_reuse_methods_refuse_media(tmp_path):
    s = trc.load_scene(str(_write(tmp_path, volpath_scene(homogeneous(1.0)))))
    for method in trc.config.METHODS:
        if method == "pt":
            continue
        with pytest.raises(ConfigError, match=rf"method: {method} does not render participating media.*'med'"):
            trc.Renderer(s, trc.RenderConfig(method=method, width=8, height=8))


def test_scenes_without_media_run_none_of_it():
    # A scene without media gets main's path tracer (bit-identical frames: same object, same code)
    # and never imports the media modules.
    code = (
        "import sys, torch, torch_restcv as trc\n"
        "from torch_restcv.integrators.path import PathTracer\n"
        "s = trc.scenes.cornell_box(width=8, height=8)\n"
        "r = trc.Renderer(s, trc.RenderConfig(spp=2, seed=5, aovs=[]))\n"
        "f = r.render_frame()\n"
        "assert s.media is None and r.ctx.media is None and type(r.integrator.tracer) is PathTracer\n"
        "bad = [m for m in sys.modules if m.startswith(('torch_restcv.media', 'torch_restcv.integrators.volpath'))]\n"
        "assert not bad, bad\n"
        "print(float(f.color.sum()))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    # the same seeded frame from the engine directly equals the renderer's
    s = trc.scenes.cornell_box(width=8, height=8)
    r = trc.Renderer(s, trc.RenderConfig(spp=2, seed=5, aovs=[]))
    assert float(r.render_frame().color.sum()) == float(out.stdout.strip())


def test_info_lists_media(tmp_path):
    f = trc.load_scene(str(_write(tmp_path, volpath_scene(homogeneous(1.0))))).features()
    assert f.media == ("med",) and "participating media" in f.switched_on() and f.as_dict()["media"] == ["med"]
    assert trc.scenes.cornell_box(width=8, height=8).features().media == ()


def test_hide_emitters_matches_mitsuba(mi, tmp_path):
    # an emitter seen directly behind the medium: hidden (and passed through) on the camera's first stretch
    wall = ('<shape type="rectangle"><transform name="to_world"><scale value="1.5"/><rotate x="1" angle="90"/>'
            '<translate y="2" z="0"/></transform><emitter type="area"><rgb name="radiance" value="2,3,4"/></emitter></shape>')
    xml = volpath_scene(homogeneous(1.5), extra=wall).replace(
        '<integer name="max_depth" value="-1"/>', '<integer name="max_depth" value="-1"/><boolean name="hide_emitters" value="true"/>')
    path = _write(tmp_path, xml)
    assert trc.load_scene(str(path)).media.hide_emitters
    ours, theirs = _ours(path, 128), mitsuba_passes(mi, path, PASSES, 128)
    assert not _rejected(ours, theirs).any()
