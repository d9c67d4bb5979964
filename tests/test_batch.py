"""Config-driven batch renders: expansion, inheritance, dry run, resume after a kill, failing jobs."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

import torch_restcv as trc
from torch_restcv.batch import expand_batch, render_batch
from torch_restcv.cli import main
from torch_restcv.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def _batch(tmp_path, **over):
    data = {
        "scene": "builtin:cornell_box",
        "render": {"method": "pt", "width": 12, "height": 10, "spp": 1, "max_depth": 3, "aovs": []},
        "output": {"dir": str(tmp_path / "out"), "exr": True, "png": True},
        "matrix": {"scene": ["builtin:cornell_box:diffuse", "builtin:cornell_box:glossy"], "render.seed": [0, 1]},
        "batch": {"template": "{scene}/s{seed}/{frame:04d}"},
    }
    data.update(over)
    return _write(tmp_path / "batch.yaml", data)


def test_matrix_expansion_and_inheritance(tmp_path):
    _write(tmp_path / "base.yaml", {"scene": "builtin:cornell_box", "render": {"spp": 3, "width": 8, "height": 8}, "frames": 2})
    b = _write(tmp_path / "b.yaml", {"base": "base.yaml", "render": {"width": 16},
                                     "matrix": {"render.method": ["pt"], "render.seed": [0, 1, 2]},
                                     "jobs": [{"scene": "builtin:cornell_box:glossy"}, {"render": {"spp": 5}}]})
    jobs, _ = expand_batch(b)
    assert len(jobs) == 2 * 3
    assert all(j.error is None for j in jobs)
    assert {j.job.render.seed for j in jobs} == {0, 1, 2}
    assert all(j.job.render.width == 16 and j.job.render.height == 8 and j.job.frames == 2 for j in jobs)
    assert [j.job.render.spp for j in jobs] == [3, 3, 3, 5, 5, 5]
    assert jobs[0].job.scene.endswith("glossy") and jobs[3].job.scene == "builtin:cornell_box"
    assert len({j.hash for j in jobs}) == 6
    _write(tmp_path / "loop.yaml", {"base": "loop.yaml", "matrix": {"render.seed": [0]}})
    with pytest.raises(ConfigError, match="loops"):
        expand_batch(tmp_path / "loop.yaml")


def test_dry_run_lists_jobs_and_paths(tmp_path, capsys):
    assert main(["render", str(_batch(tmp_path)), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "4 job(s)" in out and "cornell_box_glossy/s1/0000.exr" in out
    assert not (tmp_path / "out").exists()


def test_batch_outputs_summary_and_resume(tmp_path):
    cfg = _batch(tmp_path)
    s = render_batch(cfg, progress=False)
    assert [j["status"] for j in s["jobs"]] == ["ok"] * 4
    out = tmp_path / "out"
    assert (out / "cornell_box_glossy" / "s1" / "0000.exr").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"] == 0 and summary["jobs"][0]["frames"] == 1 and summary["jobs"][0]["nonfinite"] == 0
    assert (out / "summary.csv").read_text().count("\n") == 5
    assert (out / "contact_sheet.png").exists()
    again = render_batch(cfg, progress=False)
    assert [j["status"] for j in again["jobs"]] == ["skipped"] * 4
    # a deleted output makes its job incomplete again
    (out / "cornell_box_diffuse" / "s0" / "0000.png").unlink()
    third = render_batch(cfg, progress=False)
    assert [j["status"] for j in third["jobs"]] == ["ok", "skipped", "skipped", "skipped"]


def test_failing_job_does_not_stop_others(tmp_path, capsys):
    cfg = _batch(tmp_path, matrix={"scene": ["builtin:cornell_box", "missing/scene.xml", "builtin:cornell_box:plastic"]},
                 jobs=[{}, {"render": {"spp": -2}}])
    assert main(["render", str(cfg), "-q"]) == 1
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    status = [j["status"] for j in s["jobs"]]
    assert status.count("failed") == 4 and status.count("ok") == 2
    bad = [j for j in s["jobs"] if j["status"] == "failed"]
    assert any("scene.xml" in j["error"] for j in bad) and any("render.spp" in j["error"] for j in bad)
    # --fail-fast stops at the first failure
    s = render_batch(cfg, fail_fast=True, progress=False)
    assert "not_run" in [j["status"] for j in s["jobs"]]


def test_reference_error_in_summary(tmp_path):
    ref_cfg = trc.RenderConfig(width=12, height=10, max_depth=3, aovs=[])
    ref = trc.render_reference(trc.scenes.cornell_box(width=12, height=10), ref_cfg, spp=64)
    from torch_restcv.io import write_exr

    write_exr(tmp_path / "ref.exr", {"color": ref.color})
    cfg = _batch(tmp_path, matrix={"render.spp": [1, 16]}, reference="ref.exr", batch={"template": "spp{spp}/{frame:04d}"})
    s = render_batch(cfg, progress=False)
    e1, e16 = (j["relmse"] for j in s["jobs"])
    assert e16 < e1


def test_resume_after_kill(tmp_path):
    """kill -9 a real batch run after its first job; the rerun skips it and completes the rest."""
    cfg = _batch(tmp_path, render={"method": "pt", "width": 64, "height": 48, "spp": 16, "max_depth": 4, "aovs": []},
                 matrix={"render.seed": [0, 1, 2, 3, 4, 5]}, batch={"template": "s{seed}/{frame:04d}"})
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "torch_restcv", "render", str(cfg), "-q"], cwd=tmp_path, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    jobs_dir = tmp_path / "out" / "jobs"
    deadline = time.time() + 120
    while time.time() < deadline and not list(jobs_dir.glob("*/done.json")):
        assert p.poll() is None, f"the batch run exited early (status {p.returncode})"
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    done_before = len(list(jobs_dir.glob("*/done.json")))
    assert 1 <= done_before < 6, "the kill should land mid-batch"
    # Every visible output is complete (a write in flight can only leave a hidden ".name.*.tmp" file).
    from torch_restcv.io import read_exr

    for f in (tmp_path / "out").rglob("*.exr"):
        if not f.name.startswith("."):
            assert read_exr(f)["color"].shape == (48, 64, 3)
    s = render_batch(cfg, progress=False)
    status = [j["status"] for j in s["jobs"]]
    assert status.count("skipped") == done_before and status.count("ok") == 6 - done_before
    assert len(list(jobs_dir.glob("*/done.json"))) == 6


def test_shipped_batches_expand():
    for p in sorted((REPO / "configs" / "batch").glob("*.yaml")):
        jobs, _ = expand_batch(p)
        assert jobs and all(j.error is None for j in jobs), p


def test_set_output_dir_moves_the_whole_batch(tmp_path, capsys):
    """`--set output.dir=X` on a batch file used to be ignored for the batch's output root."""
    cfg = _batch(tmp_path, matrix={"render.seed": [0]}, batch={"template": "s{seed}/{frame:04d}"})
    elsewhere = tmp_path / "elsewhere"
    assert main(["render", str(cfg), "--set", f"output.dir={elsewhere}", "--dry-run"]) == 0
    assert str(elsewhere / "s0" / "0000.exr") in capsys.readouterr().out
    assert main(["render", str(cfg), "--set", f"output.dir={elsewhere}", "-q"]) == 0
    assert (elsewhere / "s0" / "0000.exr").exists() and (elsewhere / "summary.json").exists()
    assert len(list(elsewhere.glob("jobs/*/done.json"))) == 1
    assert not (tmp_path / "out").exists()
