"""torch_restcv.training_data.FrameSequences over both output formats: windows, crops, buffers, warps."""
import json

import numpy as np
import pytest
import torch

from torch_restcv.dataset import run_dataset
from torch_restcv.io import read_exr
from torch_restcv.training_data import FrameSequences, batch_features, warp_previous

W, H, F = 20, 16, 3


def _job(out, fmt, **over):
    data = {"scenes": ["builtin:cornell_box"], "render": {"width": W, "height": H, "max_depth": 3},
            "methods": ["pt", "restir_pt"], "seeds": [0, 2],
            "camera": {"mode": "trajectory", "count": 1, "frames": F, "jitter": 0.05, "target_jitter": 0.05},
            "reference": {"kind": "spp", "spp": 16, "passes": 4},
            "output": {"dir": str(out), "format": fmt, **({"noisebase_color": "float"} if fmt == "noisebase" else {})}}
    data.update(over)
    return data


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    root = tmp_path_factory.mktemp("td")
    out = {}
    for fmt in ("exr",) + (("noisebase",) if _has_zarr() else ()):
        run_dataset(_job(root / fmt, fmt), progress=False)
        out[fmt] = root / fmt
    return out


def _has_zarr():
    try:
        import zarr
        return hasattr(zarr, "ZipStore")
    except ImportError:
        return False


def test_windows_shapes_and_buffers_exr(both):
    d = FrameSequences(both["exr"], method="restir_pt", length=2, warp_previous=True)
    assert len(d) == 2 * (F - 1)   # 2 sequences x 2 windows of 2 frames
    it = d[1]
    assert it["id"] == "cornell_box/path_000/seed_0" and it["frame"].tolist() == [1, 2]
    for k, c in (("color", 3), ("albedo", 3), ("normal", 3), ("depth", 1), ("motion", 2), ("reference", 3),
                 ("variance", 3), ("prev_color", 3), ("prev_valid", 1)):
        assert it[k].shape == (2, c, H, W) and it[k].dtype == torch.float32, k
    rec = [json.loads(x) for x in (both["exr"] / "manifest.jsonl").read_text().splitlines()][1]
    layers = read_exr(rec["files"][0])
    np.testing.assert_array_equal(it["color"][0].numpy(), layers["restir_pt"].transpose(2, 0, 1))
    np.testing.assert_array_equal(it["reference"][0].numpy(), layers["reference"].transpose(2, 0, 1))
    np.testing.assert_allclose(it["to_world"][0].numpy(), np.array(rec["camera"]), rtol=1e-6)
    assert it["view_proj"].abs().sum() > 0
    assert batch_features(it).shape == (2, 10, H, W)


def test_random_crops_are_windows_of_the_frame(both):
    full = FrameSequences(both["exr"], length=3, warp_previous=True)
    crops = FrameSequences(both["exr"], length=3, crop=8, warp_previous=True, seed=4)
    a, b = full[0], crops[0]
    y0, x0 = b["crop"].tolist()
    for k in ("color", "albedo", "depth", "motion", "reference", "prev_color", "prev_valid"):
        assert b[k].shape[-2:] == (8, 8)
        torch.testing.assert_close(b[k], a[k][..., y0:y0 + 8, x0:x0 + 8], rtol=0, atol=0)
    assert crops[0]["crop"].tolist() == b["crop"].tolist()   # reproducible
    seen = {tuple(crops[0]["crop"].tolist())}
    for e in range(1, 6):
        crops.set_epoch(e)
        seen.add(tuple(crops[0]["crop"].tolist()))
    assert len(seen) > 1
    assert float(a["prev_valid"][0].sum()) == 0 and float(a["prev_valid"][1].mean()) > 0.5   # no frame before 0


def test_warp_previous_reference_aligns_frames(both):
    d = FrameSequences(both["exr"], length=2, warp_previous=["reference"])
    it = d[0]
    cur, prev_w, valid = it["reference"][1], it["prev_reference"][1], it["prev_valid"][1]
    prev_raw = it["reference"][0]
    m = valid.bool().expand_as(cur)
    assert float(it["motion"][1].abs().max()) > 0.05
    err_warped = float((prev_w - cur)[m].abs().mean())
    err_raw = float((prev_raw - cur)[m].abs().mean())
    assert err_warped < 0.8 * err_raw, (err_warped, err_raw)
    # zero motion is the identity
    x = torch.rand(3, 5, 7)
    y, v = warp_previous(x, torch.zeros(2, 5, 7))
    torch.testing.assert_close(y, x)
    assert bool(v.all())


@pytest.mark.skipif(not _has_zarr(), reason="zarr 2 is not installed")
def test_noisebase_format_serves_the_same_frames(both):
    e = FrameSequences(both["exr"], method="pt", length=F)
    n = FrameSequences(both["noisebase"], method="pt", length=F, samples=True, warp_previous=True)
    assert len(e) == len(n) == 2
    for i in range(2):
        a, b = e[i], n[i]
        assert a["id"] == b["id"]
        # pt at 1 spp renders the same pixels in both formats (float radiance: exact)
        torch.testing.assert_close(b["color"], a["color"], rtol=0, atol=0)
        assert b["samples"].shape == (F, 1, 3, H, W)
        for k in ("reference", "variance", "depth", "motion"):
            torch.testing.assert_close(b[k], a[k], rtol=0, atol=0)
        for k in ("albedo", "normal"):   # float16 in the store
            torch.testing.assert_close(b[k], a[k], rtol=1e-3, atol=1e-3)
        torch.testing.assert_close(b["view_proj"], a["view_proj"])
        torch.testing.assert_close(b["to_world"], a["to_world"])
    r = FrameSequences(both["noisebase"], method="restir_pt", length=1, crop=(8, 12))
    assert r[0]["color"].shape == (1, 3, 8, 12)


def test_errors(both):
    with pytest.raises(ValueError, match="no method"):
        FrameSequences(both["exr"], method="nope")
    with pytest.raises(ValueError, match="consecutive"):
        FrameSequences(both["exr"], length=F + 1)
    with pytest.raises(ValueError, match="crop"):
        FrameSequences(both["exr"], crop=64)


@pytest.mark.parametrize("fmt", ["exr", "noisebase"])
def test_tiny_denoiser_example_trains_from_files(tmp_path, fmt):
    import os
    import subprocess
    import sys
    from pathlib import Path

    if fmt == "noisebase" and not _has_zarr():
        pytest.skip("zarr 2 is not installed")
    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(repo), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(repo / "examples" / "train_tiny_denoiser.py"), "--steps", "3", "--res", "16",
                        "--crop", "8", "--paths", "2", "--frames", "2", "--reference-spp", "4", "--max-depth", "2",
                        "--format", fmt, "--out", str(tmp_path / "o")], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"4 frames of 2 sequences ({fmt}); training on 2, holding out" in r.stdout
    assert "held-out relMSE (2 frames)" in r.stdout
    assert (tmp_path / "o" / "held_out.exr").is_file() and (tmp_path / "o" / "tiny_denoiser.pt").is_file()
