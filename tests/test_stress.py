"""Stress suite on small images (scripts/stress.py has the cases; ``--full`` runs the long version).

Every case: zero non-finite pixels in every layer, and, with ``max_depth = 1``, no pixel above the
largest emitter radiance (exact: every estimator returns the emission seen at the pixel centre).
Long sequences: the mean stays unbiased against ``trc.render_reference`` and does not drift, M stays
capped, the CV centre weight sits at its fixed point. Random triangle soups and camera paths
(hypothesis): finite everywhere, the max_depth-1 bound, and for diffuse-only soups the radiance
bound Le_max / (1 - a_max) on the converged mean (valid for an unbiased estimator's expectation,
not for single estimates; see the scripts/stress.py docstring).
"""
import dataclasses
import importlib.util
import math
import sys

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import torch_restcv as trc
from torch_restcv.cv import CenterWeight
from torch_restcv.scene.transforms import look_at
from torch_restcv.testing.checkout import REPO

_spec = importlib.util.spec_from_file_location("stress", REPO / "scripts" / "stress.py")
stress = importlib.util.module_from_spec(_spec)
sys.modules["stress"] = stress   # dataclasses look their module up there
_spec.loader.exec_module(stress)

SIZE = 8
ALL = stress.METHODS
CI_METHODS = ("pt", "restir_di", "restir_pt")


def _finite_sequence(scene, method, frames=2, **kw):
    out = stress.render_sequence(scene, method, frames, kw.pop("width", SIZE), kw.pop("height", SIZE), **kw)
    assert out["nonfinite"] == 0, (method, out["guards"])
    return out


# ---- the cases of scripts/stress.py ---------------------------------------------------------------
@pytest.mark.parametrize("name,methods", [
    ("degenerate_tris", ALL), ("zero_area_light", CI_METHODS), ("bright_dim_lights", ALL),
    ("near_mirror", ALL), ("camera_on_surface", CI_METHODS), ("z_fighting", CI_METHODS),
    ("huge_radiance", CI_METHODS), ("tiny_radiance", CI_METHODS),
])
def test_case_finite_and_emission_bound(name, methods):
    case = stress.CASES[name](SIZE, SIZE)
    for m in methods:
        out = _finite_sequence(case.scene, m)
        assert out["max_pixel"] <= case.le_max / (1.0 - 0.999) , (name, m)   # sanity: far below any overflow
        assert stress.check_emission_bound(case.scene, m, case.le_max, SIZE, SIZE, frames=1) <= 1.0 + 1e-6, (name, m)


def test_huge_and_tiny_radiance_scale_linearly():
    """The same seed at 1e30 x and 1e-30 x the light: the image scales by exactly that factor (no clamping)."""
    base = stress.render_sequence(stress.case_huge_radiance(SIZE, SIZE).scene, "restir_pt", 2, SIZE, SIZE)
    tiny = stress.render_sequence(stress.case_tiny_radiance(SIZE, SIZE).scene, "restir_pt", 2, SIZE, SIZE)
    a, b = base["mean_image"] / 1e30, tiny["mean_image"] / 1e-30
    assert float(a.max()) > 0 and torch.allclose(a, b, rtol=1e-3, atol=1e-6 * float(a.max()))


@pytest.mark.parametrize("method", ALL)
def test_black_and_camera_inside_are_exactly_zero(method):
    for name in ("black", "camera_inside"):
        case = stress.CASES[name](SIZE, SIZE)
        out = _finite_sequence(case.scene, method)
        assert float(out["mean_image"].abs().max()) == 0.0, (name, method)


def test_overflow_radiance_is_guarded_and_counted():
    case = stress.case_overflow_radiance(SIZE, SIZE)
    for m in ("restir_di", "restir_pt"):
        out = _finite_sequence(case.scene, m)
        assert sum(v for k, v in out["guards"].items() if "w_sum_overflow" in k) > 0


@pytest.mark.parametrize("name", ["nan_texture", "nan_vertex"])
def test_nan_in_texture_or_vertices_is_a_scene_error_at_load(name):
    case = stress.CASES[name](SIZE, SIZE)
    assert case.scene is None and "NaN/Inf" in case.load_error, case.load_error


@pytest.mark.parametrize("method", ["restir_di", "restir_pt"])
def test_extreme_resolutions(method):
    for name, shape in (("res_1x1", (1, 1, 3)), ("res_1x4096", (4096, 1, 3))):
        case = stress.CASES[name](SIZE, SIZE)
        r = trc.Renderer(case.scene, trc.RenderConfig(method=method, max_depth=3, aovs=["depth"]))
        for _ in range(2):
            f = r.render_frame()
            assert f.color.shape == shape and stress.nonfinite_pixels(f) == 0


def test_case_table_has_bias_columns():
    """scripts/stress.py's row builder on one cheap case: z-scores present and small, no non-finite."""
    rows = stress.run_case(stress.case_z_fighting(SIZE, SIZE), ("pt", "restir_di"), frames=4, width=SIZE,
                           height=SIZE, max_depth=3, ref_spp=256, sequences=4)
    assert [r["method"] for r in rows] == ["pt", "restir_di"]
    for r in rows:
        assert r["nonfinite"] == 0 and r["z"] is not None and abs(r["z"]) < 6.0, r
    md = stress.markdown(rows, [])
    assert md.count("\n") == 4 and "| z_fighting | restir_di | 16 | 0 |" in md


# ---- long sequences: unbiased, no drift, M capped, centre weight at its fixed point ----------------
def _centre_fixed_point(n_hat, history):
    """k* of the centre-weight recursion (a temporal pass then a spatial pass per frame), by bisection
    on v = g(v + 1) with g the spatial step of docs/algorithm.md 2.5 eq. (4)."""
    def g(v):
        k = (v + 1.0) / v
        return v * (k / (k + n_hat)) ** 2 + n_hat * (v + 1.0) / (k + n_hat) ** 2
    lo, hi = 1e-6, 1.5 * history + 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(mid + 1.0) - mid > 0:
            lo = mid
        else:
            hi = mid
    v = 0.5 * (lo + hi) + 1.0
    return (v + 1.0) / v


@pytest.mark.slow
@pytest.mark.parametrize("method", ["restir_pt", "restcv"])
def test_long_sequence_unbiased_and_stable(method):
    frames = 120
    r = stress.long_sequence(method, frames, width=6, height=6, max_depth=3, ref_spp=4096)
    assert r["nonfinite"] == 0
    # Bias (mean vs reference) and drift (late half vs early half after the H-frame warm-up), with
    # standard errors std sqrt(tau / T) from the integrated autocorrelation time tau (~5-15 frames
    # here). The SE itself is estimated from ~120 / tau effective samples, hence the wide bound 5.
    # The 10,000-frame version is ``scripts/stress.py --full``.
    assert 1.0 <= r["tau"] < frames / 4, r["tau"]
    assert abs(r["z"]) < 5.0, r
    assert abs(r["z_drift"]) < 5.0, r
    # M never exceeds the cap (1 + H)(1 + N) and reaches a steady state (no growth late in the sequence).
    M = np.array(r["M_max"])
    assert M.max() <= r["M_cap"] + 1e-3, (M.max(), r["M_cap"])
    assert M[-30:].max() <= M[30:60].max() + 1e-3
    if method == "restcv":
        k_star = _centre_fixed_point(0.8 * 3, 20.0)
        ks = np.array([k for frame in r["centre_weight_last"] for k in frame])
        assert np.allclose(ks, k_star, rtol=1e-9, atol=1e-9), (ks, k_star)


def test_centre_weight_fixed_point_matches_recursion():
    """Independent check of the bisection above against the shipped recursion (10,000 frames)."""
    c = CenterWeight(2.4, 20.0)
    for _ in range(10_000):
        c.temporal_pass()
        k = c.spatial_pass()
    assert math.isclose(k, _centre_fixed_point(2.4, 20.0), rel_tol=1e-9)
    assert 1.0 < k < 2.0


# ---- random triangle soups and camera paths (hypothesis) -------------------------------------------
_coord = st.floats(-1.5, 1.5, allow_nan=False, width=32)


@st.composite
def soups(draw):
    """A Mitsuba-style dict: 1-3 random triangle soups (diffuse / rough conductor / rough plastic,
    some emissive), one emissive rectangle, and a camera looking at the origin."""
    d = {"type": "scene"}
    le_max, a_max, diffuse_only = 0.0, 0.0, True
    for i in range(draw(st.integers(1, 3))):
        nt = draw(st.integers(1, 5))
        verts = [[draw(_coord) for _ in range(3)] for _ in range(3 * nt)]
        kind = draw(st.sampled_from(["diffuse", "diffuse", "roughconductor", "roughplastic"]))
        if kind == "diffuse":
            rho = [draw(st.floats(0.0, 0.95)) for _ in range(3)]
            a_max = max(a_max, max(rho))
            bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}}
        else:
            diffuse_only = False
            alpha = draw(st.sampled_from([1e-4, 0.05, 0.3, 1.0]))
            bsdf = {"type": kind, "distribution": "ggx", "alpha": alpha}
        shape = {"type": "mesh", "vertices": verts, "faces": [[3 * t, 3 * t + 1, 3 * t + 2] for t in range(nt)],
                 "bsdf": {"type": "twosided", "bsdf": bsdf}}
        if draw(st.booleans()):
            le = [draw(st.floats(0.0, 50.0)) for _ in range(3)]
            le_max = max(le_max, max(le))
            shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": le}}
        d[f"soup{i}"] = shape
    le = [draw(st.floats(0.1, 20.0)) for _ in range(3)]
    le_max = max(le_max, max(le))
    c = [draw(_coord) for _ in range(3)]
    d["light"] = {"type": "rectangle", "to_world": [[0.5, 0, 0, c[0]], [0, 0.5, 0, c[1]], [0, 0, 0.5, c[2]], [0, 0, 0, 1]],
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": le}}}
    cams = []
    for _ in range(3):   # a camera path: 3 positions on a sphere of radius 2.5-4 around the origin
        th, ph, rad = draw(st.floats(0.2, 2.9)), draw(st.floats(0.0, 6.28)), draw(st.floats(2.5, 4.0))
        cams.append([rad * math.sin(th) * math.cos(ph), rad * math.cos(th), rad * math.sin(th) * math.sin(ph)])
    d["sensor"] = {"type": "perspective", "fov": draw(st.floats(20.0, 90.0)), "to_world": look_at(cams[0], [0, 0, 0], [0, 1, 0]).tolist(),
                   "film": {"type": "hdrfilm", "width": SIZE, "height": SIZE}}
    return d, cams, le_max, (a_max if diffuse_only else None)


# Few examples, no shrinking (each example renders 5 methods x 3 frames): CI cost ~ 10 s.
@settings(max_examples=4, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck),
          phases=[Phase.explicit, Phase.generate])
@given(soups())
def test_random_soups_and_camera_paths(example):
    d, cams, le_max, a_max = example
    scene = stress._load(d)
    for m in ALL:
        r = trc.Renderer(scene, trc.RenderConfig(method=m, max_depth=3, aovs=["albedo", "normal", "depth", "motion"]))
        for pos in cams:
            r.set_camera(dataclasses.replace(scene.camera, to_world=torch.as_tensor(look_at(pos, [0, 0, 0], [0, 1, 0]))))
            f = r.render_frame()
            assert stress.nonfinite_pixels(f) == 0, (m, f.stats["nonfinite"])
        assert stress.check_emission_bound(scene, m, le_max, frames=1) <= 1.0 + 1e-6, m
    if a_max is not None:
        ref = trc.render_reference(scene, trc.RenderConfig(max_depth=6, aovs=[]), spp=64, passes=16)
        bound = le_max / (1.0 - a_max)
        excess = ref.color - bound - 6.0 * ref.variance.clamp_min(0).sqrt()
        assert float(excess.max()) <= 1e-5 * bound, (float(ref.color.max()), bound)
