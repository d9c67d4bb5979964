"""Dataset throughput: frames per hour per method and the reference's share, per frame and per job."""
import json

import pytest

from torch_restcv.dataset import _frame_throughput, run_dataset, throughput_summary


def test_summary_arithmetic():
    recs = [{"methods": ["pt", "restir_pt"], "timings": {"pt": 1.0, "restir_pt": 3.0, "reference": 4.0, "write": 0.5,
                                                         "frame": 9.0}},
            {"methods": ["pt", "restir_pt"], "timings": {"pt": 1.0, "restir_pt": 3.0, "reference": 0.0, "write": 0.5,
                                                         "frame": 5.0}}]
    s = throughput_summary(recs)
    assert s["frames"] == 2 and s["reference_share"] == pytest.approx(4 / 14)
    assert s["frames_per_hour"] == pytest.approx(3600 * 2 / 14)
    assert s["method_frames_per_hour"] == pytest.approx({"pt": 3600.0, "restir_pt": 1200.0})
    assert s["method_frames_per_hour_with_reference"]["pt"] == pytest.approx(3600 * 2 / (2 + 4 + 1))
    f = _frame_throughput({"pt": 2.0}, 1.0, 4.0)
    assert f == {"frames_per_hour": {"pt": 1800.0}, "frame_frames_per_hour": 900.0, "reference_share": 0.25}
    assert throughput_summary([]) == {}


def test_job_summary_and_manifest_carry_throughput(tmp_path):
    job = {"scenes": ["builtin:cornell_box"], "render": {"width": 8, "height": 8, "max_depth": 2},
           "methods": ["pt"], "seeds": [0], "camera": {"mode": "random", "count": 1, "frames": 2},
           "reference": {"kind": "spp", "spp": 4, "passes": 2}, "output": {"dir": str(tmp_path)}}
    s = run_dataset(job, progress=False)
    assert s["frames_per_hour"] > 0 and set(s["throughput"]["method_frames_per_hour"]) == {"pt"}
    assert 0 < s["throughput"]["reference_share"] < 1
    recs = [json.loads(x) for x in (tmp_path / "manifest.jsonl").read_text().splitlines()]
    assert recs[0]["throughput"]["reference_share"] > 0      # the static view's one reference ...
    assert recs[1]["throughput"]["reference_share"] == 0     # ... is shared by its second frame
    assert json.loads((tmp_path / "summary.json").read_text())["throughput"] == s["throughput"]
