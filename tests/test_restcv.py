"""ReSTCV over ReSTIR PT (torch_restcv.cv, integrators/restir_pt): the CV modes are unbiased and
ReSTCV has lower per-pixel variance than ReSTIR PT.

Which modes are unbiased (see ``torch_restcv/cv.py``): ``decoupled``, ``restcv`` and ``stcv`` are
unbiased (fixed-weight combinations of unbiased estimates; the ω / ω̄ fallbacks of the difference
estimators keep each pair a partition of unity where a shift fails). ``const_ratio`` is unbiased
with one spatial update round (r_ij ≡ 1 in F_j *and* D̂_ij), and biased with U > 1 update rounds
(the release applies r_ij to F_j there while the stored D̂_ij used r_ij = 1): its bias is measured
and documented here, not asserted away.

Test: mean over independent sequences at frame n equals the ``pt`` reference within a few standard
errors of 8 x 8 block sums (torch_restcv/testing/restir_pt_runs.py), static and moving camera, diffuse
and glossy Cornell box, 24 x 24.
"""
import pytest
import torch

import torch_restcv as trc
from torch_restcv.cv import CVMode
from torch_restcv.testing.cache import run_once
from torch_restcv.testing.restir_pt_runs import (assert_unbiased, box_of, moving_cameras, rel_mse, run_frames, settings,
                                                 z_scores)

SEQ = 3        # frames per sequence (the test looks at the last one)
RUNS = 96      # independent sequences (the power bar: docs/methods.md, "The power of the bias tests")
GLOSSY_RUNS = 192   # the glossy box's reuse estimate is noisier: twice the sequences for the same bar


def cv_settings(**kw):
    base = dict(temporal=True, spatial=True, radius=8.0, center_weight=None, spatial_update_rounds=1)
    base.update(kw)
    return settings(**base)


def run_mode(box, mode, n=RUNS, seq=SEQ, cameras=None, **kw):
    """Last frames (n, P, 3) of ``n`` independent sequences in CV mode ``mode`` (once per test run)."""
    key = ("restcv.run_mode", box.scene, mode, n, seq, cameras, sorted(kw.items()))
    return run_once(key, lambda: _run_mode(box, mode, n, seq, cameras, **kw))


def _run_mode(box, mode, n, seq, cameras, **kw):
    return run_frames(box, cv_settings(**kw), n, seq_len=seq, cameras=cameras, cv_mode=mode)


UNBIASED = ["decoupled", "restcv", "stcv", "const_ratio"]


@pytest.mark.slow
@pytest.mark.parametrize("mode", UNBIASED)
def test_unbiased_moving_camera_diffuse(mode, boxes):
    box = box_of(boxes, "diffuse")
    cams = moving_cameras(box.scene.camera, SEQ)
    frames = run_mode(box, mode, cameras=cams)
    assert_unbiased(frames, box.reference(box.scene.camera), f"{mode} diffuse moving")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["restcv"])   # stcv passes too (it is checked on the moving diffuse box); kept out for time
def test_unbiased_static_glossy(mode, boxes):
    box = box_of(boxes, "glossy")
    frames = run_mode(box, mode, n=GLOSSY_RUNS)
    assert_unbiased(frames, box.reference(box.scene.camera), f"{mode} glossy static")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["restcv"])   # stcv passes too (z_all -0.44, worst block 1.96); kept out for time
def test_unbiased_veach_mis_colorized_moving(mode):
    """Chromatic lights of very different sizes and powers, glossy plates, moving camera. Heavy-tailed as
    veach-mis (test_restir_pt), more so at the moved camera: 384 sequences detect 3.5 % of the image, so
    the power is stated with a 5 % / 8 % bar; the 1 % bar is met on the Cornell boxes."""
    from torch_restcv.testing.restir_pt_runs import SharedSceneBox

    box = SharedSceneBox("veach-mis-colorized/scene_tess.xml")
    cams = moving_cameras(box.scene.camera, SEQ)
    frames = run_mode(box, mode, n=384, cameras=cams)
    assert_unbiased(frames, box.reference(cams[-1]), f"{mode} veach-mis-colorized moving", image_bar=0.05, reuse_bar=0.08)


@pytest.mark.slow
def test_ablations_unbiased_four_connected_multi_update(boxes):
    """Supplement 3.2 ablations: 4 fixed neighbours and U = 5 CV update rounds (restcv stays unbiased)."""
    box = box_of(boxes, "diffuse")
    frames = run_mode(box, "restcv", pattern="four_connected", spatial_update_rounds=5)
    assert_unbiased(frames, box.reference(box.scene.camera), "restcv diffuse static four_connected U=5")


@pytest.mark.slow
def test_restcv_variance_below_restir_pt(boxes):
    """Per-pixel variance over independent sequences at equal frame count: restcv < restir_pt."""
    box = box_of(boxes, "glossy")
    ref = box.reference(box.scene.camera)
    cv = run_mode(box, "restcv", n=GLOSSY_RUNS)
    pt = run_mode(box, "restir_pt", n=GLOSSY_RUNS)
    v_cv, v_pt = cv.double().var(0).sum(-1), pt.double().var(0).sum(-1)
    ratio = float(v_cv.mean() / v_pt.mean())
    lit = v_pt > 0
    med = float((v_cv[lit] / v_pt[lit]).median())
    err = rel_mse(cv, ref) / rel_mse(pt, ref)
    print(f"variance ratio restcv / restir_pt (glossy, frame {SEQ}): mean {ratio:.3f}, per-pixel median {med:.3f}; "
          f"relMSE ratio {err:.3f}")
    assert ratio < 0.95


def test_renderer_methods_and_centre_weight():
    scene = trc.scenes.cornell_box(width=16, height=16)
    for method in ("decoupled", "stcv", "restcv", "const_ratio"):
        r = trc.Renderer(scene, trc.RenderConfig(method=method, max_depth=4, pt_reuse={"radius": 4.0}))
        assert r.integrator.mode is CVMode(method)
        f0, f1 = r.render_frame(), r.render_frame()
        assert bool(torch.isfinite(f1.color).all()) and f1.stats["restir_pt.temporal_reused"] > 0
    r = trc.Renderer(scene, trc.RenderConfig(method="restcv", max_depth=4, pt_reuse={"radius": 4.0}))
    ks = [r.render_frame().stats["restir_pt.center_weight"][0] for _ in range(3)]
    assert ks[0] == pytest.approx(31 / 30) and ks[1] == pytest.approx(1.10, abs=5e-3)
    r.reset()                                                            # reset restarts the recursion
    assert r.render_frame().stats["restir_pt.center_weight"][0] == pytest.approx(31 / 30)
    r = trc.Renderer(scene, trc.RenderConfig(method="restcv", max_depth=4,
                                             pt_reuse={"center_weight": 1.3, "spatial_update_rounds": 3}))
    assert r.render_frame().stats["restir_pt.center_weight"] == [1.3, 1.3, 1.3]
    with pytest.raises(trc.ConfigError):
        trc.RenderConfig(method="restcv", pt_reuse={"spatial_update_rounds": 0})


@pytest.mark.slow
def test_const_ratio_biased_with_update_rounds(boxes):
    """Documented bias: const_ratio with U = 5 (as in the release, update rounds apply r_ij to F_j but
    the stored D̂_ij used r_ij = 1). The Cornell box's coloured walls next to the white floor / ceiling
    (4-connected neighbours) make it visible: the image total is off by more than 3 standard errors."""
    box = box_of(boxes, "diffuse")
    frames = run_mode(box, "const_ratio", pattern="four_connected", spatial_update_rounds=5)
    z_all, zb = z_scores(frames, box.reference(box.scene.camera))
    print(f"const_ratio U=5 four_connected diffuse: z_all={z_all:.2f} max|z_block|={float(zb.abs().max()):.2f}")
    assert abs(z_all) > 3.0 or float(zb.abs().max()) > 4.5
