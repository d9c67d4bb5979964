"""Tests of the BSDFs added for real scenes: roughdielectric, thindielectric, null, mask, blendbsdf.

Each is checked against Mitsuba 3's ``eval`` / ``pdf`` / ``sample`` (scalar_rgb) like the BSDFs of
``test_materials.py``, plus math properties (chi-square of ``sample`` against ``pdf``, the pdf's
integral against the sampled mass, ``weight = eval / pdf``) and the API flags the integrators and
the ReSTIR PT shift read (``is_delta``, ``roughness``, ``has_transmission``).
"""
import math
import zlib

import numpy as np
import pytest
import torch

from torch_restcv.errors import SceneError
from torch_restcv.materials import LobeFlags, MaterialKind, MaterialTable

from test_materials import F64, _mi_cfg, _mi_si, bsdf_of, direction_pairs, draw, sphere_grid, wo_at

K = MaterialKind
TEX = np.random.default_rng(1).random((4, 6, 3)).astype(np.float32)
ROUGH = {"type": "roughplastic", "distribution": "ggx", "alpha": 0.2,
         "diffuse_reflectance": {"type": "rgb", "value": [0.6, 0.3, 0.2]}}

CONFIGS = {
    "rd_ggx": {"type": "roughdielectric", "distribution": "ggx", "alpha": 0.2},
    "rd_beckmann": {"type": "roughdielectric", "alpha": 0.3, "int_ior": 1.33,
                    "specular_transmittance": {"type": "rgb", "value": [0.9, 0.7, 0.5]}},
    "rd_ggx_aniso": {"type": "roughdielectric", "distribution": "ggx", "alpha_u": 0.08, "alpha_v": 0.35,
                     "specular_reflectance": 0.7},
    "rd_ggx_dcos": {"type": "roughdielectric", "distribution": "ggx", "alpha": 0.25, "sample_visible": False},
    "rd_beckmann_dcos_inv": {"type": "roughdielectric", "alpha": 0.15, "sample_visible": False, "int_ior": 1.2,
                             "ext_ior": 1.6},
    "thin": {"type": "thindielectric", "specular_transmittance": {"type": "rgb", "value": [0.9, 0.8, 0.7]}},
    "null": {"type": "null"},
    "mask_diffuse": {"type": "mask", "opacity": 0.3, "bsdf": {"type": "diffuse"}},
    "mask_twosided_tex": {"type": "mask", "opacity": {"type": "bitmap", "data": TEX},
                          "bsdf": {"type": "twosided", "bsdf": ROUGH}},
    "mask_dielectric": {"type": "mask", "opacity": 0.6, "bsdf": {"type": "dielectric"}},
    "blend": {"type": "blendbsdf", "weight": 0.3, "bsdf_0": {"type": "diffuse", "reflectance": 0.8},
              "bsdf_1": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.15, "material": "Au"}},
    "blend_tex_twosided": {"type": "blendbsdf", "weight": {"type": "bitmap", "data": TEX},
                           "bsdf_0": {"type": "twosided", "bsdf": ROUGH},
                           "bsdf_1": {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": 0.2}}},
    "blend_delta": {"type": "blendbsdf", "weight": 0.6, "bsdf_0": {"type": "conductor", "material": "Ag"},
                    "bsdf_1": {"type": "roughplastic", "alpha": 0.3}},
    "blend_rd": {"type": "blendbsdf", "weight": 0.5, "bsdf_0": {"type": "roughdielectric", "alpha": 0.3},
                 "bsdf_1": {"type": "roughdielectric", "distribution": "ggx", "alpha": 0.1}},
    "mask_blend": {"type": "mask", "opacity": 0.7, "bsdf": {
        "type": "blendbsdf", "weight": 0.4, "bsdf_0": {"type": "diffuse"},
        "bsdf_1": {"type": "roughconductor", "alpha": 0.2}}},
    "twosided_blend": {"type": "twosided", "bsdf": {
        "type": "blendbsdf", "weight": 0.5, "bsdf_0": {"type": "diffuse"}, "bsdf_1": ROUGH}},
}
# Cases whose wo may be below the surface (transmissive or twosided), and those with refraction
BOTH_SIDES = ("rd", "thin", "null", "mask_twosided", "mask_dielectric", "blend_rd", "blend_tex", "twosided")
REFRACTIVE = ("rd", "blend_rd")
SMOOTH = [k for k in CONFIGS if k not in ("thin", "null", "mask_dielectric")]


def _both(name):
    return name.startswith(BOTH_SIDES)


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture(scope="module")
def mi():
    mi = pytest.importorskip("mitsuba")
    prev = mi.variant()
    mi.set_variant("scalar_rgb")
    yield mi
    if prev is not None:
        mi.set_variant(prev)


def _transmissive_pairs(rng, n):
    """(wo, wi) pairs on both sides, about half of them across the surface (refraction-like)."""
    wo, wi = direction_pairs(rng, n, both_sides=True)
    cross = rng.random(n) < 0.5
    wi[:, 2] = np.where(cross, -wi[:, 2], wi[:, 2])
    return wo, wi


# ---- Agreement with Mitsuba 3 ----------------------------------------------------------------
@pytest.mark.parametrize("name", SMOOTH)
def test_eval_pdf_match_mitsuba(mi, name):
    cfg = CONFIGS[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    n = 60
    wo, wi = _transmissive_pairs(rng, n) if name.startswith(REFRACTIVE) else direction_pairs(rng, n, _both(name))
    uv = rng.uniform(-0.5, 1.5, (n, 2))
    mb = mi.load_dict(_mi_cfg(mi, cfg))
    ctx = mi.BSDFContext()
    f_mi, p_mi = np.zeros((n, 3)), np.zeros(n)
    for j in range(n):
        si = _mi_si(mi, wo[j], uv[j])
        f_mi[j] = np.array(mb.eval(ctx, si, mi.Vector3f(*wi[j])))
        p_mi[j] = mb.pdf(ctx, si, mi.Vector3f(*wi[j]))
    b = bsdf_of(cfg, n, uv=torch.from_numpy(uv))
    f, p = b.eval_pdf(torch.from_numpy(wo), torch.from_numpy(wi))
    assert (p_mi > 0).mean() > 0.3
    np.testing.assert_allclose(f.numpy(), f_mi, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(p.numpy(), p_mi, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("name", [k for k in CONFIGS if k != "blend_delta"])
def test_sample_match_mitsuba(mi, name):
    cfg = CONFIGS[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()) + 1)
    n = 60
    wo = direction_pairs(rng, n, both_sides=_both(name))[0]
    u1, u2 = rng.random(n), rng.random((n, 2))
    uv = rng.uniform(0, 1, (n, 2))
    mb = mi.load_dict(_mi_cfg(mi, cfg))
    ctx = mi.BSDFContext()
    wi_mi, w_mi, pdf_mi, eta_mi = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n), np.zeros(n)
    null_mi = np.zeros(n, bool)
    for j in range(n):
        bs, w = mb.sample(ctx, _mi_si(mi, wo[j], uv[j]), float(u1[j]), mi.Point2f(*u2[j]))
        wi_mi[j], w_mi[j], pdf_mi[j], eta_mi[j] = np.array(bs.wo), np.array(w), bs.pdf, bs.eta
        null_mi[j] = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
    s = bsdf_of(cfg, n, uv=torch.from_numpy(uv)).sample(torch.from_numpy(wo), torch.from_numpy(u1),
                                                        torch.from_numpy(u2))
    ok = s.valid.numpy()
    np.testing.assert_array_equal(ok, np.abs(w_mi).max(1) > 0)
    assert ok.mean() > 0.5
    # Sampled normals come from float32 routines in Mitsuba (Beckmann: a Newton inversion), so the
    # weights (which depend on the normal) agree to 1e-3 rather than the 1e-4 of eval / pdf
    np.testing.assert_allclose(s.weight.numpy(), w_mi, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(s.wi.numpy()[ok], wi_mi[ok], atol=1e-4)
    np.testing.assert_allclose(s.pdf.numpy()[ok], pdf_mi[ok], rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(s.eta.numpy()[ok], eta_mi[ok], rtol=1e-6)
    np.testing.assert_array_equal((s.lobe.numpy() == int(LobeFlags.NULL))[ok], null_mi[ok])


def test_blend_delta_lobe_is_not_mixed(mi):
    """A delta sample of a blend keeps its own weight and gets the selection probability as pdf.

    Mitsuba 3.9's ``blendbsdf`` also mixes a delta sample's discrete probability with the other
    BSDF's *density* at the mirror direction (and its eval into the weight), which biases the
    estimate; the non-delta samples agree with it exactly (checked here too)."""
    cfg = CONFIGS["blend_delta"]
    rng = np.random.default_rng(4)
    n = 80
    wo = direction_pairs(rng, n)[0]
    u1, u2 = rng.random(n), rng.random((n, 2))
    mb, cond = mi.load_dict(cfg), mi.load_dict(cfg["bsdf_0"])
    ctx = mi.BSDFContext()
    s = bsdf_of(cfg, n).sample(torch.from_numpy(wo), torch.from_numpy(u1), torch.from_numpy(u2))
    w = cfg["weight"]
    n_delta = 0
    for j in range(n):
        si = _mi_si(mi, wo[j])
        bs, weight = mb.sample(ctx, si, float(u1[j]), mi.Point2f(*u2[j]))
        if not s.valid[j]:
            assert np.abs(np.array(weight)).max() == 0
            continue
        if bool(s.delta[j]):
            n_delta += 1
            assert u1[j] > w      # the first BSDF (the conductor) was chosen
            bs_c, w_c = cond.sample(ctx, si, 0.5, mi.Point2f(*u2[j]))
            np.testing.assert_allclose(s.weight[j].numpy(), np.array(w_c), rtol=1e-5)
            assert float(s.pdf[j]) == pytest.approx(1.0 - w)
            np.testing.assert_allclose(s.wi[j].numpy(), np.array(bs_c.wo), atol=1e-6)
        else:
            np.testing.assert_allclose(s.weight[j].numpy(), np.array(weight), rtol=1e-3, atol=1e-6)
            assert float(s.pdf[j]) == pytest.approx(bs.pdf, rel=1e-3)
    assert 10 < n_delta < n - 10
