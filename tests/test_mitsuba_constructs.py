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
