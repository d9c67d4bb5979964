"""The bench suite (torch_restcv.bench, ``torch-restcv bench``): outputs, metric sanity, timings, config
errors, the reference cache, equal-time interpolation, the generated emitter grid and the chromatic box."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import numpy as np
import torch
import yaml

import torch_restcv as trc
from torch_restcv.bench import load_bench_config, run_bench
from torch_restcv.bench.measure import interp_log_log, log_log_slope
from torch_restcv.bench.run import emitter_grid_dict, equal_time_rows
from torch_restcv.testing.checkout import REPO, SHARED_SCENES, missing_shared

TINY = {
    "description": "test: cornell box 16x16",
    "seed": 3,
    "defaults": {"resolution": 16, "max_depth": 4, "frames": 2, "warmup": 1},
    "reference": {"spp": 256},
    "mitsuba": {"enabled": True, "repeats": 1, "spp": [1]},
    "entries": [{"scene": "builtin:cornell_box", "label": "cb",
                 "methods": [{"method": "pt", "spp": [1, 16]}, {"method": "restir_pt"}]}],
    "scaling": {"frames": 1, "warmup": 0, "max_depth": 2,
                "resolution": {"sizes": [8, 16]}, "emitters": {"counts": [1, 4], "resolution": 8}},
    "quick": {"resolution": 16, "frames": 1, "warmup": 1, "reference_spp": 64, "max_spp": 4},
}


def _write(tmp_path: Path, data: dict, name: str = "tiny.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    cfg = _write(tmp, dict(TINY, reference=dict(TINY["reference"], cache_dir=str(tmp / "refcache"))))
    res = run_bench(cfg, out_dir=tmp / "out", quiet=True)
    return cfg, tmp, res


def test_outputs_exist_and_parse(tiny_run):
    cfg, tmp, res = tiny_run
    out = tmp / "out"
    data = json.loads((out / "results.json").read_text())
    assert data["name"] == "tiny" and data["machine"]["cores"] >= 1 and data["machine"]["torch"] == torch.__version__
    assert "git" in data["machine"]
    with open(out / "series.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["label"], int(r["spp"])) for r in rows] == [("pt", 1), ("pt", 16), ("restir_pt", 1)]
    assert all(float(r["ms_median"]) > 0 and float(r["relmse"]) > 0 for r in rows)
    with open(out / "equal_time.csv") as f:
        eq = list(csv.DictReader(f))
    assert [r["label"] for r in eq] == ["restir_pt"] and float(eq[0]["ms"]) > 0 and float(eq[0]["relmse"]) > 0
    # pt's error at restir_pt's time, unless that time is more than 2x beyond pt's curve (flagged), or
    # timing noise on these tiny frames folded pt's curve (running-max times) into a single point.
    pt_ms = np.maximum.accumulate([float(r["ms_median"]) for r in rows if r["label"] == "pt"])
    if len(set(pt_ms.tolist())) < 2:
        assert eq[0]["pt_relmse"] == ""
    else:
        assert float(eq[0]["pt_relmse"]) > 0 if eq[0]["pt_relmse"] else eq[0]["extrapolated"] == "True"
    md = (out / "equal_time.md").read_text()
    assert "| cb | 16x16 | restir_pt |" in md
    assert "## cb" in (out / "report.md").read_text()
    from PIL import Image

    pngs = [Path(p) for p in res["files"]["plots"] + res["files"]["strips"]]
    assert {p.name for p in pngs} >= {"cb_error_vs_time.png", "cb.png", "scaling_resolution.png", "scaling_emitters.png"}
    for p in pngs:
        with Image.open(p) as im:
            im.verify()
            assert im.format == "PNG"
    # Scaling: one point per size / count, a finite slope each.
    sc = data["scaling"]
    assert [p["pixels"] for p in sc["resolution"]["points"]] == [64, 256]
    assert [p["emissive_triangles"] for p in sc["emitters"]["points"]] == [2, 8]
    assert all(math.isfinite(v) for part in sc.values() for v in part["slope"].values())


def test_error_decreases_with_spp(tiny_run):
    # relMSE of the mean of n independent samples falls as 1/n: 16 spp must be far below 1 spp
    # (expected ratio 16; a factor 4 leaves a wide margin for the 2-frame estimate).
    _, _, res = tiny_run
    s = {(x["label"], x["spp"]): x for x in res["entries"][0]["series"]}
    assert s[("pt", 16)]["relmse"] * 4 < s[("pt", 1)]["relmse"]
    assert s[("pt", 16)]["mse"] < s[("pt", 1)]["mse"]
    assert s[("pt", 16)]["flip"] < s[("pt", 1)]["flip"]
    assert s[("pt", 16)]["psnr"] > s[("pt", 1)]["psnr"]


def test_timings_positive_and_stages_within_frame(tiny_run):
    _, _, res = tiny_run
    for s in res["entries"][0]["series"]:
        assert len(s["per_frame"]) == 2
        assert s["rays"] > 0 and 0 < s["embree_share"] < 1 and s["peak_mb"] > 0
        for p in s["per_frame"]:
            assert p["ms"] > 0 and all(v >= 0 for v in p["stages_ms"].values())
            assert sum(p["stages_ms"].values()) <= p["ms"] * (1 + 1e-9) + 1e-6, (s["label"], p)
        assert s["ms"]["min"] <= s["ms"]["median"] <= s["ms"]["max"]
    # Temporal methods are measured after the warm-up: frames 1, 2 (warm-up 1).
    rp = next(s for s in res["entries"][0]["series"] if s["method"] == "restir_pt")
    assert [p["frame"] for p in rp["per_frame"]] == [1, 2]


def test_mitsuba_baseline_row_or_reason(tiny_run):
    _, _, res = tiny_run
    assert res["entries"][0]["series"][0]["relmse"] > 0  # a lit scene, measured
    mi = res["entries"][0]["mitsuba"]
    if "skipped" in mi:
        assert mi["skipped"]  # a recorded reason
        return
    (row,) = mi["rows"]
    assert row["spp"] == 1 and row["mitsuba_ms"] > 0 and row["ours_ms"] > 0 and row["mitsuba_relmse"] > 0


def test_reference_cache_hit_on_second_run(tiny_run, tmp_path):
    cfg, tmp, res = tiny_run
    assert res["reference_cache"]["misses"] >= 1
    # Same scene and settings, fewer methods, no Mitsuba: the reference comes from the cache.
    res2 = run_bench(cfg, overrides=["entries.0.methods=[{method: pt, spp: [1]}]", "scaling=null"],
                     out_dir=tmp_path / "again", mitsuba=False, quiet=True)
    assert res2["reference_cache"] == {"dir": res["reference_cache"]["dir"], "hits": 1, "misses": 0}
    assert res2["entries"][0]["reference"]["cached"] is True
    # The cached reference is the same image: the same series' error is close to the first run's.
    a = next(s for s in res["entries"][0]["series"] if s["spp"] == 1 and s["method"] == "pt")
    b = res2["entries"][0]["series"][0]
    assert b["relmse"] == pytest.approx(a["relmse"], rel=1e-6)


@pytest.mark.parametrize("override, field", [
    ("entries.0.methods.0.render.pt_reuse.pattern=bogus", "entries.0.methods.0.render.pt_reuse.pattern"),
    ("entries.0.methods.1.method=nope", "entries.0.methods.1.method"),
    ("entries.0.frames=0", "entries.0.frames"),
    ("entries.0.scene=missing/scene.xml", "entries.0.scene"),
    ("entries.0.scene=builtin:cornell_box:bogus", "entries.0.scene"),
    ("defaults.typo=1", "defaults.typo"),
    ("entries.0.methods.1.spp=[1,2]", "entries.0.methods.1.spp"),
    ("scaling.resolution.sizes=[64]", "scaling.resolution.sizes"),
])
def test_bad_config_names_the_field(tmp_path, override, field):
    cfg = _write(tmp_path, TINY)
    with pytest.raises(trc.ConfigError) as e:
        load_bench_config(cfg, [override])
    assert field in str(e.value) and str(cfg) in str(e.value)


def test_cli_quick_and_errors(tmp_path, capsys):
    from torch_restcv.cli import main

    data = dict(TINY, entries=[dict(TINY["entries"][0], methods=[{"method": "pt", "spp": [1, 2, 64]}])], scaling=None,
                reference={"spp": 4096, "cache_dir": str(tmp_path / "rc")})
    cfg = _write(tmp_path, data)
    assert main(["bench", str(cfg), "--quick", "--no-mitsuba", "-q", "--out", str(tmp_path / "o")]) == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["quick"] is True and "mitsuba" not in res["entries"][0]
    # --quick applied the file's caps: spp <= 4, 1 frame, 64-spp reference.
    assert [s["spp"] for s in res["entries"][0]["series"]] == [1, 2]
    assert res["entries"][0]["frames"] == 1 and res["entries"][0]["reference"]["spp"] == 64
    assert main(["bench", str(cfg), "--set", "entries.0.max_depth=0", "-q"]) == 2
    assert "entries.0.max_depth" in capsys.readouterr().err


@pytest.mark.parametrize("preset", sorted(p.name for p in (REPO / "configs" / "bench").glob("*.yaml")))
def test_presets_validate(preset):
    # Every shipped preset parses (scenes exist, every RenderConfig override is valid); --quick too.
    p = REPO / "configs" / "bench" / preset
    if ("/shared/" in p.read_text() or "../../../shared" in p.read_text()) and not SHARED_SCENES.is_dir():
        missing_shared(f"the shared scenes of {preset}")
    for quick in (False, True):
        b = load_bench_config(p, quick=quick)
        assert b.entries or b.scaling is not None


def test_quick_preset_settings():
    q = load_bench_config(REPO / "configs" / "bench" / "quick.yaml")
    assert q.defaults.resolution == 64 and q.entries[0].methods[0].spp == [1, 2, 4, 8, 16]


def test_interp_and_slope_on_a_power_law():
    xs = [10.0, 20.0, 40.0, 80.0]
    ys = [3.0 / x for x in xs]  # error ~ 1 / time
    assert log_log_slope(xs, ys) == pytest.approx(-1.0)
    v, extrap = interp_log_log(xs, ys, 30.0)
    assert v == pytest.approx(0.1) and not extrap
    v, extrap = interp_log_log(xs, ys, 150.0)   # extended along the end segment, flagged
    assert v == pytest.approx(3.0 / 150) and extrap
    assert interp_log_log(xs, ys, 1000.0) == (None, True)   # > 2x beyond the curve: no guess
    assert interp_log_log(xs[:1], ys[:1], 30.0) == (None, False)
    assert log_log_slope([1.0, 1.0], [2.0, 3.0]) is None


def test_equal_time_rows():
    def s(label, method, spp, ms, err):
        return {"scene": "x", "label": label, "method": method, "spp": spp, "ms": {"median": ms}, "relmse": err}

    series = [s("pt", "pt", 1, 10.0, 0.4), s("pt", "pt", 4, 40.0, 0.1), s("restir_pt", "restir_pt", 1, 20.0, 0.05),
              s("restcv", "restcv", 1, 30.0, 0.02)]
    rows = {r["label"]: r for r in equal_time_rows(series)}
    assert rows["restir_pt"]["pt_relmse"] == pytest.approx(0.2)   # 4 / 20 on the 1/t line
    assert rows["restir_pt"]["ratio"] == pytest.approx(4.0)
    assert rows["restcv"]["vs_restir_pt"] == pytest.approx(1.5)
    assert set(rows) == {"restir_pt", "restcv"}
    # Timing noise (pt 2 spp measured faster than 1 spp) must not fold pt's curve back on itself.
    noisy = [s("pt", "pt", 1, 12.0, 0.4), s("pt", "pt", 2, 10.0, 0.2), s("pt", "pt", 4, 40.0, 0.1),
             s("restir_pt", "restir_pt", 1, 20.0, 0.05)]
    (row,) = equal_time_rows(noisy)
    assert 0.1 < row["pt_relmse"] < 0.2 and not row["extrapolated"]


def test_emitter_grid_scene():
    for n in (1, 10):
        sc = trc.load_scene(emitter_grid_dict(n, 16, 16))
        assert sc.features().num_emissive_triangles == 2 * n
        em = sc.emission.amax(1) > 0
        v = sc.vertices[em].double()
        assert (torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])[:, 1] < 0).all()  # facing the floor
        f = trc.Renderer(sc, trc.RenderConfig(spp=2, max_depth=2, aovs=[])).render_frame()
        assert torch.isfinite(f.color).all() and float(f.color.mean()) > 0


def test_chromatic_cornell_box_loads_and_renders():
    sc = trc.scenes.cornell_box("chromatic", width=16, height=16)
    em = sc.emission.amax(1) > 0
    assert int(em.sum()) == 4  # two rectangles
    rad = torch.unique(sc.emission[em], dim=0)
    assert rad.shape[0] == 2
    # One saturated red and one saturated blue light.
    assert any(r[0] > 10 * max(r[1], r[2]) for r in rad) and any(r[2] > 10 * max(r[0], r[1]) for r in rad)
    f = trc.render_reference(sc, trc.RenderConfig(width=16, height=16, max_depth=4), spp=64)
    c = f.color.mean((0, 1))
    assert torch.isfinite(f.color).all() and c[0] > 3 * c[1] and c[2] > 3 * c[1]
    assert trc.load_scene(trc.scenes.cornell_box_dict("chromatic")).num_triangles == sc.num_triangles
    with pytest.raises(ValueError, match="chromatic"):
        trc.scenes.cornell_box("nope")


def test_overrides_index_lists(tmp_path):
    cfg = _write(tmp_path, dict(TINY, entries=[TINY["entries"][0], dict(TINY["entries"][0], label="cb2")]))
    b = load_bench_config(cfg, ["entries.1.frames=7", "entries.*.resolution=[8, 4]", "entries.0.methods.0.spp=[2]"])
    assert [e.frames for e in b.entries] == [None, 7]
    assert [e.resolution for e in b.entries] == [(8, 4), (8, 4)]
    assert b.entries[0].methods[0].spp == [2] and b.entries[1].methods[0].spp == [1, 16]
    with pytest.raises(trc.ConfigError, match="entries.5.frames"):
        load_bench_config(cfg, ["entries.5.frames=1"])


def test_flip_and_ssim_metrics():
    from torch_restcv.metrics import flip, ssim

    g = torch.Generator().manual_seed(0)
    ref = torch.rand(24, 24, 3, generator=g) * 2.0
    small = (ref * (1 + 0.05 * torch.randn(ref.shape, generator=g))).clamp_min(0)
    large = (ref * (1 + 0.5 * torch.randn(ref.shape, generator=g))).clamp_min(0)
    assert flip(ref, ref) == 0.0 and ssim(ref, ref) == pytest.approx(1.0)
    assert 0 < flip(small, ref) < flip(large, ref) <= 1
    assert ssim(large, ref) < ssim(small, ref) < 1
    bad = large.clone()
    bad[0, 0] = float("nan")
    bad[1, 1] = -5.0
    assert math.isfinite(flip(bad, ref))  # non-finite and negative values do not poison the mean
    with pytest.raises(ValueError, match="shape"):
        flip(ref[:, :, :2], ref)
    # An all-black reference (FLIP's own exposure search would abort the process).
    black = torch.zeros_like(ref)
    assert flip(black, black) == 0.0 and 0 < flip(ref, black) <= 1


def test_mitsuba_skipped_with_a_reason_for_non_xml_scenes(tmp_path):
    (tmp_path / "box.yaml").write_text(yaml.safe_dump({
        "camera": {"origin": [0, 0, 3], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 40, "width": 8, "height": 8},
        "shapes": [{"type": "rectangle"},
                   {"type": "rectangle", "emitter": {"radiance": [2, 2, 2]},
                    "transform": [{"scale": 0.2}, {"rotate": {"axis": [1, 0, 0], "angle": 180}}, {"translate": [0, 0, 1]}]}]}))
    data = {"defaults": {"resolution": 8, "max_depth": 3, "frames": 1, "warmup": 0},
            "reference": {"spp": 16, "cache_dir": str(tmp_path / "rc")}, "mitsuba": {"enabled": True, "repeats": 1},
            "entries": [{"scene": "box.yaml", "methods": [{"method": "pt", "spp": [1]}]}]}
    res = run_bench(_write(tmp_path, data), out_dir=tmp_path / "o", quiet=True)
    assert res["entries"][0]["series"][0]["relmse"] > 0  # a lit scene, measured
    mi = res["entries"][0]["mitsuba"]
    assert "skipped" in mi and ("XML" in mi["skipped"] or "Mitsuba" in mi["skipped"] or "mitsuba" in mi["skipped"])
    assert "skipped" in (tmp_path / "o" / "report.md").read_text()
