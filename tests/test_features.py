"""Scene features and the specialised pipeline (torch_restcv/scene/features.py).

* detection of glossy / delta lobes, textures, emitters, environment, animation, max_depth, AOVs;
* skipping a stage changes nothing: the same seed gives the same image with ``specialize=True``
  as with every stage forced on (``specialize=False``), for pt, restir_pt and restcv;
* ``torch-restcv info`` prints the features and the skipped stages.
"""
import json

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.cli import main
from torch_restcv.scene.animation import Animation
from torch_restcv.scene.features import STAGES, Pipeline, SceneFeatures
from torch_restcv.testing.checkout import shared_scene

RES = 16


def _box(variant="diffuse", env=False, texture=False, max_depth=8):
    d = trc.scenes.cornell_box_dict(variant, width=RES, height=RES, max_depth=max_depth)
    if env:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.2, 0.3, 0.4]}}
        del d["ceiling"]   # let the environment be seen from inside the box
    if texture:
        rng = np.random.default_rng(0)
        d["floor"]["bsdf"] = {"type": "diffuse", "reflectance": {"type": "bitmap", "data": rng.uniform(0.1, 0.9, (8, 8, 3))}}
    return trc.load_scene(d)


# ---- Detection ---------------------------------------------------------------------------------
def test_detect_builtin_variants():
    f = SceneFeatures.of(_box("diffuse"))
    assert f.material_types == ("diffuse",) and not f.has_glossy and not f.has_delta and f.all_rough
    assert not f.has_textures and not f.has_environment
    assert f.num_emissive_triangles == 2 and f.num_emitter_shapes == 1 and f.single_emitter and f.uniform_emitter_power
    assert f.max_depth == 8 and not f.direct_only and not f.animated_meshes and not f.animated_camera
    g = SceneFeatures.of(_box("glossy"))
    assert g.has_glossy and not g.has_delta and not g.all_rough
    p = SceneFeatures.of(_box("plastic"))
    assert p.has_delta and "plastic" in p.material_types
    assert SceneFeatures.of(_box(env=True)).has_environment
    assert SceneFeatures.of(_box(texture=True)).has_textures
    assert SceneFeatures.of(_box(), max_depth=2).direct_only


def test_detect_animation_and_aovs():
    sc = _box()
    anim = Animation(objects={"tall_box": {"keyframes": [{"frame": 0}, {"frame": 4, "translate": [0.1, 0, 0]}]}})
    f = SceneFeatures.of(sc, animation=anim, aovs=("albedo",))
    assert f.animated_meshes and not f.animated_camera and f.aovs == ("albedo",)
    pipe = Pipeline.of(f, "restir_pt")
    assert pipe.embree_rebuild and pipe.previous_scene and pipe.reprojection
    assert "aovs:depth" in pipe.skipped() and "aovs:albedo" not in pipe.skipped()


def test_detect_shared_scenes():
    f = SceneFeatures.of(trc.load_scene(str(shared_scene("cornell-box/scene.xml"))))
    assert f.material_types == ("diffuse",) and f.uniform_emitter_power and f.num_emissive_triangles == 2
    with pytest.warns(UserWarning):
        a = SceneFeatures.of(trc.load_scene(str(shared_scene("veach-ajar/scene.xml"))))
    assert a.has_glossy and a.has_delta and "dielectric" in a.material_types
    m = SceneFeatures.of(trc.load_scene(str(shared_scene("veach-mis/scene_tess.xml"))))
    assert m.num_emitter_shapes > 1 and not m.uniform_emitter_power   # lights of different power: CDF needed
    assert Pipeline.of(m).light_cdf and not Pipeline.of(f).light_cdf


def test_pipeline_stages():
    f = SceneFeatures.of(_box())
    pt = Pipeline.of(f, "pt")
    assert {"bsdf_dispatch", "delta", "textures", "light_cdf", "environment", "reprojection"} <= set(pt.skipped())
    assert pt.random_replay   # pt has no shifts; the flag is only turned off for the ReSTIR PT methods
    assert Pipeline.of(f, "pt", specialize=False).skipped() == []
    assert set(Pipeline.of(f, "pt").skipped()) <= set(STAGES)
    # Reconnection always applies only without a near-field distance (or with the reconnection shift).
    assert Pipeline.of(f, "restir_pt").random_replay
    assert not Pipeline.of(f, "restir_pt", near_field_distance=0.0).random_replay
    assert not Pipeline.of(f, "restir_pt", shift="reconnection").random_replay
    assert Pipeline.of(f, "restir_pt", shift="random_replay").random_replay
    assert not Pipeline.of(SceneFeatures.of(_box(), max_depth=2), "restir_pt").path_reuse
    assert Pipeline.of(SceneFeatures.of(_box("plastic")), "restir_pt", near_field_distance=0.0).random_replay


# ---- Skipping changes nothing ------------------------------------------------------------------
def _frames(scene, specialize, n_frames=1, **cfg):
    cfg = {"width": RES, "height": RES, "seed": 3, "threads": 1, **cfg}
    r = trc.Renderer(scene, trc.RenderConfig(specialize=specialize, **cfg))
    out = [r.render_frame() for _ in range(n_frames)]
    return r, out


def _assert_same(scene, n_frames=1, expect_skipped=(), **cfg):
    r_s, fs = _frames(scene, True, n_frames, **cfg)
    r_g, fg = _frames(scene, False, n_frames, **cfg)
    assert set(expect_skipped) <= set(r_s.pipeline.skipped()), r_s.pipeline.skipped()
    assert r_g.pipeline.skipped() == []
    for a, b in zip(fs, fg):
        assert torch.isfinite(a.color).all()
        scale = max(float(b.color.abs().max()), 1e-6)
        assert float((a.color - b.color).abs().max()) <= 1e-5 * scale
        for k in b.aovs:
            assert torch.allclose(a.aovs[k], b.aovs[k], rtol=1e-5, atol=1e-6), k
    assert float(fs[-1].color.mean()) > 0   # not trivially equal: the scenes are lit


@pytest.mark.parametrize("variant", ["diffuse", "glossy", "plastic"])
def test_pt_same_image(variant):
    skipped = {"diffuse": ("bsdf_dispatch", "delta", "light_cdf"), "glossy": ("delta",), "plastic": ()}[variant]
    _assert_same(_box(variant), method="pt", spp=2, expect_skipped=skipped + ("environment", "textures"))


def test_pt_same_image_environment_texture_direct():
    _assert_same(_box(env=True, texture=True), method="pt", spp=2, expect_skipped=("light_cdf",))
    _assert_same(_box(), method="pt", spp=2, max_depth=2, expect_skipped=("path_reuse",))


@pytest.mark.parametrize("method", ["restir_pt", "restcv"])
@pytest.mark.parametrize("variant", ["diffuse", "glossy"])
def test_restir_same_image(method, variant):
    # Three frames: temporal reuse with the identity reprojection (static camera) is exercised.
    _assert_same(_box(variant), n_frames=3, method=method, expect_skipped=("reprojection", "light_cdf"))


def test_restir_same_image_no_replay_and_direct_only():
    # Diffuse box, near-field distance 0: every path reconnects at x_2, the replay pass is skipped.
    _assert_same(_box(), n_frames=2, method="restir_pt", pt_reuse={"near_field_distance": 0.0, "direct": "reservoir"},
                 expect_skipped=("random_replay",))
    # max_depth 2: no suffix at the rc vertex (direct light in the path reservoir) ...
    _assert_same(_box(), n_frames=2, method="restir_pt", max_depth=2, pt_reuse={"direct": "reservoir"},
                 expect_skipped=("path_reuse",))
    # ... and with direct light from ReSTIR DI no path reuse at all.
    _assert_same(_box(), n_frames=2, method="restcv", max_depth=2, expect_skipped=("path_reuse",))
    # Misses (open ceiling) reach the material lookups of ReSTIR DI as id -1: still the same image.
    _assert_same(_box(env=True), n_frames=2, method="restcv", expect_skipped=("bsdf_dispatch", "reprojection"))


def test_moving_camera_keeps_reprojection():
    sc = _box()
    m = sc.camera.to_world.clone()
    m2 = m.clone()
    m2[0, 3] += 0.05
    anim = Animation(camera={"matrices": [m.tolist(), m2.tolist()]})
    r = trc.Renderer(sc, trc.RenderConfig(method="restir_pt", width=RES, height=RES), animation=anim)
    assert r.features.animated_camera and r.pipeline.reprojection


# ---- CLI ---------------------------------------------------------------------------------------
def test_info_prints_features_and_skipped_stages(capsys):
    path = shared_scene("cornell-box/scene.xml")
    assert main(["info", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["features"]["has_glossy"] is False and info["features"]["uniform_emitter_power"] is True
    skipped = info["skipped_stages"]["pt"]
    assert "light_cdf" in skipped and "delta" in skipped and "environment" in skipped
    assert all(s in STAGES for s in skipped)
    assert "reprojection" in info["skipped_stages"]["restcv"]
    # The Cornell box uses none of the optional features (one diffuse kind, one lamp)
    assert info["switched_on"] == {}


def test_info_lists_what_each_feature_switches_on(tmp_path, capsys):
    """A scene with an envmap, delta lights, a textured emitter and glossy / delta lobes: each feature
    is listed with the work it adds; the same scene without them lists none of those."""
    import numpy as np

    from torch_restcv.io.exr import write_exr

    write_exr(tmp_path / "sky.exr", {"color": np.ones((8, 16, 3), np.float32)})
    tex = {"type": "bitmap", "data": np.full((2, 2, 3), 0.5, np.float32)}
    full = {"type": "scene", "sky": {"type": "envmap", "filename": str(tmp_path / "sky.exr")},
            "sun": {"type": "point", "position": [0, 2, 0]},
            "lamp": {"type": "rectangle", "emitter": {"type": "area", "radiance": tex}},
            "mirror": {"type": "cube", "bsdf": {"type": "conductor"}},
            "gloss": {"type": "sphere", "bsdf": {"type": "roughplastic"}}}
    feats = trc.load_scene(full).features().switched_on()
    assert {"envmap", "delta lights", "textured emitters", "delta lobes", "glossy lobes",
            "several material kinds"} <= set(feats)
    assert all(isinstance(v, str) and v for v in feats.values())
    plain = trc.load_scene({"type": "scene", "lamp": {"type": "rectangle", "emitter": {"type": "area"}}})
    assert plain.features().switched_on() == {}


@pytest.mark.skipif(not torch.cuda.is_available(),
                    reason="needs CUDA: on a CPU-only machine it would compare the CPU image with itself")
def test_device_agnostic():
    """The specialised pipeline renders on CUDA and matches the CPU image (same seed, same keys)."""
    sc = _box()
    cfg = dict(method="pt", width=RES, height=RES, spp=2, seed=1, threads=1)
    f_dev = trc.Renderer(sc, trc.RenderConfig(device="cuda", **cfg)).render_frame()
    assert f_dev.color.device.type == "cuda"
    f_cpu = trc.Renderer(sc, trc.RenderConfig(**cfg)).render_frame()
    assert torch.allclose(f_dev.color.cpu(), f_cpu.color, rtol=1e-3, atol=1e-4)
