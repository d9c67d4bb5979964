"""reference: {kind: mitsuba}: the exported scene, posed at a dataset camera, rendered by Mitsuba's
``path`` and by our jittered ``pt`` agree within both standard errors; the dataset writes it."""
import json

import numpy as np
import pytest
import torch

pytest.importorskip("mitsuba")

import torch_restcv as trc  # noqa: E402
from torch_restcv.bench.mitsuba import MitsubaReference  # noqa: E402
from torch_restcv.dataset import CameraSpec, camera_paths, run_dataset  # noqa: E402
from torch_restcv.dataset_config import SceneEntry  # noqa: E402
from torch_restcv.io import read_exr  # noqa: E402

RES, DEPTH = 16, 3


def _block_z(diff, var, block=4):
    H, W, C = diff.shape
    d = diff.reshape(H // block, block, W // block, block, C).sum((1, 3))
    v = var.reshape(H // block, block, W // block, block, C).sum((1, 3))
    ok = v > 0
    return d[ok] / np.sqrt(v[ok]), diff.sum() / np.sqrt(var.sum())


@pytest.mark.parametrize("variant", ["diffuse", "glossy"])
def test_exported_scene_at_a_dataset_camera_matches_ours(variant):
    scene = trc.scenes.cornell_box(variant, width=RES, height=RES, max_depth=DEPTH)
    spec = CameraSpec(mode="trajectory", count=1, frames=3, jitter=0.05, target_jitter=0.05)
    anim = camera_paths(scene, spec, 0, RES, RES)[0]
    cam = anim.camera_at(2, scene.camera.with_resolution(RES, RES))   # a posed, moved camera
    assert not torch.equal(cam.to_world, scene.camera.to_world)
    mref = MitsubaReference.for_entry(SceneEntry(scene=f"builtin:cornell_box:{variant}"), None, RES, RES, DEPTH)
    m_mean, m_var = mref.render(cam, spp=1024, passes=32, seed=3)
    assert m_mean.shape == (RES, RES, 3) and np.isfinite(m_mean).all() and (m_var > 0).any()
    cfg = trc.RenderConfig(method="pt", width=RES, height=RES, max_depth=DEPTH, jitter=True, seed=11, aovs=[])
    import dataclasses

    ours = trc.render_reference(dataclasses.replace(scene, camera=cam), cfg, spp=1024, passes=32)
    diff = ours.color.numpy().astype(np.float64) - m_mean
    var = ours.variance.numpy().astype(np.float64) + m_var
    z, z_all = _block_z(diff, var)
    assert abs(z_all) < 4.5, z_all
    assert np.abs(z).max() < 5.0, np.abs(z).max()
    assert 0.3 < float(np.mean(z ** 2)) < 3.0
    # pixel-centre shading (the reuse methods' V-buffer, pt without jitter) is another image: Mitsuba's
    # film integrates the pixel's box filter
    centre = trc.render_reference(dataclasses.replace(scene, camera=cam), cfg.model_copy(update={"jitter": False}),
                                  spp=256, passes=8)
    assert abs(_block_z(centre.color.numpy() - m_mean, centre.variance.numpy() + m_var)[1]) > 10
    # and a wrong pose does not pass: the unposed scene camera
    other, _ = mref.render(scene.camera.with_resolution(RES, RES), spp=256, passes=8, seed=4)
    assert np.abs(other - m_mean).sum() / np.sqrt(var.sum()) > 10


def test_exported_file_and_dict_scenes_match_ours():
    from pathlib import Path

    from torch_restcv.scene.builtin import cornell_box_dict

    path = Path(__file__).parent / "data" / "random_scenes" / "scene_10" / "scene.xml"   # committed: must exist
    scene = trc.load_scene(str(path), resx=RES, resy=RES)
    spec = CameraSpec(mode="random", count=1, jitter=0.03, target_jitter=0.03, min_coverage=0.2)
    cam = camera_paths(scene, spec, 0, RES, RES)[0].camera_at(0, scene.camera.with_resolution(RES, RES))
    import dataclasses

    cfg = trc.RenderConfig(method="pt", width=RES, height=RES, max_depth=DEPTH, jitter=True, seed=5, aovs=[])
    for mref, sc in ((MitsubaReference.for_entry(SceneEntry(scene=str(path)), None, RES, RES, DEPTH), scene),
                     (MitsubaReference.from_dict(cornell_box_dict("diffuse", RES, RES, DEPTH), RES, RES, DEPTH),
                      trc.scenes.cornell_box("diffuse", width=RES, height=RES, max_depth=DEPTH))):
        c = cam if sc is scene else sc.camera.with_resolution(RES, RES)
        m_mean, m_var = mref.render(c, spp=512, passes=16, seed=9)
        ours = trc.render_reference(dataclasses.replace(sc, camera=c), cfg, spp=512, passes=16)
        z, z_all = _block_z(ours.color.numpy().astype(np.float64) - m_mean, ours.variance.numpy() + m_var.astype(np.float64))
        assert abs(z_all) < 4.5 and np.abs(z).max() < 5.0, (z_all, np.abs(z).max())


def test_dataset_writes_mitsuba_references(tmp_path):
    job = {"scenes": ["builtin:cornell_box"], "render": {"width": RES, "height": RES, "max_depth": DEPTH},
           "methods": ["pt"], "seeds": [0], "camera": {"mode": "trajectory", "count": 1, "frames": 2},
           "reference": {"kind": "mitsuba", "spp": 64, "passes": 4}, "output": {"dir": str(tmp_path)}}
    s = run_dataset(job, progress=False)
    assert s["missing"] == 0 and s["throughput"]["reference_share"] > 0
    recs = [json.loads(x) for x in (tmp_path / "manifest.jsonl").read_text().splitlines()]
    assert [r["reference_kind"] for r in recs] == ["mitsuba", "mitsuba"]
    layers = read_exr(recs[1]["files"][0])
    assert layers["reference"].shape == (RES, RES, 3) and layers["variance"].shape == (RES, RES, 3)
    assert recs[1]["error"]["pt"]["relmse"] < 10
    # a moving camera: each frame has its own reference
    assert not np.array_equal(read_exr(recs[0]["files"][0])["reference"], layers["reference"])
