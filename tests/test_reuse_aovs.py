"""Reuse diagnostics as AOVs (``aovs: [confidence, weight, disocclusion, centre_weight]``): each is the
integrator's own state, for every reuse method; they cost nothing when not asked for (same frames);
methods without that state refuse them with a ConfigError."""
import pytest
import torch

import torch_restcv as trc
from torch_restcv.methods import METHODS, method_info
from torch_restcv.testing.restir_pt_runs import moving_cameras

RES = 16
REUSE = [m for m in METHODS if method_info(m).reuses != "none"]


def _aovs(method):
    return ["confidence", "weight", "disocclusion"] + (["centre_weight"] if method_info(method).cv_mode else [])


@pytest.mark.parametrize("method", REUSE)
def test_reuse_aovs_are_the_integrators_state(method):
    scene = trc.scenes.cornell_box("glossy", width=RES, height=RES)
    cams = moving_cameras(scene.camera, 3)
    r = trc.Renderer(scene, trc.RenderConfig(method=method, max_depth=4, aovs=_aovs(method)))
    paths = method_info(method).reuses == "paths"
    for f, cam in enumerate(cams):
        r.set_camera(cam)
        fr = r.render_frame()
        for name in _aovs(method):
            assert fr.aovs[name].shape == (RES, RES, 1), name
        res = r._pt_state.reservoir if paths else r._di_state.reservoir
        assert torch.equal(fr.aovs["confidence"].flatten(), res.M.float())
        assert torch.equal(fr.aovs["weight"].flatten(), res.W.float())
        dis = fr.aovs["disocclusion"].flatten()
        assert set(dis.unique().tolist()) <= {0.0, 1.0}
        hits = int(r._pt_state.prim.valid.sum()) if paths else int(r._di_state.surface.valid.sum())
        if f == 0:    # no history yet: every hit pixel is disoccluded
            assert int(dis.sum()) == hits
        else:         # the camera moved: history at most pixels, none beyond the film's former edge
            reused = fr.stats["restir_pt.temporal_reused"] if paths else round(fr.stats["di.temporal_reused"] * hits)
            assert int(dis.sum()) == hits - reused and 0 < int(dis.sum()) < hits / 2
        if "centre_weight" in fr.aovs:
            k = fr.stats["restir_pt.center_weight"][-1] if paths else r._di.c
            assert torch.allclose(fr.aovs["centre_weight"], torch.full_like(fr.aovs["centre_weight"], float(k)))


@pytest.mark.parametrize("method", ["restir_di", "restcv", "stcv"])
def test_reuse_aovs_cost_nothing_when_not_asked(method):
    """The same frames with and without the diagnostics (they only read what the passes computed)."""
    scene = trc.scenes.cornell_box(width=RES, height=RES)
    frames = {}
    for aovs in ([], _aovs(method)):
        r = trc.Renderer(scene, trc.RenderConfig(method=method, max_depth=4, aovs=aovs, seed=3))
        frames[len(aovs)] = [r.render_frame() for _ in range(2)]
    for a, b in zip(frames[0], frames[len(_aovs(method))]):
        assert torch.equal(a.color, b.color)
        assert not set(a.aovs) & set(_aovs(method)) and set(_aovs(method)) <= set(b.aovs)


def test_reuse_aovs_with_replicas_and_refusals():
    scene = trc.scenes.cornell_box(width=8, height=8)
    fr = trc.Renderer(scene, trc.RenderConfig(method="restcv", max_depth=3, replicas=3,
                                              aovs=_aovs("restcv"))).render_frame()
    assert all(fr.aovs[n].shape == (3, 8, 8, 1) for n in _aovs("restcv"))
    with pytest.raises(trc.ConfigError, match="reuses nothing"):
        trc.RenderConfig(method="pt", aovs=["confidence"])
    with pytest.raises(trc.ConfigError, match="centre weight"):
        trc.RenderConfig(method="restir_pt", aovs=["centre_weight"])
