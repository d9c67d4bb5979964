"""Scene constructs that Mitsuba 3 accepts and that public scenes use: the wrapper BSDFs' children told
apart by role (mask's ``opacity`` and blendbsdf's ``weight`` as rgb / float / texture / reference,
twosided in twosided), spot lights with a projected ``texture``, colour and grey PFM images, and films
of Mitsuba add-ons. Mitsuba 3 (scalar_rgb) is the oracle: the same XML is loaded by both and the
deterministic quantities (BSDF eval / pdf, emitter values, texels) are compared to float tolerance."""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from torch_restcv.errors import SceneError
from torch_restcv.scene import load_scene
from torch_restcv.testing.mitsuba_ref import mitsuba_bsdf_eval_pdf, our_bsdf_eval_pdf, random_direction_pairs

LUMINANCE = np.array([0.212671, 0.715160, 0.072169])
SENSOR = ('<sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/>'
          '<integer name="height" value="8"/></film></sensor>')


def _scene(tmp_path: Path, body: str, top: str = "", name: str = "scene.xml") -> Path:
    """A file with one rectangle wearing the BSDF ``body`` (and top-level objects ``top``)."""
    p = tmp_path / name
    p.write_text(f'<scene version="3.0.0">{top}<shape type="rectangle">{body}</shape>{SENSOR}</scene>')
    return p


def _write_png(tmp_path: Path) -> str:
    from PIL import Image

    rng = np.random.default_rng(3)
    path = tmp_path / "tex.png"
    Image.fromarray((rng.random((5, 7, 3)) * 255).astype(np.uint8)).save(path)
    return str(path)


# ---- Wrapper BSDFs: children by role ------------------------------------------------------------------
BITMAP = '<texture type="bitmap" name="{name}" {id}><string name="filename" value="{png}"/></texture>'
ROUGH = '<bsdf type="roughconductor"><string name="distribution" value="ggx"/><float name="alpha" value="0.2"/></bsdf>'
PLASTIC = '<bsdf type="roughplastic"><rgb name="diffuse_reflectance" value="0.6, 0.3, 0.2"/></bsdf>'
RED = '<bsdf type="diffuse"><rgb name="reflectance" value="0.8, 0.2, 0.1"/></bsdf>'
WRAPPERS = {
    # mask: opacity is a named property whatever its kind
    "mask_rgb": ('<bsdf type="mask"><rgb name="opacity" value="0.2, 0.5, 0.9"/>' + RED + '</bsdf>', ""),
    "mask_float": ('<bsdf type="mask"><float name="opacity" value="0.3"/>' + RED + '</bsdf>', ""),
    "mask_bitmap": ('<bsdf type="mask">' + BITMAP.format(name="opacity", id="", png="{png}") + PLASTIC + '</bsdf>', ""),
    "mask_checkerboard": ('<bsdf type="mask"><texture type="checkerboard" name="opacity"><rgb name="color0" '
                          'value="0.9, 0.1, 0.5"/></texture>' + RED + '</bsdf>', ""),
    "mask_twosided_twosided": ('<bsdf type="mask"><rgb name="opacity" value="0.7, 0.6, 0.2"/><bsdf type="twosided">'
                               '<bsdf type="twosided">' + RED + PLASTIC + '</bsdf></bsdf></bsdf>', ""),
    # blendbsdf: the weight by name (also a reference to a top-level texture), two BSDFs by kind
    "blend_ref_bitmap": ('<bsdf type="blendbsdf"><ref name="weight" id="w"/>' + RED + ROUGH + '</bsdf>',
                         BITMAP.format(name="w", id='id="w"', png="{png}")),
    "blend_ref_checkerboard": ('<bsdf type="blendbsdf"><ref name="weight" id="w"/>' + RED + ROUGH + '</bsdf>',
                               '<texture type="checkerboard" id="w"><rgb name="color1" value="0.7"/></texture>'),
    "blend_rgb_nested_textures": ('<bsdf type="blendbsdf"><rgb name="weight" value="0.1, 0.4, 0.8"/>'
                                  '<bsdf type="diffuse">' + BITMAP.format(name="reflectance", id="", png="{png}")
                                  + '</bsdf>' + ROUGH + '</bsdf>', ""),
    "blend_ref_bsdfs": ('<bsdf type="blendbsdf"><float name="weight" value="0.35"/><ref id="a"/><ref id="b"/></bsdf>',
                        RED.replace('type="diffuse"', 'type="diffuse" id="a"')
                        + ROUGH.replace('type="roughconductor"', 'type="roughconductor" id="b"')),
    # twosided: nested twosided, two children, and a blend in between
    "twosided_twosided": ('<bsdf type="twosided"><bsdf type="twosided">' + RED + '</bsdf></bsdf>', ""),
    "twosided_twosided_two": ('<bsdf type="twosided"><bsdf type="twosided">' + RED + ROUGH + '</bsdf>'
                              + PLASTIC + '</bsdf>', ""),
    "twosided_two": ('<bsdf type="twosided">' + PLASTIC + RED + '</bsdf>', ""),
    "twosided_blend_twosided": ('<bsdf type="twosided"><bsdf type="blendbsdf"><float name="weight" value="0.4"/>'
                                '<bsdf type="twosided">' + ROUGH + RED + '</bsdf>' + PLASTIC + '</bsdf></bsdf>', ""),
}


@pytest.mark.parametrize("name", list(WRAPPERS))
def test_wrapper_bsdfs_match_mitsuba(mi, tmp_path, name):
    """eval and pdf of the loaded BSDF equal Mitsuba's for the same file, at random directions (both
    sides) and uvs (the textures vary over them)."""
    body, top = (s.replace("{png}", _write_png(tmp_path)) for s in WRAPPERS[name])
    path = _scene(tmp_path, body, top)
    bsdf = mi.load_file(str(path)).shapes()[0].bsdf()
    rng = np.random.default_rng(len(name))
    wo, wi = random_direction_pairs(rng, 120)
    uv = rng.uniform(-0.2, 1.2, (120, 2))
    f_mi, p_mi = mitsuba_bsdf_eval_pdf(mi, bsdf, wo, wi, uv)
    f, p = our_bsdf_eval_pdf(load_scene(path), 0, wo, wi, uv)
    assert (p_mi > 0).mean() > 0.3
    np.testing.assert_allclose(f, f_mi, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(p, p_mi, rtol=1e-4, atol=1e-6)


def test_rgb_opacity_is_the_channel_mean(mi, tmp_path):
    """Mitsuba reads a colour opacity with ``eval_1``, which for an rgb is the mean of its channels (not
    its luminance, nor per channel): the other readings would be rejected by the comparison above."""
    rgb = np.array([0.2, 0.5, 0.9])
    path = _scene(tmp_path, WRAPPERS["mask_rgb"][0])
    rng = np.random.default_rng(0)
    wo, wi = random_direction_pairs(rng, 40, both_sides=False)
    uv = rng.random((40, 2))
    f_mi, _ = mitsuba_bsdf_eval_pdf(mi, mi.load_file(str(path)).shapes()[0].bsdf(), wo, wi, uv)
    lit = f_mi.max(1) > 1e-3
    assert lit.mean() > 0.5
    for opacity, agrees in ((rgb.mean(), True), (rgb @ LUMINANCE, False)):
        grey = _scene(tmp_path, WRAPPERS["mask_float"][0].replace('"0.3"', f'"{float(opacity)!r}"'), name="grey.xml")
        f, _ = our_bsdf_eval_pdf(load_scene(grey), 0, wo, wi, uv)
        assert np.allclose(f[lit], f_mi[lit], rtol=1e-4) == agrees, opacity
    # per channel would colour the result: Mitsuba's ratio to the nested diffuse is one number
    ratio = f_mi[lit] / (np.array([0.8, 0.2, 0.1]) / math.pi * wi[lit, 2:3])
    assert np.allclose(ratio, rgb.mean(), rtol=1e-4)


@pytest.mark.parametrize("body, match", [
    ('<bsdf type="blendbsdf"><float name="weight" value="0.5"/>' + RED + RED + RED + '</bsdf>', "two nested BSDFs, got 3"),
    ('<bsdf type="mask"><rgb name="opacity" value="0.5"/></bsdf>', "one nested BSDF, got 0"),
    ('<bsdf type="mask"><float name="opacity" value="1.5"/>' + RED + '</bsdf>', "opacity: expected a float in"),
    ('<bsdf type="blendbsdf">' + RED + RED + '</bsdf>', "weight: missing"),
    ('<bsdf type="mask"><texture type="checkerboard" name="tint"/>' + RED + '</bsdf>', "tint.type: expected a BSDF"),
    ('<bsdf type="twosided"><bsdf type="twosided">' + RED + RED + RED + '</bsdf></bsdf>', "one or two nested BSDFs, got 3"),
    ('<bsdf type="twosided"><bsdf type="twosided"><bsdf type="dielectric"/></bsdf></bsdf>', "without transmission"),
])
def test_wrapper_errors_name_the_field(tmp_path, body, match):
    with pytest.raises(SceneError, match=match) as e:
        load_scene(_scene(tmp_path, body))
    assert "scene.xml" in str(e.value)


# ---- PFM images -----------------------------------------------------------------------------------------
def write_pfm(path: Path, img: np.ndarray, scale: float) -> Path:
    """Write (H, W, C) float samples as a PFM (C = 3: ``PF``, 1: ``Pf``), rows bottom to top, in the
    byte order the sign of ``scale`` announces; the samples are divided by |scale| (a reader multiplies)."""
    H, W, C = img.shape
    order = "<" if scale < 0 else ">"
    body = (img[::-1] / abs(scale)).astype(f"{order}f4").tobytes()
    path.write_bytes(f"{'PF' if C == 3 else 'Pf'}\n{W} {H}\n{scale:g}\n".encode() + body)
    return path


def _pfm_image(C: int, H: int = 5, W: int = 7) -> np.ndarray:
    """An image with distinct rows, columns and channels (no symmetry would hide a flip or a swap)."""
    rng = np.random.default_rng(C)
    return (rng.random((H, W, C)) * 4).astype(np.float32) + np.arange(H, dtype=np.float32)[:, None, None]


@pytest.mark.parametrize("channels", [3, 1])
@pytest.mark.parametrize("scale", [-1.0, 1.0, -0.5, 2.0])
def test_pfm_reads_like_mitsuba(mi, tmp_path, channels, scale):
    """Both byte orders (the sign of the scale), both channel counts, the |scale| factor Mitsuba
    applies, and the bottom-to-top rows: our reader returns exactly ``mi.Bitmap``'s samples."""
    from torch_restcv.io import read_pfm
    from torch_restcv.scene.textures import read_image

    img = _pfm_image(channels)
    p = write_pfm(tmp_path / "img.pfm", img, scale)
    theirs = np.array(mi.Bitmap(str(p)), dtype=np.float32).reshape(img.shape)
    ours = read_pfm(p)
    assert ours.shape == img.shape and ours.dtype == np.float32
    np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_allclose(ours, img, rtol=1e-6)
    assert not np.allclose(ours[::-1], theirs)                       # the row order is checked
    np.testing.assert_array_equal(read_image(p), np.repeat(ours, 3 // channels, axis=-1))   # grey -> RGB


@pytest.mark.parametrize("content, match", [
    (b"P6\n2 2\n255\n" + bytes(12), "not a PFM"),
    (b"PF\n2 two\n-1\n" + bytes(48), "malformed PFM header"),
    (b"PF\n2 2\n0\n" + bytes(48), "non-zero"),
    (b"Pf\n2 2\n-1\n" + bytes(15), "truncated"),
    (b"PF\n0 2\n-1\n", "positive"),
])
def test_malformed_pfm_is_a_scene_error(tmp_path, content, match):
    (tmp_path / "bad.pfm").write_bytes(content)
    body = ('<bsdf type="diffuse"><texture type="bitmap" name="reflectance"><string name="filename" '
            f'value="{tmp_path / "bad.pfm"}"/></texture></bsdf>')
    with pytest.raises(SceneError, match=match) as e:
        load_scene(_scene(tmp_path, body))
    assert "bad.pfm" in str(e.value) and "scene.xml" in str(e.value)


def test_pfm_bitmap_texture_and_envmap_match_mitsuba(mi, tmp_path):
    """A colour PFM as a diffuse reflectance and a grey one as an envmap: Mitsuba's texture lookups
    (BSDF eval) and environment radiance for the same files."""
    import torch

    from torch_restcv.sampling.environment import Environment

    tex = write_pfm(tmp_path / "tex.pfm", _pfm_image(3) / 5.0, -1.0)          # reflectances < 1
    sky = write_pfm(tmp_path / "sky.pfm", _pfm_image(1, H=6, W=10), 1.0)       # big-endian, grey
    body = (f'<bsdf type="diffuse"><texture type="bitmap" name="reflectance"><string name="filename" value="{tex}"/>'
            '</texture></bsdf>')
    env = (f'<emitter type="envmap"><string name="filename" value="{sky}"/><float name="scale" value="1.5"/>'
           '<transform name="to_world"><rotate y="1" angle="30"/></transform></emitter>')
    path = _scene(tmp_path, body, env)
    ms, ours = mi.load_file(str(path)), load_scene(path)
    rng = np.random.default_rng(5)
    wo, wi = random_direction_pairs(rng, 60, both_sides=False)
    uv = rng.random((60, 2))
    f_mi, _ = mitsuba_bsdf_eval_pdf(mi, ms.shapes()[0].bsdf(), wo, wi, uv)
    f, _ = our_bsdf_eval_pdf(ours, 0, wo, wi, uv)
    assert f_mi.max() > 0.1
    np.testing.assert_allclose(f, f_mi, rtol=1e-5, atol=1e-7)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    emitter = ms.emitters()[0]
    ref = np.empty((200, 3))
    for i, di in enumerate(d):
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(*(-di))
        ref[i] = np.array(emitter.eval(si))
    got = Environment.of_scene(ours, "cpu").eval(torch.from_numpy(d).float()).numpy()
    assert ref.max() > 1.0 and np.allclose(ref[:, 0], ref[:, 2])            # grey, scaled
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)


# ---- Films of Mitsuba add-ons ---------------------------------------------------------------------------
TRANSIENT = ('<film type="transient_hdr_film" {id}><integer name="width" value="12"/><integer name="height" value="6"/>'
             '<integer name="temporal_bins" value="300"/><float name="bin_width_opl" value="0.01"/>'
             '<float name="start_opl" value="0"/>{crop}<rfilter type="gaussian"/></film>')


def _film_scene(tmp_path: Path, film: str, top: str = "", name: str = "film.xml") -> Path:
    p = tmp_path / name
    p.write_text(f'<scene version="3.0.0">{top}<shape type="cube"/><sensor type="perspective">'
                 '<float name="fov" value="40"/><transform name="to_world"><lookat origin="0, 0, 5" target="0, 0, 0" '
                 f'up="0, 1, 0"/></transform>{film}</sensor></scene>')
    return p


@pytest.mark.parametrize("how", ["nested", "referenced"])
def test_addon_film_gives_its_size_with_one_warning(mi, tmp_path, how):
    """A film type we do not know (a Mitsuba add-on's) gives the camera its size: the same as Mitsuba's
    for the file with an hdrfilm of that size; one warning names the type and the file; its other
    parameters (and its filter) are no errors."""
    crop = ('<integer name="crop_offset_x" value="0"/><integer name="crop_width" value="12"/>'
            '<integer name="crop_height" value="6"/>')                 # the whole film: a no-op
    if how == "nested":
        path = _film_scene(tmp_path, TRANSIENT.format(id="", crop=crop))
    else:
        path = _film_scene(tmp_path, '<ref id="tf"/>', TRANSIENT.format(id='id="tf"', crop=crop))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        cam = load_scene(path).camera
    msgs = [str(w.message) for w in rec]
    film_msgs = [m for m in msgs if "transient_hdr_film" in m]
    assert len(film_msgs) == 1 and str(path) in film_msgs[0] + rec[msgs.index(film_msgs[0])].filename
    assert not [m for m in msgs if "temporal_bins" in m or "gaussian" in m]
    assert (cam.width, cam.height) == (12, 6)
    ms = mi.load_string(_as_hdrfilm(path.read_text()))
    assert tuple(ms.sensors()[0].film().size()) == (cam.width, cam.height)
    assert tuple(ms.sensors()[0].film().crop_size()) == (cam.width, cam.height)


def _as_hdrfilm(xml: str) -> str:
    """The file with an hdrfilm in place of the add-on film (whose own parameters Mitsuba's hdrfilm refuses)."""
    import re

    xml = xml.replace("transient_hdr_film", "hdrfilm")
    return re.sub(r'<(integer|float) name="(temporal_bins|bin_width_opl|start_opl)" value="[^"]*"/>', "", xml)


@pytest.mark.parametrize("film", ["hdrfilm", "phasor_hdr_film"])
def test_partial_crop_is_refused_for_every_film(tmp_path, film):
    crop = '<integer name="crop_offset_x" value="2"/><integer name="crop_width" value="4"/>'
    body = TRANSIENT.format(id="", crop=crop).replace("transient_hdr_film", film)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SceneError, match="film cropping") as e:
            load_scene(_film_scene(tmp_path, body))
        with pytest.raises(SceneError, match="does not lie inside"):
            load_scene(_film_scene(tmp_path, body.replace('value="4"', 'value="11"')))
    assert "film.xml" in str(e.value)


def test_unknown_sensor_child_is_still_an_error(tmp_path):
    """Only the film role is open to unknown types: another unknown object in a sensor is an error."""
    with pytest.raises(SceneError, match="cannot be part of a sensor"):
        load_scene(_film_scene(tmp_path, '<texture type="noise" name="weird"/>'))


# ---- Spot lights with a projected texture ---------------------------------------------------------------
SPOT = ('<emitter type="spot"><transform name="to_world"><lookat origin="-0.6, 1.5, 0.4" target="0.1, 0, -0.1" '
        'up="0.3, 1, 0"/></transform><rgb name="intensity" value="9, 8, 6"/><float name="cutoff_angle" value="35"/>'
        '<float name="beam_width" value="20"/><texture type="bitmap" name="texture">'
        '<string name="filename" value="{png}"/>{filt}</texture></emitter>')
FLOOR = ('<shape type="rectangle"><bsdf type="diffuse"><rgb name="reflectance" value="0.6, 0.5, 0.4"/></bsdf>'
         '<transform name="to_world"><scale value="2"/><rotate x="1" angle="-90"/></transform></shape>'
         '<shape type="cube"><transform name="to_world"><scale value="0.3"/><rotate y="1" angle="30"/>'
         '<translate y="0.3"/></transform><bsdf type="diffuse"><rgb name="reflectance" value="0.3, 0.6, 0.3"/></bsdf>'
         '</shape>')


def _spot_scene(tmp_path: Path, spot: str, size: int = 16, name: str = "spot.xml") -> Path:
    p = tmp_path / name
    p.write_text(f'''<scene version="3.0.0"><integrator type="path"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective"><float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0, 1.2, 3.2" target="0, 0.2, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="{size}"/><integer name="height" value="{size}"/>
        <rfilter type="box"/></film></sensor>{FLOOR}{spot}</scene>''')
    return p


def _spot_li(mi, path: Path, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba's ``sample_direction`` weight (pdf 1: the radiance-equivalent Li) and ours at points ``p``."""
    import torch

    em = mi.load_file(str(path)).emitters()[0]
    ref = np.empty((len(p), 3))
    for i in range(len(p)):
        it = mi.Interaction3f()
        it.p = mi.Point3f(p[i])
        ref[i] = np.array(em.sample_direction(it, mi.Point2f(0.5, 0.5))[1])
    ds = load_scene(path).delta_lights.sample(torch.tensor(p), torch.zeros(len(p), dtype=torch.float64))
    return ref, ds.Li.numpy()


@pytest.mark.parametrize("filt", ["", '<string name="filter_type" value="nearest"/>'])
def test_spot_texture_matches_mitsuba(mi, tmp_path, filt):
    """Li of a textured spot equals Mitsuba's for points in and around the cone: the texture is projected
    over the cone (uv from the local direction, scaled by tan(cutoff)), sRGB-decoded and multiplied into
    the intensity and falloff. A flipped texture is rejected by the same comparison."""
    from PIL import Image

    png = _write_png(tmp_path)
    rng = np.random.default_rng(11)
    p = rng.uniform(-1.0, 1.0, (300, 3)) * [1.5, 0.4, 1.5]
    ref, ours = _spot_li(mi, _spot_scene(tmp_path, SPOT.format(png=png, filt=filt)), p)
    lit = ref.max(1) > 0
    assert 0.1 < lit.mean() < 0.9
    np.testing.assert_allclose(ours, ref, rtol=2e-3, atol=1e-5)
    plain = load_scene(_spot_scene(tmp_path, SPOT.format(png=png, filt=filt).split("<texture")[0] + "</emitter>",
                                   name="plain.xml"))
    import torch

    untextured = plain.delta_lights.sample(torch.tensor(p), torch.zeros(len(p), dtype=torch.float64)).Li.numpy()
    ratio = ref[lit] / untextured[lit]
    assert ratio.std(0).min() > 0.05                                     # the texture does vary over the cone
    with Image.open(png) as im:
        im.transpose(Image.FLIP_TOP_BOTTOM).save(tmp_path / "flipped.png")
    _, flipped = _spot_li(mi, _spot_scene(tmp_path, SPOT.format(png=tmp_path / "flipped.png", filt=filt),
                                          name="flipped.xml"), p)
    assert not np.allclose(flipped, ref, rtol=2e-3, atol=1e-5)


def test_spot_texture_errors(tmp_path):
    png = _write_png(tmp_path)
    constant = SPOT.format(png=png, filt="").split("<texture")[0] + '<rgb name="texture" value="0.5"/></emitter>'
    with pytest.raises(SceneError, match="texture: a spot's texture must vary"):
        load_scene(_spot_scene(tmp_path, constant))
    with pytest.raises(SceneError, match="texture.*does not exist"):
        load_scene(_spot_scene(tmp_path, SPOT.format(png=tmp_path / "missing.png", filt="")))


def test_textured_spot_pt_matches_mitsuba(mi, tmp_path):
    """``pt`` renders a textured spot as Mitsuba does: z-scores of the 4 x 4 block sums and the image
    total of the difference of the means of independent passes (standard errors of both), with a
    Bonferroni bound over the blocks. Ignoring the texture moves the lit floor by ~100 sigma."""
    import torch_restcv as trc
    from torch_restcv.testing.stats import z_scores_of_means

    from torch_restcv.testing.mitsuba_ref import mitsuba_passes

    path = _spot_scene(tmp_path, SPOT.format(png=_write_png(tmp_path), filt=""))
    ref, ref_var = mitsuba_passes(mi, path, passes=8, spp=64, max_depth=3)
    cfg = trc.RenderConfig(method="pt", width=16, height=16, max_depth=3, jitter=True, seed=5, aovs=[])
    ours = trc.render_reference(load_scene(path), cfg, spp=256, passes=16)
    z = z_scores_of_means(ours.color.numpy(), ours.variance.numpy(), ref, ref_var, block=4)
    z = z[np.isfinite(z)]
    assert ref.mean() > 0.01 and z.size > 20
    # two-sided alpha 0.01, Bonferroni over <= 51 block-channels and totals: 3.9 sigma (8 Mitsuba passes: 4.5)
    assert np.abs(z).max() < 4.5, f"worst |z| {np.abs(z).max():.2f}"


@pytest.mark.parametrize("method, depth", [("restir_di", 2), ("restir_pt", 3)])
def test_textured_spot_reuse_methods_match_pt(tmp_path, method, depth):
    """ReSTIR DI (which resamples the spot and reevaluates it at its neighbours' points) and ReSTIR PT
    (whose reused paths may end at it) see the same textured radiance as ``pt``: the mean of
    independent sequences against pixel-centre ``pt`` (which the test above ties to Mitsuba), z of
    the 4 x 4 block sums and the total from the sequences' spread plus the reference's variance."""
    import torch_restcv as trc
    from torch_restcv.testing.stats import z_scores

    # With the spot alone, direct light at pixel centres is deterministic: a small area light makes the
    # reservoirs choose between the two (and reuse pick the spot from neighbours)
    area = ('<shape type="rectangle"><emitter type="area"><rgb name="radiance" value="3"/></emitter><transform '
            'name="to_world"><scale value="0.3"/><rotate x="1" angle="90"/><translate x="0.6" y="1.8"/></transform></shape>')
    scene = load_scene(_spot_scene(tmp_path, SPOT.format(png=_write_png(tmp_path), filt="") + area))
    kw = dict(width=16, height=16, max_depth=depth, aovs=[], threads=1, negative="keep")
    ref = trc.render_reference(scene, trc.RenderConfig(method="pt", seed=99, **kw), spp=512, passes=16)
    r = trc.Renderer(scene, trc.RenderConfig(method=method, **kw))
    frames = []
    for s in range(16):
        r.cfg.seed = 1000 + s
        r.reset()
        for _ in range(2):
            fr = r.render_frame()
        frames.append(fr.color.numpy().astype(np.float64))
    z = z_scores(np.stack(frames), ref.color.numpy().astype(np.float64), ref.variance.numpy().astype(np.float64), 4)
    z = z[np.isfinite(z)]
    assert z.size > 20
    # 15 degrees of freedom per z: the 0.01 Bonferroni bound over ~50 values is about 5 (t tails)
    assert np.abs(z).max() < 5.0, f"{method}: worst |z| {np.abs(z).max():.2f}"
