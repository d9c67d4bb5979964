"""Delta lights (torch_restcv/sampling/delta_lights.py): ``point``, ``spot`` and ``directional`` against
Mitsuba 3's ``sample_direction`` for random points, and ``pt`` against a converged Mitsuba render (the
reuse methods against ``pt``: tests/test_delta_lights_reuse.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.errors import SceneError
from torch_restcv.scene import load_scene
from torch_restcv.testing.mitsuba_ref import mitsuba_passes
from torch_restcv.testing.scenes import BOX, DELTA_LIGHTS, scene_xml
from torch_restcv.testing.stats import assert_block_z_matches


@pytest.mark.parametrize("name", list(DELTA_LIGHTS))
def test_connection_matches_mitsuba(mi, tmp_path, name):
    """Direction and Li (= Mitsuba's sample_direction weight: value / pdf, pdf 1 for a delta light)."""
    path = scene_xml(tmp_path, DELTA_LIGHTS[name])
    ours = load_scene(path).delta_lights
    em = [e for e in mi.load_file(str(path)).emitters()][0]
    rng = np.random.default_rng(3)
    p = rng.uniform(-1.0, 1.0, (300, 3)) * [1.5, 0.5, 1.5]
    ds = ours.sample(torch.tensor(p, dtype=torch.float32), torch.zeros(300))
    for i in range(300):
        it = mi.Interaction3f()
        it.p = mi.Point3f(p[i])
        d_ref, w_ref = em.sample_direction(it, mi.Point2f(0.5, 0.5))
        assert np.allclose(ds.wi[i].numpy(), np.array(d_ref.d), atol=1e-4)
        assert np.allclose(ds.Li[i].numpy(), np.array(w_ref), rtol=2e-3, atol=1e-5), (i, ds.Li[i], w_ref)
    if name.startswith("spot"):   # the cone's edge is inside the test volume: some points are dark
        lit = (ds.Li.amax(1) > 0).float().mean()
        assert 0.05 < float(lit) < 0.95


@pytest.mark.slow
def test_pt_delta_lights_match_mitsuba(mi, tmp_path):
    path = scene_xml(tmp_path, DELTA_LIGHTS["point"] + DELTA_LIGHTS["spot"] + DELTA_LIGHTS["directional"], obj=BOX)
    ref, ref_var = mitsuba_passes(mi, path, passes=16, spp=64)
    scene = load_scene(path)
    assert scene.features().has_environment is False and len(scene.delta_lights) == 3
    cfg = trc.RenderConfig(method="pt", width=16, height=16, max_depth=3, jitter=True, seed=5, aovs=[])
    ours = trc.render_reference(scene, cfg, spp=512, passes=32)
    assert_block_z_matches(ours, ref, ref_var, "delta lights pt vs Mitsuba")


@pytest.mark.parametrize("bad, msg", [
    ('<emitter type="spot"><float name="cutoff_angle" value="-3"/></emitter>', "cutoff_angle"),
    ('<emitter type="point"><rgb name="intensity" value="-1"/></emitter>', "intensity"),
    ('<emitter type="directional"><vector name="direction" x="0" y="0" z="0"/></emitter>', "non-zero"),
    ('<emitter type="point"><float name="radius" value="1"/></emitter>', "radius"),
])
def test_bad_delta_lights(tmp_path, bad, msg):
    with pytest.raises(SceneError, match=msg):
        load_scene(scene_xml(tmp_path, bad))


def test_differentiable_record_equals_pt_with_envmap_and_delta_lights(tmp_path):
    """diff.trace_paths records the environment (NEE and misses, MIS-weighted) and delta-light events
    exactly as pt sums them (same seed, same frame)."""
    from torch_restcv.testing.scenes import ENVMAP, sky, write_sky

    from torch_restcv.diff import trace_paths

    write_sky(tmp_path / "sky.exr", sky())
    area = ('<shape type="rectangle"><emitter type="area"><rgb name="radiance" value="4"/></emitter><transform '
            'name="to_world"><scale value="0.3"/><rotate x="1" angle="90"/><translate y="1.8"/></transform></shape>')
    scene = load_scene(scene_xml(tmp_path, ENVMAP.format(scale=0.5, angle=20) + DELTA_LIGHTS["point"] + DELTA_LIGHTS["spot"]
                                 + area))
    cfg = trc.RenderConfig(width=16, height=16, spp=4, max_depth=4, seed=3)
    ref = trc.Renderer(scene, cfg).render_frame(1).color
    img = trace_paths(scene, cfg, frame=1).image()
    assert ref.abs().max() > 0
    torch.testing.assert_close(img, ref, rtol=1e-4, atol=1e-5)
