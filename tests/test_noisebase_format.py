"""output.format: noisebase -- our stores read by the noisebase package's own loader, array by array,
against the frames they were written from; resume after a kill and after a deleted record."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("zarr")
nb_loader = pytest.importorskip("noisebase.loaders.torch.training_sample_v1")
from noisebase.torch import Shuffler  # noqa: E402
from noisebase.projective import screen_space_position  # noqa: E402

import torch_restcv.dataset as ds  # noqa: E402
from torch_restcv.dataset import run_dataset  # noqa: E402
from torch_restcv.errors import ConfigError  # noqa: E402

W, H, F = 16, 12, 3


def _job(out, **over) -> dict:
    data = {"scenes": ["builtin:cornell_box"], "render": {"width": W, "height": H, "max_depth": 3},
            "methods": [{"method": "pt", "spp": 2}, {"method": "restir_pt", "replicas": 2}], "seeds": [0, 5],
            "camera": {"mode": "trajectory", "count": 1, "frames": F, "jitter": 0.05, "target_jitter": 0.05},
            "reference": {"kind": "spp", "spp": 8, "passes": 2}, "output": {"dir": str(out), "format": "noisebase"}}
    data.update(over)
    return data


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A job run with every frame handed to the store captured: (out, summary, {(method, seed, frame): inputs})."""
    out = tmp_path_factory.mktemp("nb") / "job"
    seen = {}
    orig = ds._noisebase_frame

    def spy(fr, cam, width, height, ref, var, color_format, rng):
        data = orig(fr, cam, width, height, ref, var, color_format, rng)
        seen.setdefault("order", []).append({"color": fr.color.clone(), "aovs": {k: v.clone() for k, v in fr.aovs.items()},
                                             "ref": None if ref is None else ref.clone(), "var": var, "cam": cam})
        return data

    ds._noisebase_frame = spy
    try:
        summary = run_dataset(_job(out), progress=False)
    finally:
        ds._noisebase_frame = orig
    # run_unit visits seeds in order, frames in order, methods in order
    order = iter(seen["order"])
    frames = {(m, s, f): next(order) for s in (0, 5) for f in range(F) for m in ("pt", "restir_pt")}
    return out, summary, frames


def _loader_dataset(out: Path, method: str, buffers=None):
    meta = json.loads((out / "noisebase" / method / "noisebase.json").read_text())
    src = meta["src"]
    return nb_loader.TrainingSampleDataset(
        src=src, sequence_idxs=np.arange(src["sequences"]), rng=Shuffler(0), flip_rotate=False,
        buffers=buffers or ["normal", "motion", "depth", "w_normal", "w_motion", "w_position", "diffuse", "color",
                            "reference"],
        samples=src["samples"], data_path=meta["data_path"], batch_size=1), meta


def _per_sample(x: torch.Tensor) -> np.ndarray:
    """(S, H, W, C) or (H, W, C) -> (C, H, W, S) as Noisebase lays samples out."""
    x = x if x.dim() == 4 else x.unsqueeze(0)
    return x.permute(3, 1, 2, 0).numpy()


def test_layout_and_index(written):
    out, s, _ = written
    assert s["missing"] == 0 and s["rendered"] == 2 * F
    for m, S in (("pt", 2), ("restir_pt", 2)):
        meta = json.loads((out / "noisebase" / m / "noisebase.json").read_text())
        assert meta["src"] == {"files": "seq_{index:04d}.zip", "sequences": 2, "frames_per_sequence": F, "crop": H,
                               "samples": S, "rendering_height": H, "rendering_width": W}
        assert [r["seed"] for r in meta["sequences"]] == [0, 5] and all(r["complete"] for r in meta["sequences"])
        assert sorted(p.name for p in (out / "noisebase" / m).iterdir()) == ["noisebase.json", "seq_0000.zip", "seq_0001.zip"]
    import zarr

    g = zarr.open_group(zarr.ZipStore(str(out / "noisebase" / "pt" / "seq_0000.zip"), mode="r"), mode="r")
    want = {"color": ((F, 4, H, W, 2), np.uint8), "exposure": ((F, 2), np.float32), "position": ((F, 3, H, W, 2), np.float32),
            "motion": ((F, 3, H, W, 2), np.float32), "normal": ((F, 3, H, W, 2), np.float16),
            "diffuse": ((F, 3, H, W, 2), np.float16), "reference": ((F, 3, H, W), np.float32),
            "camera_position": ((F, 3), np.float32), "camera_target": ((F, 3), np.float32), "camera_up": ((F, 3), np.float32),
            "view_proj_mat": ((F, 4, 4), np.float32), "proj_mat": ((F, 4, 4), np.float32), "crop_offset": ((F, 2), np.int32)}
    for name, (shape, dt) in want.items():
        assert g[name].shape == shape and g[name].dtype == dt, name
        assert g[name].chunks == (1, *shape[1:]), name   # one chunk per frame
    g.store.close()
    rec = json.loads(next(iter((out / "manifest.jsonl").read_text().splitlines())))
    assert rec["samples"] == {"pt": 2, "restir_pt": 2} and rec["format"] == "noisebase" and len(rec["stores"]) == 2
    assert set(rec["throughput"]) == {"frames_per_hour", "frame_frames_per_hour", "reference_share"}


@pytest.mark.parametrize("method", ["pt", "restir_pt"])
def test_noisebase_loader_reads_every_array(written, method):
    out, _, frames = written
    dset, meta = _loader_dataset(out, method)
    for k, seed in enumerate((0, 5)):
        for f in range(F):
            item = dset[{"idx": k * F + f, "epoch": 0}]
            src = frames[(method, seed, f)]
            cam = src["cam"]
            # colour: RGBE decoded by noisebase.compression within its quantisation bound (+ dither)
            c = _per_sample(src["color"])
            assert item["color"].shape == (3, H, W, 2)
            bright = c.max(0, keepdims=True)
            lo, hi = np.log(c[c > 0]).min(), np.log(c[c > 0]).max()
            bound = bright * np.exp((hi - lo) / 256) / 255 * 1.001 + 1e-12
            assert np.all(np.abs(item["color"] - c) <= bound)
            assert np.abs(item["color"] - c).mean() < 0.01 * c.mean()
            assert not np.array_equal(c[..., 0], c[..., 1])   # the samples are independent renders
            # buffers: exact (as stored dtypes)
            np.testing.assert_array_equal(item["w_normal"], _per_sample(src["aovs"]["normal"]).astype(np.float16).astype(np.float32))
            np.testing.assert_array_equal(item["diffuse"], _per_sample(src["aovs"]["albedo"]).astype(np.float16).astype(np.float32))
            np.testing.assert_array_equal(item["reference"], src["ref"].permute(2, 0, 1).numpy())
            np.testing.assert_array_equal(item["w_motion"], 0)
            # camera: position / basis, and noisebase's own view-projection puts every hit on its pixel centre
            m = cam.to_world.double().numpy()
            np.testing.assert_allclose(item["camera_position"], m[:3, 3], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(item["camera_forward"], m[:3, 2], atol=1e-5)
            np.testing.assert_allclose(item["camera_left"], -m[:3, 0], atol=1e-5)   # noisebase's U = our image right
            hit = (src["aovs"]["depth"][..., 0] if src["aovs"]["depth"].dim() == 3 else src["aovs"]["depth"][0, ..., 0]) > 0
            ij = screen_space_position(item["w_position"], item["view_proj_mat"], H, W)   # (2, H, W, S), (row, col)
            rows, cols = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
            for s_ in range(2):
                np.testing.assert_allclose(ij[0, ..., s_][hit.numpy()], rows[hit.numpy()], atol=2e-3)
                np.testing.assert_allclose(ij[1, ..., s_][hit.numpy()], cols[hit.numpy()], atol=2e-3)
            # depth: noisebase's log(1 + 1/d) of the distance camera -> hit (ours: from the near plane)
            dist = 1.0 / np.expm1(item["depth"][0, ..., 0][hit.numpy()])
            d_ours = (src["aovs"]["depth"] if src["aovs"]["depth"].dim() == 3 else src["aovs"]["depth"][0])[..., 0][hit]
            assert np.all(np.abs(dist - d_ours.numpy()) < cam.near_clip * 2 + 1e-3)
            # motion: noisebase's screen-space motion from the two frames' matrices = our motion buffer
            mot = src["aovs"]["motion"] if src["aovs"]["motion"].dim() == 3 else src["aovs"]["motion"][0]
            if f > 0:
                got = item["motion"][..., 0]   # (2, H, W): (rows, cols)
                np.testing.assert_allclose(got[1][hit.numpy()], mot[..., 0][hit].numpy(), atol=2e-3)
                np.testing.assert_allclose(got[0][hit.numpy()], mot[..., 1][hit].numpy(), atol=2e-3)
                assert float(mot[hit].abs().max()) > 0.01   # the camera moves
            else:
                np.testing.assert_array_equal(item["motion"], 0)
            # screen-space normal: noisebase's (forward, U, V) components of our normal
            nrm = item["normal"][..., 0]
            np.testing.assert_allclose(nrm[0], np.einsum("i,ihw->hw", m[:3, 2], item["w_normal"][..., 0]), atol=1e-4)


def test_rerun_skips_and_resume_after_deleted_record_is_bit_identical(written, tmp_path):
    out, _, _ = written
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    job = _job(copy)
    s = run_dataset(job, progress=False)
    assert s["rendered"] == 0 and s["skipped"] == 2 * F
    (copy / "cornell_box/path_000/seed_0/frame_0002.json").unlink()
    (copy / "cornell_box/path_000/seed_0/frame_0001.json").unlink()
    s = run_dataset(job, progress=False)
    assert s["rendered"] == 2 and s["missing"] == 0
    _same_stores(out, copy)


def test_kill_mid_sequence_leaves_a_directory_store_and_resumes(written, tmp_path):
    out, _, _ = written
    part = tmp_path / "part"
    n = {"frames": 0}

    class Killed(Exception):
        pass

    def on_frame(rec):
        n["frames"] += 1
        if n["frames"] == 2:
            raise Killed

    cfg = ds.load_dataset_config(_job(part))
    with pytest.raises(Killed):
        ds.run_unit(cfg, 0, 0, on_frame=on_frame)
    assert (part / "noisebase/pt/seq_0000.zarr").is_dir() and not (part / "noisebase/pt/seq_0000.zip").exists()
    s = run_dataset(_job(part), progress=False)
    assert s["rendered"] == 2 * F - 2 and s["missing"] == 0
    assert not (part / "noisebase/pt/seq_0000.zarr").exists()
    _same_stores(out, part)


def _same_stores(a: Path, b: Path):
    import zarr

    for m in ("pt", "restir_pt"):
        for i in range(2):
            ga = zarr.open_group(zarr.ZipStore(str(a / f"noisebase/{m}/seq_{i:04d}.zip"), mode="r"), mode="r")
            gb = zarr.open_group(zarr.ZipStore(str(b / f"noisebase/{m}/seq_{i:04d}.zip"), mode="r"), mode="r")
            assert sorted(ga.array_keys()) == sorted(gb.array_keys())
            for k in ga.array_keys():
                assert np.array_equal(ga[k][:], gb[k][:]), (m, i, k)
            ga.store.close()
            gb.store.close()


def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="replicas: only output.format noisebase"):
        ds.load_dataset_config(_job(tmp_path, output={"dir": str(tmp_path), "format": "exr"}))
    with pytest.raises(ConfigError, match="oidn_files"):
        ds.load_dataset_config(_job(tmp_path, output={"dir": str(tmp_path), "format": "noisebase", "oidn_files": True}))


def test_noisebase_dataloader_with_flip_rotate_on_square_frames(tmp_path):
    """The full TrainingSampleLoader_v1 (VideoSampler, collate, flip / rotate augmentation) over our stores."""
    import warnings

    job = _job(tmp_path / "sq", render={"width": 8, "height": 8, "max_depth": 2}, methods=["pt"], seeds=[0, 1, 2, 3],
               reference={"kind": "spp", "spp": 4, "passes": 2})
    run_dataset(job, progress=False)
    meta = json.loads((tmp_path / "sq/noisebase/pt/noisebase.json").read_text())
    assert meta["src"]["crop"] == 8 and meta["src"]["sequences"] == 4   # noisebase holds max(round(0), batch) = 2 out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # pin_memory without an accelerator
        loader = nb_loader.TrainingSampleLoader_v1(
            src=meta["src"], stage="train", seed=0, val_split=0.0, shuffle=True, batch_size=2, drop_last=True,
            num_workers=0, flip_rotate=True, buffers=["color", "normal", "motion", "depth", "diffuse", "reference"],
            samples=1, data_path=meta["data_path"])
        batches = list(loader)
    assert len(batches) == F   # one batch of 2 sequences per frame index
    for k, b in enumerate(batches):
        assert b["color"].shape == (2, 3, 8, 8, 1) and b["reference"].shape == (2, 3, 8, 8)
        assert b["motion"].shape == (2, 2, 8, 8, 1) and torch.isfinite(b["motion"]).all()
        assert b["frame_index"] == k
