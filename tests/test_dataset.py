"""Dataset jobs: EXR layers, manifest, skip-on-rerun, mid-sequence resume, kill -9 resume, config errors, Ray."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import torch_restcv as trc
from torch_restcv.cli import main
from torch_restcv.dataset import camera_paths, load_dataset_config, run_dataset, CameraSpec
from torch_restcv.errors import ConfigError
from torch_restcv.io import read_exr, read_exr_metadata

REPO = Path(__file__).resolve().parents[1]


def _job(out, **over) -> dict:
    data = {
        "scenes": ["builtin:cornell_box"],
        "render": {"width": 16, "height": 16, "max_depth": 4},
        "methods": ["pt", "restir_pt"],
        "seeds": [0, 3],
        "camera": {"mode": "trajectory", "count": 2, "frames": 3, "jitter": 0.05, "target_jitter": 0.05},
        "reference": {"kind": "spp", "spp": 8, "passes": 2},
        "output": {"dir": str(out), "oidn_files": True},
    }
    data.update(over)
    return data


def _mtimes(root: Path) -> dict:
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file() and p.suffix in (".exr", ".json")
            and p.name != "summary.json"}


def _frames(root: Path) -> dict:
    return {p.relative_to(root): read_exr(p) for p in sorted(root.rglob("frame_*.exr"))}


def _same_frames(a: Path, b: Path, exact=True, subset=False):
    fa, fb = _frames(a), _frames(b)
    if subset:   # b rendered part of a's job
        fa = {k: v for k, v in fa.items() if k in fb}
    assert fa.keys() == fb.keys() and fa
    for k in fa:
        assert fa[k].keys() == fb[k].keys(), k
        for layer in fa[k]:
            if exact:
                assert np.array_equal(fa[k][layer], fb[k][layer]), (k, layer)
            else:
                np.testing.assert_allclose(fa[k][layer], fb[k][layer], rtol=1e-5, atol=1e-6, err_msg=f"{k} {layer}")


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "local"
    summary = run_dataset(_job(out), progress=False)
    return out, summary


def test_end_to_end_layers_manifest_and_rerun(local_run):
    out, s = local_run
    n = 1 * 2 * 2 * 3   # scenes x paths x seeds x frames
    assert s["frames"] == n and s["rendered"] == n and s["missing"] == 0
    exrs = sorted(out.rglob("frame_*.exr"))
    assert len(exrs) == n
    chans = {c.name for c in read_exr_metadata(exrs[0])["channels"]}
    for f in exrs:
        layers = read_exr(f)
        assert set(layers) >= {"color", "pt", "restir_pt", "reference", "albedo", "normal", "depth", "motion", "variance"}
        assert layers["color"].shape == (16, 16, 3) and layers["depth"].shape == (16, 16, 1)
        assert layers["motion"].shape == (16, 16, 2) and layers["normal"].shape == (16, 16, 3)
        assert all(np.isfinite(v).all() for v in layers.values()), f
        assert np.array_equal(layers["color"], layers["pt"])
        assert layers["reference"].mean() > 0
    assert {"color.R", "color.G", "color.B", "pt.G", "restir_pt.B", "reference.R", "albedo.B", "normal.X", "normal.Z",
            "depth.Z", "motion.X", "motion.Y", "variance.R"} <= chans
    # The trajectory moves: motion vectors of a later frame are non-zero, those of frame 0 are zero.
    f0, f2 = (read_exr(exrs[0].parent / f"frame_{i:04d}.exr")["motion"] for i in (0, 2))
    assert np.abs(f0).max() == 0 and np.abs(f2).max() > 0
    # OIDN-style files
    oidn = out / "oidn" / "restir_pt"
    assert len(list(oidn.glob("*_0001spp.hdr.exr"))) == n and len(list(oidn.glob("*_ref.hdr.exr"))) == n
    assert len(list(oidn.glob("*_0001spp.alb.exr"))) == n and len(list(oidn.glob("*_0001spp.nrm.exr"))) == n
    # Manifest: one line per frame, with hash, seeds, timings, errors
    recs = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert len(recs) == n and len({r["id"] for r in recs}) == n and len({r["config_hash"] for r in recs}) == n
    for r in recs:
        assert r["seeds"]["render"] in (0, 3) and r["seeds"]["reference"] == 7919
        assert r["timings"]["pt"] > 0 and r["timings"]["restir_pt"] > 0 and r["timings"]["reference"] >= 0
        assert r["error"]["pt"]["relmse"] > 0 and r["nonfinite"]["pt"] == 0
        assert all(Path(f).is_file() for f in r["files"])
    # The two paths differ, the two seeds of one path share the camera
    cams = {(r["path"], r["seed"], r["frame"]): np.array(r["camera"]) for r in recs}
    assert np.allclose(cams[(0, 0, 1)], cams[(0, 3, 1)]) and not np.allclose(cams[(0, 0, 1)], cams[(1, 0, 1)])
    # A rerun renders nothing and touches no frame file
    before = _mtimes(out)
    again = run_dataset(_job(out), progress=False)
    assert again["rendered"] == 0 and again["skipped"] == n
    assert _mtimes(out) == before


def test_resume_mid_sequence_matches_uninterrupted(local_run, tmp_path):
    """Temporal restir_pt: dropping frames 1-2 of a sequence and rerunning reproduces them bit for bit."""
    out, _ = local_run
    part = tmp_path / "part"
    shutil.copytree(out, part)
    seq = part / "cornell_box" / "path_001" / "seed_3"
    (seq / "frame_0001.json").unlink()            # partial frame: EXR present, record missing
    (seq / "frame_0002.json").unlink()
    (seq / "frame_0002.exr").unlink()
    (part / "cornell_box" / "path_000" / "seed_0" / "frame_0002.json").unlink()
    s = run_dataset(_job(part), progress=False)
    assert s["rendered"] == 3 and s["missing"] == 0
    _same_frames(out, part)


def test_kill_and_resume(tmp_path):
    """kill -9 a real `torch-restcv dataset` run after its first frame; the rerun loses nothing."""
    cfg = _job(tmp_path / "out", seeds=[0], camera={"mode": "orbit", "count": 1, "frames": 10, "degrees_per_frame": 2},
               reference={"kind": "spp", "spp": 4, "passes": 2}, output={"dir": str(tmp_path / "out")})
    path = tmp_path / "ds.yaml"
    path.write_text(yaml.safe_dump(cfg))
    # The subprocess imports this checkout (the one under test), whatever is installed.
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO)] + [x for x in [os.environ.get("PYTHONPATH")] if x])}
    p = subprocess.Popen([sys.executable, "-m", "torch_restcv", "dataset", str(path), "-q"], cwd=tmp_path, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seq = tmp_path / "out" / "cornell_box" / "path_000" / "seed_0"
    deadline = time.time() + 600   # generous: on a loaded 2-core machine the import alone can take 20 s
    while time.time() < deadline and not list(seq.glob("frame_*.json")) and p.poll() is None:
        time.sleep(0.02)
    assert p.poll() is None, f"the dataset process exited (status {p.returncode}) before its first frame"
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    done = sorted(seq.glob("frame_*.json"))
    assert 1 <= len(done) < 10, "the kill should land mid-sequence"
    # Every visible file is complete: an interrupted write leaves only a hidden ".name.*.tmp" file.
    for f in seq.glob("frame_*.exr"):
        assert read_exr(f)["restir_pt"].shape == (16, 16, 3)
    kept = {f: f.stat().st_mtime_ns for f in done}
    s = run_dataset(path, progress=False)
    assert s["rendered"] == 10 - len(done) and s["missing"] == 0
    assert {f: f.stat().st_mtime_ns for f in done} == kept          # frames done before the kill are kept
    assert len((tmp_path / "out" / "manifest.jsonl").read_text().splitlines()) == 10
    # no leftover temporaries from the completed run
    assert not [f for f in seq.iterdir() if f.name.startswith(".") and f.stat().st_mtime_ns > min(kept.values())]


@pytest.mark.parametrize("over, field", [
    ({"camera": {"frames": 0}}, "camera.frames"),
    ({"methods": ["pt", {"method": "restir_pt", "spp": 4}]}, "methods[1]"),
    ({"methods": ["nope"]}, "methods[0].method"),
    ({"methods": ["pt", "pt"]}, "distinct"),
    ({"render": {"width": -1}}, "render.width"),
    ({"scenes": ["missing/scene.xml"]}, "scenes[0]"),
    ({"scenes": ["builtin:teapot"]}, "scenes[0]"),
    ({"reference": {"kind": "magic"}}, "reference.kind"),
    ({"seeds": [1, 1]}, "seeds"),
    ({"colour": 1}, "colour"),
])
def test_bad_config_names_field(tmp_path, over, field):
    data = _job(tmp_path / "out", **over)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")) as e:
        run_dataset(path, progress=False)
    assert str(path) in str(e.value)
    assert not (tmp_path / "out").exists()          # nothing written before the error


def test_cli_bad_config_exit_code(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(_job(tmp_path / "out", camera={"count": -1})))
    assert main(["dataset", str(path)]) == 2
    assert "camera.count" in capsys.readouterr().err


def test_camera_paths_reproducible_and_reject_empty_views():
    scene = trc.scenes.cornell_box(width=16, height=16)
    spec = CameraSpec(mode="random", count=3, strategy="bbox")
    a, b = camera_paths(scene, spec, 0, 16, 16), camera_paths(scene, spec, 0, 16, 16)
    ms = [p.camera.matrices[0] for p in a]
    assert ms == [p.camera.matrices[0] for p in b]          # reproducible
    assert ms[0] != ms[1] and camera_paths(scene, spec, 1, 16, 16)[0].camera.matrices[0] != ms[0]
    assert camera_paths(scene, spec, 0, 16, 16, paths=[2])[0].camera.matrices[0] == ms[2]   # paths are independent
    # A scene camera that looks away from the scene, with no jitter: every draw sees nothing.
    import dataclasses

    flip = scene.camera.to_world.clone()
    flip[:3, 2] *= -1
    flip[:3, 0] *= -1
    away = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, to_world=flip))
    with pytest.raises(ConfigError, match="coverage"):
        camera_paths(away, CameraSpec(mode="random", jitter=0, target_jitter=0, max_tries=3), 0, 16, 16)
    # An orbit starts near the scene camera and keeps its distance to the target
    orb = camera_paths(scene, CameraSpec(mode="orbit", frames=5, arc=0), 0, 16, 16)[0]
    c0 = orb.camera_at(0, scene.camera).to_world
    assert torch.allclose(c0[:3, 3], scene.camera.to_world[:3, 3], atol=1e-6)


def test_shipped_configs_validate():
    for p in sorted((REPO / "configs" / "dataset").glob("*.yaml")):
        load_dataset_config(p)


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_local_cluster_matches_local_run(local_run, ray_cluster, tmp_path):
    out, _ = local_run
    ray_out = tmp_path / "ray"
    # Seed 3 only (half the work): its frames have the same config hashes as in the local run.
    s = run_dataset(_job(ray_out, seeds=[3], ray={"num_cpus": 1}), ray_address="local", progress=False)
    assert s["rendered"] == 6 and s["missing"] == 0 and s["units"] == 2
    _same_frames(out, ray_out, exact=False, subset=True)
    strip = lambda r: {k: v for k, v in r.items() if k not in ("timings", "files")}  # noqa: E731
    a = [strip(json.loads(x)) for x in (out / "manifest.jsonl").read_text().splitlines()]
    a = [r for r in a if r["seed"] == 3]
    b = [strip(json.loads(x)) for x in (ray_out / "manifest.jsonl").read_text().splitlines()]
    assert len(a) == len(b) == 6
    assert [r["config_hash"] for r in a] == [r["config_hash"] for r in b]
    for ra, rb in zip(a, b):
        for m in ("pt", "restir_pt"):
            assert ra["error"][m]["relmse"] == pytest.approx(rb["error"][m]["relmse"], rel=1e-4)
        assert ra["camera"] == rb["camera"] and ra["seeds"] == rb["seeds"]


def test_accumulated_reference_static_view(tmp_path):
    """reference.kind accumulate: the mean of a 1-spp pt sequence, shared by the frames of a static view."""
    data = _job(tmp_path / "out", methods=["pt"], seeds=[0], camera={"mode": "random", "count": 1, "frames": 2},
                reference={"kind": "accumulate", "spp": 6})
    s = run_dataset(data, progress=False)
    assert s["rendered"] == 2
    seq = tmp_path / "out" / "cornell_box" / "path_000" / "seed_0"
    a, b = (read_exr(seq / f"frame_{i:04d}.exr") for i in (0, 1))
    assert np.array_equal(a["reference"], b["reference"]) and not np.array_equal(a["pt"], b["pt"])
    assert np.isfinite(a["variance"]).all() and a["variance"].max() > 0
    # a static view has exactly zero motion
    assert np.abs(b["motion"]).max() == 0
    rec = json.loads((seq / "frame_0001.json").read_text())
    assert rec["error"]["pt"]["relmse"] > 0


def test_seeds_together_writes_what_one_render_per_seed_writes(local_run, tmp_path):
    """The seeds of a unit render as replicas of one renderer (``seeds_together``, the default) and every
    seed's frames are bit for bit those of its own render (RenderConfig.replica_seeds): the same files,
    layers and record fields as ``seeds_together: false``."""
    out, summary = local_run
    alone = tmp_path / "alone"
    s = run_dataset(_job(alone, seeds_together=False), progress=False)
    assert s["rendered"] == summary["rendered"] > 0
    _same_frames(out, alone)
    for rec in sorted(out.rglob("frame_*.json")):
        a, b = json.loads(rec.read_text()), json.loads((alone / rec.relative_to(out)).read_text())
        assert a.keys() == b.keys(), rec
        for key in set(a) - {"timings", "throughput", "git", "files"}:
            assert a[key] == b[key], (rec, key)
        assert [Path(f).relative_to(out) for f in a["files"]] == [Path(f).relative_to(alone) for f in b["files"]]


def test_replica_seeds_are_the_seeds_own_renders():
    """Replica r of a render with replica_seeds is the render with seed replica_seeds[r], for every method
    on a moving scene (the random numbers are keyed by the replica's seed and its pixel in the view)."""
    from torch_restcv.testing import generate_scene

    import tempfile

    with tempfile.TemporaryDirectory() as d:
        rs = generate_scene(5, d, lights="all", width=8, height=6, frames=2, motion=True)
        scene = rs.load()
        seeds = [3, 21]
        for method in trc.METHODS:
            base = dict(method=method, max_depth=rs.max_depth, aovs=[], threads=1)
            together = trc.Renderer(scene, trc.RenderConfig(**base, replicas=2, replica_seeds=seeds), animation=rs.animation)
            alone = [trc.Renderer(scene, trc.RenderConfig(**base, seed=s), animation=rs.animation) for s in seeds]
            for _ in range(2):
                batch = together.render_frame().color
                for r, a in enumerate(alone):
                    assert torch.equal(batch[r], a.render_frame().color), (method, r)
    with pytest.raises(trc.ConfigError, match="replica_seeds"):
        trc.RenderConfig(replicas=2, replica_seeds=[1])
