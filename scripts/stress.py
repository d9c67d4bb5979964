#!/usr/bin/env python3
"""Stress suite (not a benchmark): degenerate and extreme inputs through every method.

For each case and method a short sequence is rendered; the table lists the frames, the number of
non-finite pixels in all layers (must be 0), the guard counters that fired (``frame.stats["nonfinite"]``
summed over the frames), and the bias of the sequence mean against ``trc.render_reference``
(z-score: difference of the image means over the combined standard error; frames of one reuse
sequence are correlated, so the standard error comes from the spread of independent sequences:
4 per case and method, 8 with ``--full``).

    python scripts/stress.py                       # CI-sized: 8x8 images, 4 x 8 frames, all methods
    python scripts/stress.py --full                # 16x16, 8 x 32 frames, plus 10,000-frame sequences
    python scripts/stress.py --cases black near_mirror --methods pt restir_pt --out out/stress

``--out DIR`` writes ``stress.md`` and ``stress.json``. ``tests/test_stress.py`` imports the case
builders and checks from here.

Cases (Mitsuba-style dicts through ``trc.load_scene``; a few inject degenerate rows into the loaded
``Scene`` because the loader already drops zero-area triangles and rejects NaN/Inf):

=================== ===============================================================================
degenerate_tris     zero-area, collinear, sliver and NaN-normal triangles mixed into the Cornell box
zero_area_light     an emissive triangle of zero area beside the real light (power 0, never sampled)
bright_dim_lights   a small light 3000x brighter than a large dim one (veach-mis like)
near_mirror         GGX alpha 1e-4 conductor and plastic next to diffuse walls
camera_inside       camera inside the closed tall box: black, every primary ray hits
camera_on_surface   camera exactly on the floor plane (Mitsuba's near clip 0.01; ``_noclip``: 0)
z_fighting          coincident back walls of different colours
black               no emitters at all
huge_radiance       light radiance x 1e30 (z-score is scale free)
overflow_radiance   floor and ceiling emitting 1.5e38: weight sums overflow float32 (guarded)
tiny_radiance       light radiance x 1e-30
res_1x1, res_1x4096 extreme resolutions
nan_texture         NaN texel in a bitmap: SceneError at load (method "-")
nan_vertex          NaN vertex position in a mesh: SceneError at load (method "-")
=================== ===============================================================================

Bounds. With ``max_depth = 1`` every estimator returns exactly the emission seen at the pixel
centre, so *every pixel of every frame* is <= the largest emitter radiance Le_max (checked in
``check_emission_bound``). With longer paths single estimates are unbounded (1 / pdf), but the
radiance itself obeys L <= Le_max / (1 - a_max) when every BSDF's directional albedo is <= a_max < 1
(L = Le + T L with ||T|| <= a_max), open or closed scene. That bounds the *expectation* of an
unbiased estimator, so it is checked on the mean of many samples with the standard error
(``mean <= bound + 6 SE``), for diffuse-only scenes (``albedo_max`` known).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from torch_restcv.scene.builtin import cornell_box_dict  # noqa: E402
from torch_restcv.scene.transforms import look_at, scale, translate  # noqa: E402

METHODS = ("pt", "restir_di", "restcv_di", "restir_pt", "restcv")
DI_ONLY = ("restir_di", "restcv_di")   # direct light only: compared with pt at max_depth 2
CORNELL_LE_MAX = 17.0
CORNELL_ALBEDO_MAX = 0.725


# ---- case builders -------------------------------------------------------------------------------
@dataclasses.dataclass
class Case:
    """A stress scene. ``le_max`` / ``albedo_max``: for the bounds (None: no bound known);
    ``load_error``: the case must fail at load with a SceneError (the scene is then None)."""

    name: str
    scene: object
    le_max: float | None = None
    albedo_max: float | None = None
    load_error: str | None = None
    note: str = ""


def _box(w, h, variant="diffuse"):
    return cornell_box_dict(variant, width=w, height=h)


def _load(d):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the loader warns about the degenerate triangles it drops
        return trc.load_scene(d)


def _append_triangles(scene, tris, normals=None, emission=None, material=0):
    """Scene with extra triangle rows (T', 3, 3), bypassing the loader's checks."""
    t = torch.as_tensor(np.asarray(tris, dtype=np.float32))
    k = t.shape[0]
    if normals is None:
        normals = torch.zeros(k, 3, 3)
        normals[..., 1] = 1.0
    em = torch.zeros(k, 3) if emission is None else torch.as_tensor(np.asarray(emission, dtype=np.float32))
    uv = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]).expand(k, 3, 2)
    return dataclasses.replace(
        scene,
        vertices=torch.cat([scene.vertices, t.to(scene.vertices)]),
        normals=torch.cat([scene.normals, torch.as_tensor(normals, dtype=torch.float32).to(scene.normals)]),
        uvs=torch.cat([scene.uvs, uv.to(scene.uvs)]),
        material_id=torch.cat([scene.material_id, torch.full((k,), material, dtype=scene.material_id.dtype)]),
        emission=torch.cat([scene.emission, em.to(scene.emission)]),
        shape_id=torch.cat([scene.shape_id, torch.full((k,), int(scene.shape_id.max()) + 1, dtype=scene.shape_id.dtype)]),
        shape_names=list(scene.shape_names) + ["stress_injected"])


def case_degenerate_tris(w, h):
    d = _box(w, h)
    # Through the loader: an inline mesh whose faces are all degenerate (dropped with a warning) ...
    d["junk"] = {"type": "mesh", "vertices": [[0, 0, 0], [0, 0, 0], [0.5, 0.5, 0.5], [1, 1, 1]],
                 "faces": [[0, 1, 2], [0, 2, 3], [1, 1, 1]], "bsdf": {"type": "diffuse"}}
    scene = _load(d)
    # ... and injected rows the renderer must survive: zero area, collinear, a 1e-7 sliver, NaN and
    # zero corner normals, an emissive zero-area triangle.
    p = [[0.1, 0.1, 0.1]] * 3
    col = [[-0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]
    sliver = [[-0.9, -0.5, -0.9], [0.9, -0.5, -0.9], [0.0, -0.5 + 1e-7, -0.9]]
    tri_ok = [[-0.2, -0.9, 0.2], [0.2, -0.9, 0.2], [0.0, -0.9, -0.2]]
    normals = torch.zeros(5, 3, 3)
    normals[:3, :, 1] = 1.0
    normals[3] = float("nan")       # NaN corner normals: interaction falls back to the face normal
    normals[4] = 0.0                # zero corner normals: same
    emission = [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]
    scene = _append_triangles(scene, [p, col, sliver, tri_ok, [[0.3, -0.95, 0.3], [0.6, -0.95, 0.3], [0.45, -0.95, 0.0]]],
                              normals=normals, emission=emission)
    scene = _append_triangles(scene, [[[0, 0.95, 0], [0, 0.95, 0], [0, 0.95, 0]]], emission=[[50.0, 50.0, 50.0]])
    return Case("degenerate_tris", scene, 50.0, None,
                note="no bound: the injected triangles use the first material, whose albedo is not tracked")


def case_zero_area_light(w, h):
    scene = _load(_box(w, h))
    z = [[0.0, 0.9, 0.0], [0.1, 0.9, 0.0], [0.2, 0.9, 0.0]]   # collinear: zero area, radiance 1e4
    scene = _append_triangles(scene, [z, z[::-1]], emission=[[1e4] * 3] * 2)
    return Case("zero_area_light", scene, 1e4, None, note="Le_max counts the zero-area emitter (never visible)")


def case_bright_dim_lights(w, h):
    d = _box(w, h)
    d["light"]["to_world"] = (translate([0, 0.99, 0.01]) @ scale([0.023, 0.019, 0.019])
                              @ np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]])).tolist()
    d["light"]["emitter"]["radiance"]["value"] = [v * 100.0 for v in d["light"]["emitter"]["radiance"]["value"]]
    d["dim_light"] = {"type": "rectangle", "to_world": (translate([0, 0.2, -0.99]) @ scale([0.6, 0.4, 1.0])).tolist(),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [0.57, 0.4, 0.13]}}}
    # 1700 / 0.57 = 3000: the small light is 3000 x brighter per unit area than the large one.
    return Case("bright_dim_lights", _load(d), 1700.0, CORNELL_ALBEDO_MAX)


def case_near_mirror(w, h):
    d = _box(w, h)
    d["tall_box"]["bsdf"] = {"type": "twosided", "bsdf": {"type": "roughconductor", "distribution": "ggx", "alpha": 1e-4}}
    d["floor"]["bsdf"] = {"type": "twosided", "bsdf": {"type": "roughplastic", "alpha": 1e-4, "distribution": "ggx"}}
    return Case("near_mirror", _load(d), CORNELL_LE_MAX, None)


def case_camera_inside(w, h):
    d = _box(w, h)
    d["sensor"]["to_world"] = look_at([-0.33, -0.4, -0.28], [0, -0.4, 1], [0, 1, 0]).tolist()
    return Case("camera_inside", _load(d), CORNELL_LE_MAX, CORNELL_ALBEDO_MAX, note="expects a black image")


def case_camera_on_surface(w, h, near_clip=None):
    d = _box(w, h)
    d["sensor"]["to_world"] = look_at([-0.6, -1.0, 0.9], [0, -0.3, -1], [0, 1, 0]).tolist()   # eye on the floor plane
    if near_clip is None:   # Mitsuba's near clip (0.01): the rays start above the floor
        return Case("camera_on_surface", _load(d), CORNELL_LE_MAX, CORNELL_ALBEDO_MAX)
    d["sensor"]["near_clip"] = near_clip   # 0: primary rays start exactly on the floor and hit it at t = 0
    return Case("camera_on_surface_noclip", _load(d), CORNELL_LE_MAX, CORNELL_ALBEDO_MAX,
                note="near_clip 0: every ray hits the floor at the eye (black in every method)")


def case_z_fighting(w, h):
    d = _box(w, h)
    d["back_twin"] = copy.deepcopy(d["back"])
    d["back_twin"]["bsdf"] = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.1, 0.2, 0.6]}}}
    d["short_box_twin"] = copy.deepcopy(d["short_box"])
    return Case("z_fighting", _load(d), CORNELL_LE_MAX, CORNELL_ALBEDO_MAX)


def case_black(w, h):
    d = _box(w, h)
    del d["light"]["emitter"]
    return Case("black", _load(d), 0.0, CORNELL_ALBEDO_MAX, note="expects exactly 0")


def _scaled_light(w, h, k):
    d = _box(w, h)
    d["light"]["emitter"]["radiance"]["value"] = [v * k for v in d["light"]["emitter"]["radiance"]["value"]]
    return _load(d)


def case_huge_radiance(w, h):
    return Case("huge_radiance", _scaled_light(w, h, 1e30), CORNELL_LE_MAX * 1e30, CORNELL_ALBEDO_MAX)


def case_tiny_radiance(w, h):
    return Case("tiny_radiance", _scaled_light(w, h, 1e-30), CORNELL_LE_MAX * 1e-30, CORNELL_ALBEDO_MAX)


def case_overflow_radiance(w, h):
    d = _box(w, h)
    for k in ("floor", "ceiling"):
        d[k]["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": [1.5e38] * 3}}
    return Case("overflow_radiance", _load(d), 1.5e38, None,
                note="at the edge of float32: saturated weight sums are counted; no bias test")


def case_res_1x1(w, h):
    return Case("res_1x1", _load(_box(1, 1)), CORNELL_LE_MAX, CORNELL_ALBEDO_MAX)


def case_res_1x4096(w, h):
    d = _box(1, 4096)
    d["sensor"]["fov_axis"] = "y"   # with fov along x the 4096 rows span ~180 degrees and all miss the box
    return Case("res_1x4096", _load(d), CORNELL_LE_MAX, CORNELL_ALBEDO_MAX)


def case_nan_texture(w, h):
    d = _box(w, h)
    tex = np.full((4, 4, 3), 0.5, dtype=np.float32)
    tex[1, 2, 0] = np.nan
    d["back"]["bsdf"] = {"type": "diffuse", "reflectance": {"type": "bitmap", "data": tex}}
    return _expect_scene_error("nan_texture", d)


def case_nan_vertex(w, h):
    d = _box(w, h)
    d["bad_mesh"] = {"type": "mesh", "vertices": [[0, 0, 0], [1, float("nan"), 0], [0, 1, 0]], "faces": [[0, 1, 2]]}
    return _expect_scene_error("nan_vertex", d)


def _expect_scene_error(name, d):
    try:
        _load(d)
    except trc.SceneError as e:
        return Case(name, None, load_error=str(e).splitlines()[0])
    return Case(name, None, load_error="NOT REJECTED")


CASES = {
    "degenerate_tris": case_degenerate_tris, "zero_area_light": case_zero_area_light,
    "bright_dim_lights": case_bright_dim_lights, "near_mirror": case_near_mirror,
    "camera_inside": case_camera_inside, "camera_on_surface": case_camera_on_surface,
    "camera_on_surface_noclip": lambda w, h: case_camera_on_surface(w, h, near_clip=0.0), "z_fighting": case_z_fighting,
    "black": case_black, "huge_radiance": case_huge_radiance, "overflow_radiance": case_overflow_radiance,
    "tiny_radiance": case_tiny_radiance, "res_1x1": case_res_1x1, "res_1x4096": case_res_1x4096,
    "nan_texture": case_nan_texture, "nan_vertex": case_nan_vertex,
}


# ---- statistics ----------------------------------------------------------------------------------
def block_se(x: np.ndarray, blocks: int = 8) -> float:
    """Standard error of the mean of a correlated series ``x`` (T,) from ``blocks`` batch means."""
    x = np.asarray(x, dtype=np.float64)
    T = x.size
    b = max(1, min(blocks, T))
    if b < 2:
        return float("nan")
    L = T // b
    means = x[: b * L].reshape(b, L).mean(1)
    return float(means.std(ddof=1) / math.sqrt(b))


def autocorr_time(x: np.ndarray, c: float = 5.0) -> float:
    """Integrated autocorrelation time tau = 1 + 2 sum_k rho_k of a series ``x`` (T,), with Sokal's
    automatic window (the smallest W with W >= c tau(W)). 1 for an uncorrelated series."""
    x = np.asarray(x, dtype=np.float64) - np.mean(x)
    T = x.size
    var = float(x @ x) / T
    if T < 4 or var == 0.0:
        return 1.0
    f = np.fft.rfft(x, n=2 * T)
    acf = np.fft.irfft(f * np.conj(f))[:T] / (var * T)
    tau = 1.0
    for W in range(1, T):
        tau = 1.0 + 2.0 * float(acf[1:W + 1].sum())
        if W >= c * tau:
            break
    return max(tau, 1.0)


def correlated_se(x: np.ndarray, tau: float | None = None) -> float:
    """Standard error of the mean of a correlated series: std * sqrt(tau / T)."""
    x = np.asarray(x, dtype=np.float64)
    tau = autocorr_time(x) if tau is None else tau
    return float(x.std(ddof=1) * math.sqrt(tau / x.size)) if x.size > 1 else float("nan")


def nonfinite_pixels(frame) -> int:
    """Pixels with a NaN/Inf in any channel of any layer."""
    return int(sum(int((~torch.isfinite(img)).any(-1).sum()) for img in frame.layers().values()))


def reference_for(scene, method, width, height, max_depth, spp, seed=99):
    md = min(max_depth, 2) if method in DI_ONLY else max_depth
    cfg = trc.RenderConfig(method="pt", width=width, height=height, max_depth=md, seed=seed, aovs=[])
    return trc.render_reference(scene, cfg, spp=spp, passes=min(32, spp))


def z_score(seq_mean: float, seq_se: float, ref) -> float:
    """z of the sequence's image mean against the reference's (combined standard error)."""
    ref_mean = float(ref.color.double().mean())
    ref_se = float(ref.variance.double().sum().sqrt()) / ref.color.numel()   # independent pixels and channels
    if not math.isfinite(ref_se):   # render_reference's float32 variance overflows above ~1e19 radiance
        return None
    se = math.sqrt(seq_se ** 2 + ref_se ** 2)
    if se == 0.0:
        return 0.0 if seq_mean == ref_mean else float("inf")
    return (seq_mean - ref_mean) / se


def render_sequence(scene, method, frames, width=None, height=None, max_depth=3, seed=0, **cfg):
    """Render ``frames`` frames; returns a dict of per-frame image means, non-finite pixels, guards."""
    cfg.setdefault("negative", "keep")   # bias is measured on the raw estimate (the clamp is biased)
    c = trc.RenderConfig(method=method, width=width, height=height, max_depth=max_depth, seed=seed,
                         aovs=["albedo", "normal", "depth"], **cfg)
    r = trc.Renderer(scene, c)
    means, nonfinite, guards, maxima = [], 0, {}, []
    acc = None
    for _ in range(frames):
        f = r.render_frame()
        nonfinite += nonfinite_pixels(f)
        for k, v in f.stats["nonfinite"].items():
            guards[k] = guards.get(k, 0) + int(v)
        x = f.color.double()
        acc = x.clone() if acc is None else acc + x
        means.append(float(x.mean()))
        maxima.append(float(x.max()))
    return {"means": np.array(means), "nonfinite": nonfinite, "guards": guards, "mean_image": acc / frames,
            "max_pixel": max(maxima), "renderer": r}


def check_emission_bound(scene, method, le_max, width=None, height=None, frames=2, seed=0) -> float:
    """max_depth 1: the largest pixel of every frame over Le_max (must be <= 1)."""
    c = trc.RenderConfig(method=method, width=width, height=height, max_depth=1, seed=seed, aovs=[])
    r = trc.Renderer(scene, c)
    worst = 0.0
    for _ in range(frames):
        m = float(r.render_frame().color.max())
        worst = max(worst, m / le_max if le_max > 0 else (0.0 if m == 0 else float("inf")))
    return worst


def run_case(case: Case, methods, frames, width, height, max_depth, ref_spp, sequences=4) -> list[dict]:
    """``sequences`` independent sequences (seeds 0, 1, ...) of ``frames`` frames per method.

    The bias z uses the spread of the per-sequence means (``sequences - 1`` degrees of freedom):
    frames within a reuse sequence are correlated, sequences are not.
    """
    rows = []
    if case.scene is None:
        return [{"case": case.name, "method": "-", "frames": 0, "nonfinite": 0, "guards": {},
                 "z": None, "note": f"SceneError at load: {case.load_error}"}]
    w = None if case.name.startswith("res_") else width
    h = None if case.name.startswith("res_") else height
    refs = {}
    for m in methods:
        t0 = time.perf_counter()
        seq_means, nonfinite, guards, max_pixel = [], 0, {}, 0.0
        try:
            for sd in range(sequences):
                out = render_sequence(case.scene, m, frames, w, h, max_depth, sd)
                seq_means.append(float(out["means"].mean()))
                nonfinite += out["nonfinite"]
                max_pixel = max(max_pixel, out["max_pixel"])
                for k, v in out["guards"].items():
                    guards[k] = guards.get(k, 0) + v
        except Exception as e:   # a crash is a finding of the stress suite: reported, counted as a failure
            rows.append({"case": case.name, "method": m, "frames": len(seq_means) * frames, "nonfinite": 0,
                         "guards": guards, "z": None, "error": f"{type(e).__name__}: {e}",
                         "note": f"ERROR {type(e).__name__}: {e}"})
            continue
        key = min(max_depth, 2) if m in DI_ONLY else max_depth
        z = None
        if case.name not in ("overflow_radiance",):
            if key not in refs:
                refs[key] = reference_for(case.scene, m, w, h, max_depth, ref_spp)
            x = np.array(seq_means)
            z = z_score(float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size)), refs[key])
            if z is None:
                case.note = "z: reference variance overflows float32 (render_reference)"
        bound = None
        if case.le_max is not None:
            bound = check_emission_bound(case.scene, m, case.le_max, w, h)
        rows.append({"case": case.name, "method": m, "frames": frames * sequences, "nonfinite": nonfinite,
                     "guards": {k: v for k, v in guards.items() if v}, "z": z,
                     "emission_bound_ratio": bound, "max_pixel": max_pixel,
                     "seconds": time.perf_counter() - t0, "note": case.note})
    return rows


# ---- long sequences --------------------------------------------------------------------------------
def long_sequence(method, frames, width=8, height=8, max_depth=3, ref_spp=4096, seed=0):
    """A long static sequence of the diffuse Cornell box: bias, drift, M cap and CV centre weight.

    Standard errors of the correlated frame means: std * sqrt(tau / T) with the integrated
    autocorrelation time tau of the whole sequence (:func:`autocorr_time`; batch means with only a
    few blocks of ~tau frames are too noisy at CI lengths). Returns ``z`` (sequence mean vs
    reference), ``z_drift`` (late half vs early half, the first ``warmup`` = H frames, while M
    grows, excluded), ``tau``, ``M_max`` per frame (max over
    pixels, the reservoir confidence, which must stay at or below the cap ``(1 + H)(1 + N)``), and the
    CV centre weights of the last frames (must sit at the fixed point of the recursion).
    """
    scene = trc.scenes.cornell_box("diffuse", width=width, height=height)
    c = trc.RenderConfig(method=method, width=width, height=height, max_depth=max_depth, seed=seed, aovs=[],
                         negative="keep")
    r = trc.Renderer(scene, c)
    means, M_max, centre, nonfinite = [], [], [], 0
    for _ in range(frames):
        f = r.render_frame()
        nonfinite += nonfinite_pixels(f)
        means.append(float(f.color.double().mean()))
        st = r._pt_state if r._pt_state is not None else r._di_state
        if st is not None:
            M_max.append(float(st.reservoir.M.max()))
        if "restir_pt.center_weight" in f.stats:
            centre.append(list(f.stats["restir_pt.center_weight"]))
    x = np.array(means)
    ref = reference_for(scene, method, width, height, max_depth, ref_spp)
    tau = autocorr_time(x)
    z = z_score(float(x.mean()), correlated_se(x, tau), ref)
    s = c.pt_reuse if method not in ("pt",) + DI_ONLY else c.di
    warm = min(int(s.history), frames // 4)
    mid = warm + (frames - warm) // 2
    a, b = x[warm:mid], x[mid:]
    se_d = math.sqrt(correlated_se(a, tau) ** 2 + correlated_se(b, tau) ** 2)
    z_drift = float((b.mean() - a.mean()) / se_d) if se_d > 0 else 0.0
    cap = (1.0 + s.history) * (1.0 + s.neighbors)
    return {"method": method, "frames": frames, "z": z, "z_drift": z_drift, "tau": tau, "M_max": M_max, "M_cap": cap,
            "centre_weight_last": centre[-5:] if centre else None, "nonfinite": nonfinite,
            "mean": float(x.mean()), "ref_mean": float(ref.color.double().mean())}


# ---- output -------------------------------------------------------------------------------------------
def _fmt_guards(g: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(g.items())) or "-"


def markdown(rows: list[dict], long_rows: list[dict]) -> str:
    out = ["| case | method | frames | non-finite | guard counters | bias z | max_depth-1 pixel / Le_max | note |",
           "|---|---|---:|---:|---|---:|---:|---|"]
    for r in rows:
        z = "-" if r.get("z") is None else f"{r['z']:+.2f}"
        b = r.get("emission_bound_ratio")
        out.append(f"| {r['case']} | {r['method']} | {r['frames']} | {r['nonfinite']} | {_fmt_guards(r['guards'])} | "
                   f"{z} | {'-' if b is None else f'{b:.3f}'} | {r.get('note', '')} |")
    if long_rows:
        out += ["", "| long sequence | frames | non-finite | bias z | drift z (late - early) | tau (frames) | max M / cap | centre weight (last) |",
                "|---|---:|---:|---:|---:|---:|---:|---|"]
        for r in long_rows:
            cw = "-" if not r["centre_weight_last"] else f"{r['centre_weight_last'][-1][-1]:.6f}"
            mm = max(r["M_max"]) if r["M_max"] else float("nan")
            out.append(f"| {r['method']} | {r['frames']} | {r['nonfinite']} | {r['z']:+.2f} | {r['z_drift']:+.2f} | "
                       f"{r['tau']:.1f} | {mm:.1f} / {r['M_cap']:.0f} | {cw} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--full", action="store_true", help="16x16, 32 frames, 10,000-frame sequences for restir_pt and restcv")
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--frames", type=int, default=None, help="frames per sequence")
    ap.add_argument("--sequences", type=int, default=None, help="independent sequences per case and method")
    ap.add_argument("--long-frames", type=int, default=None, help="frames of the long sequences (0: skip)")
    ap.add_argument("--max-depth", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="folder for stress.md and stress.json")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    size = 16 if args.full else 8
    frames = args.frames or (32 if args.full else 8)
    long_frames = args.long_frames if args.long_frames is not None else (10_000 if args.full else 0)
    rows = []
    for name in args.cases:
        case = CASES[name](size, size)
        seqs = args.sequences or (8 if args.full else 4)
        for r in run_case(case, args.methods, frames, size, size, args.max_depth, ref_spp=1024 if args.full else 256,
                          sequences=seqs):
            rows.append(r)
            print(f"{r['case']:18s} {r['method']:10s} frames={r['frames']:3d} nonfinite={r['nonfinite']} "
                  f"z={'-' if r.get('z') is None else format(r['z'], '+.2f')} guards={_fmt_guards(r['guards'])} "
                  f"{r.get('note', '')}", flush=True)
    long_rows = []
    if long_frames:
        for m in ("restir_pt", "restcv"):
            t0 = time.perf_counter()
            lr = long_sequence(m, long_frames, width=16 if args.full else 8, height=16 if args.full else 8,
                               max_depth=args.max_depth, ref_spp=16384 if args.full else 4096)
            lr["seconds"] = time.perf_counter() - t0
            long_rows.append(lr)
            print(f"long {m}: frames={long_frames} z={lr['z']:+.2f} drift={lr['z_drift']:+.2f} "
                  f"M_max={max(lr['M_max']):.1f}/{lr['M_cap']:.0f} nonfinite={lr['nonfinite']} ({lr['seconds']:.0f} s)",
                  flush=True)
    md = markdown(rows, long_rows)
    print(md)
    if args.out is not None:
        from torch_restcv.io import atomic_write

        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write(args.out / "stress.md", lambda p: p.write_text(md))
        for lr in long_rows:
            lr["M_max"] = [max(lr["M_max"])] if lr["M_max"] else []
        text = json.dumps({"rows": rows, "long": long_rows}, indent=1, default=float)
        atomic_write(args.out / "stress.json", lambda p: p.write_text(text))
    bad = [r for r in rows if r["nonfinite"] or r.get("error") or "NOT REJECTED" in r.get("note", "")]
    bad += [r for r in long_rows if r["nonfinite"]]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
