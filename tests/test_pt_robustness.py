"""The path tracer under degenerate and extreme inputs: always finite, never a crash."""
import copy
import warnings

import pytest
import torch

import torch_restcv as trc
from torch_restcv.scene.builtin import cornell_box_dict
from torch_restcv.scene.transforms import look_at, scale, translate


def _render(d, **cfg):
    scene = trc.load_scene(d)
    kw = dict(spp=2, max_depth=6, aovs=["albedo", "normal", "depth"])
    kw.update(cfg)
    f = trc.Renderer(scene, trc.RenderConfig(**kw)).render_frame()
    for name, img in f.layers().items():
        assert bool(torch.isfinite(img).all()), f"non-finite values in {name}"
    return f


def _box(**kw):
    return cornell_box_dict(width=kw.pop("width", 16), height=kw.pop("height", 16), **kw)


def test_black_scene_without_emitters():
    d = _box()
    del d["light"]["emitter"]
    f = _render(d)
    assert float(f.color.abs().max()) == 0.0


def test_zero_area_light_is_dropped_with_a_warning(tmp_path):
    obj = tmp_path / "flat_light.obj"
    obj.write_text("v 0 0.9 0\nv 0.1 0.9 0\nv 0.2 0.9 0\nf 1 2 3\nf 3 2 1\n")  # collinear: zero area
    d = _box()
    d["light"] = {"type": "obj", "filename": str(obj), "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [10, 10, 10]}}}
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        f = _render(d)
    assert any("degenerate" in str(x.message) for x in w)
    assert float(f.color.abs().max()) == 0.0


def test_huge_and_tiny_radiance_stay_finite_and_scale_linearly():
    base = _render(_box(), seed=3).color
    for k in (1e-30, 1e25):
        d = _box()
        d["light"]["emitter"]["radiance"]["value"] = [v * k for v in d["light"]["emitter"]["radiance"]["value"]]
        img = _render(d, seed=3).color
        assert torch.allclose(img.double() / k, base.double(), rtol=1e-4, atol=1e-30)


@pytest.mark.parametrize("res", [(1, 1), (1, 4096), (4096, 1)])
def test_extreme_resolutions(res):
    f = _render(_box(width=res[0], height=res[1]), spp=1, max_depth=3)
    assert f.color.shape == (res[1], res[0], 3)


def test_near_mirror_next_to_diffuse():
    d = _box()
    d["tall_box"]["bsdf"] = {"type": "twosided", "bsdf": {"type": "roughconductor", "distribution": "ggx", "alpha": 1e-4}}
    d["floor"]["bsdf"] = {"type": "twosided", "bsdf": {"type": "roughplastic", "alpha": 1e-4, "distribution": "ggx"}}
    f = _render(d, spp=4)
    assert float(f.color.mean()) > 0


def test_camera_inside_closed_box_sees_black():
    d = _box()
    d["sensor"]["to_world"] = look_at([-0.33, -0.4, -0.28], [0, -0.4, 1], [0, 1, 0]).tolist()  # inside the tall box
    f = _render(d)
    assert float(f.color.abs().max()) == 0.0
    assert bool((f.aovs["depth"] > 0).all()), "every ray hits the box from inside"


def test_camera_exactly_on_a_surface():
    d = _box()
    d["sensor"]["to_world"] = look_at([0, -1.0, 0], [0, 0, -1], [0, 1, 0]).tolist()  # on the floor plane
    f = _render(d)
    assert float(f.color.mean()) > 0


def test_coincident_surfaces():
    d = _box()
    z_fight = copy.deepcopy(d["back"])
    z_fight["bsdf"] = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.1, 0.9, 0.1]}}}
    d["back_copy"] = z_fight
    f = _render(d)
    assert float(f.color.mean()) > 0


def test_degenerate_triangles_in_a_mesh(tmp_path):
    obj = tmp_path / "m.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nv 3 0 0\n"
                   "f 1 2 3\nf 1 2 4\nf 1 1 1\nf 2 4 5\n")  # one good, three zero-area
    d = _box()
    d["extra"] = {"type": "obj", "filename": str(obj), "to_world": (translate([0, 0, 0.5]) @ scale(0.3)).tolist()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = trc.load_scene(d)
    assert scene.num_triangles == trc.load_scene(_box()).num_triangles + 1
    f = trc.Renderer(scene, trc.RenderConfig(spp=2, max_depth=4)).render_frame()
    assert bool(torch.isfinite(f.color).all())
