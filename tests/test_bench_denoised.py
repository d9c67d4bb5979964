"""The bench's denoised equal-time table (torch_restcv/bench/denoised.py, the ``denoise`` section): its arithmetic on
known errors and times, the torch denoiser's held-out split (no evaluated frame, seed or view in training) and a tiny
end-to-end run with the table, the plot and the strip."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch
import yaml

import torch_restcv as trc
from torch_restcv.bench import load_bench_config, run_bench
from torch_restcv.bench.config import method_runs
from torch_restcv.bench.denoised import (aux_buffers, denoised_rows, digest, pose_yaws, train_denoiser, training_set,
                                         yawed_camera)
from torch_restcv.bench.measure import measure_series

from torch_restcv.testing.checkout import REPO

TINY = {
    "description": "test: denoised table, cornell box 16x16",
    "seed": 5,
    "torch_threads": 1,
    "defaults": {"resolution": 16, "max_depth": 4, "frames": 2, "warmup": 1},
    "reference": {"spp": 64},
    "mitsuba": {"enabled": False},
    "denoise": {"poses": 2, "train_frames": 1, "reference_spp": 16, "epochs": 2, "batch": 2},
    "entries": [{"scene": "builtin:cornell_box", "label": "cb",
                 "methods": [{"method": "pt", "spp": [1, 4]}, {"method": "restir_pt"}, {"method": "restcv"}]}],
}


def _write(tmp_path: Path, data: dict, name: str = "tiny_dn.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def _s(label, method, spp, ms, noisy, dn, flip=None, dflip=None):
    return {"scene": "x", "label": label, "method": method, "spp": spp, "ms": {"median": ms}, "relmse": noisy,
            "flip": flip, "denoised": {"oidn": {"relmse": dn, "flip": dflip, "ms": 1.5}}}


def test_denoised_rows_arithmetic():
    # pt: denoised relMSE 0.04 at 10 ms, 0.01 at 40 ms (a 1/t line); FLIP 0.2 -> 0.1 (a 1/sqrt(t) line).
    series = [_s("pt", "pt", 1, 10.0, 0.4, 0.04, 0.5, 0.2), _s("pt", "pt", 4, 40.0, 0.1, 0.01, 0.3, 0.1),
              _s("restcv", "restcv", 1, 20.0, 0.05, 0.005, 0.25, 0.1),
              _s("restir_pt", "restir_pt", 1, 80.0, 0.05, 0.02, 0.25, 0.1)]
    rows = {r["label"]: r for r in denoised_rows(series, "oidn")}
    assert set(rows) == {"restcv", "restir_pt"}
    r = rows["restcv"]
    assert r["denoiser"] == "oidn" and r["ms"] == 20.0 and r["relmse"] == 0.005
    assert r["pt_relmse"] == pytest.approx(0.02)            # 0.04 * 10 / 20
    assert r["ratio"] == pytest.approx(4.0)                 # 0.02 / 0.005: the denoised restcv wins 4x
    assert not r["extrapolated"]
    assert r["pt_flip"] == pytest.approx(0.2 / math.sqrt(2.0))
    assert r["flip_ratio"] == pytest.approx(math.sqrt(2.0))
    # The noisy table's numbers beside it: pt's noisy relMSE at 20 ms is 0.2, over 0.05.
    assert r["noisy_relmse"] == 0.05 and r["noisy_ratio"] == pytest.approx(4.0)
    assert r["denoise_ms"] == 1.5
    # 80 ms is 2x beyond pt's last point: extrapolated along the end segment (0.01 * 40 / 80), flagged.
    r = rows["restir_pt"]
    assert r["extrapolated"] and r["pt_relmse"] == pytest.approx(0.005) and r["ratio"] == pytest.approx(0.25)
    # A denoiser a series lacks gives no row; a method faster than half pt's fastest frame: no guess.
    assert denoised_rows(series, "torch") == []
    fast = series[:2] + [_s("fast", "restcv", 1, 4.0, 0.1, 0.01)]
    (row,) = denoised_rows(fast, "oidn")
    assert row["pt_relmse"] is None and row["ratio"] is None and row["extrapolated"]


def test_yawed_camera_and_poses():
    cam = trc.scenes.cornell_box(width=8, height=8).camera
    same = yawed_camera(cam, 0.0)
    torch.testing.assert_close(same.to_world, cam.to_world)
    turned = yawed_camera(cam, 90.0)
    m0, m1 = cam.to_world.double(), turned.to_world.double()
    torch.testing.assert_close(m1[:3, 3], m0[:3, 3])                  # the camera stays where it is
    torch.testing.assert_close(m1[:3, 1], m0[:3, 1])                  # ... and keeps its up axis
    torch.testing.assert_close(m1[:3, 2], m0[:3, 0], atol=1e-12, rtol=0)   # forward turned onto the old x axis
    ys = pose_yaws(4, 6.0)
    assert ys == [6.0, -6.0, 12.0, -12.0] and 0.0 not in ys


def test_held_out_split_has_no_evaluated_frame(tmp_path):
    """The training set: other camera poses, other seeds, and no image bit-identical to an evaluated frame."""
    bench = load_bench_config(_write(tmp_path, TINY))
    scene = trc.scenes.cornell_box(width=16, height=16)
    runs = method_runs(bench, 0, 16, 16)
    warmup = bench.defaults.warmup
    evaluated, eval_aux = [], aux_buffers(scene, runs[0].cfg)
    for run in runs:   # the frames the bench measures (and denoises): the scene camera, the bench seed
        keep: list = []
        measure_series(scene, run.cfg, 2, 0 if run.method == "pt" else warmup, None, [], keep=keep)
        assert len(keep) == 2
        evaluated += keep
    poses_seen = []

    def reference_of(ps, yaw):
        poses_seen.append((yaw, ps.camera.to_world.clone()))
        return trc.render_reference(ps, runs[0].cfg.model_copy(update={"method": "pt"}), spp=8).color, {"cached": False}

    ts = training_set(scene, runs, bench.denoise, warmup, reference_of)
    assert len(ts.x) == len(runs) * bench.denoise.poses * bench.denoise.train_frames
    eval_seeds = {int(r.cfg.seed) for r in runs}
    assert eval_seeds == {5}
    for m in ts.meta:
        assert m["seed"] not in eval_seeds and m["yaw_degrees"] != 0.0
    assert not set(ts.digests) & {digest(c) for c in evaluated}
    # Every training pose is a different view: its camera and its auxiliary buffers differ from the evaluated ones.
    assert [y for y, _ in poses_seen] == pose_yaws(bench.denoise.poses, bench.denoise.pose_degrees)
    for yaw, m in poses_seen:
        assert not torch.allclose(m, scene.camera.to_world)
    assert all(not torch.equal(x[6:9], (eval_aux["normal"] * 0.5 + 0.5).permute(2, 0, 1)) for x in ts.x)
    # The targets are the poses' references, not the evaluated view's.
    model, losses = train_denoiser(ts, bench.denoise, seed=0)
    assert len(losses) == bench.denoise.epochs and all(math.isfinite(v) for v in losses)
    assert not model.training


@pytest.fixture(scope="module")
def tiny_denoised_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench_dn")
    cfg = _write(tmp, dict(TINY, reference=dict(TINY["reference"], cache_dir=str(tmp / "refcache"))))
    return cfg, tmp, run_bench(cfg, out_dir=tmp / "out", quiet=True)


def test_end_to_end_denoised_table(tiny_denoised_run):
    pytest.importorskip("flip_evaluator")
    cfg, tmp, res = tiny_denoised_run
    e = res["entries"][0]
    dn = e["denoised"]
    want = ["oidn", "torch"] if _has_pyoidn() else ["torch"]
    assert dn["denoisers"] == want
    for d in want:
        rows = {r["label"]: r for r in dn["rows"][d]}
        assert set(rows) == {"restir_pt", "restcv"}
        for r in rows.values():
            assert r["relmse"] > 0 and 0 < r["flip"] < 1 and r["denoise_ms"] > 0
            assert r["noisy_relmse"] == next(s["relmse"] for s in e["series"] if s["label"] == r["label"])
        for s in e["series"]:
            d_s = s["denoised"][d]
            assert len(d_s["per_frame"]) == s["frames"] == 2
            assert d_s["relmse"] == pytest.approx(sum(p["relmse"] for p in d_s["per_frame"]) / 2)
    t = dn["torch_train"]
    assert t["overlap_with_evaluated"] == 0 and t["seed_overlap"] == [] and t["evaluated_seeds"] == [5]
    assert t["images"] == 4 * 2 * 1 and [p["yaw_degrees"] for p in t["poses"]] == [6.0, -6.0]
    out = tmp / "out"
    md = (out / "denoised.md").read_text()
    assert "| cb | 16x16 | torch | restcv |" in md and "bit-identical to an evaluated frame: 0" in md
    assert "Denoised, equal time" in (out / "report.md").read_text()
    assert (out / "denoised.csv").read_text().startswith("scene,")
    assert (out / "plots" / "cb_denoised_vs_time.png").stat().st_size > 1000
    assert (out / "strips" / "cb_denoised.png").stat().st_size > 1000
    assert str(out / "denoised.md") == res["files"]["denoised_md"]


def _has_pyoidn() -> bool:
    try:
        import pyoidn  # noqa: F401
    except ImportError:
        return False
    return True


def test_switches_quick_and_missing_oidn(tmp_path, monkeypatch):
    p = _write(tmp_path, TINY)
    assert load_bench_config(p).denoise.torch is True
    # --quick keeps OIDN and drops the torch denoiser's training renders (unless quick.denoise_torch).
    q = load_bench_config(p, quick=True).denoise
    assert q.oidn is True and q.torch is False
    assert load_bench_config(_write(tmp_path, dict(TINY, quick={"denoise_torch": True}), "q.yaml"), quick=True).denoise.torch
    # Off by default, on from the command line, off again with enabled=false.
    plain = {k: v for k, v in TINY.items() if k != "denoise"}
    assert load_bench_config(_write(tmp_path, plain, "plain.yaml")).denoise is None
    assert load_bench_config(tmp_path / "plain.yaml", ["denoise.oidn=true"]).denoise.torch is True
    with pytest.raises(trc.ConfigError, match="denoise.epoch"):
        load_bench_config(p, ["denoise.epoch=3"])
    res = run_bench(p, ["denoise.enabled=false"], out_dir=tmp_path / "off", quiet=True)
    assert "denoised" not in res["entries"][0] and not (tmp_path / "off" / "denoised.md").exists()
    # Without pyoidn the OIDN column is skipped with the reason, the torch denoiser still runs.
    monkeypatch.setitem(sys.modules, "pyoidn", None)
    res = run_bench(p, ["denoise.epochs=1", "denoise.poses=1"], out_dir=tmp_path / "no_oidn", quiet=True)
    dn = res["entries"][0]["denoised"]
    assert dn["denoisers"] == ["torch"] and "pyoidn" in dn["skipped"]["oidn"]
    assert "oidn skipped: pyoidn not installed" in (tmp_path / "no_oidn" / "report.md").read_text()


def test_denoised_preset_validates():
    b = load_bench_config(REPO / "configs" / "bench" / "denoised.yaml")
    assert b.denoise is not None and b.denoise.oidn and b.denoise.torch
    assert [e.label for e in b.entries] == ["cornell-box", "veach-ajar", "veach-mis", "bathroom"]
