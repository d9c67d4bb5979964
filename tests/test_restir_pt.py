"""ReSTIR PT (integrators/restir_pt): candidates equal the path tracer, and every reuse configuration
is unbiased: the mean over independent frames / sequences matches the ``pt`` reference within a few
standard errors. Standard errors come from the spread of per-frame *block sums* (8 x 8 pixels), so the
pixel correlations introduced by spatial reuse are accounted for."""
import pytest
import torch

import torch_restcv as trc
from torch_restcv.integrators import FrameInputs
from torch_restcv.integrators.restir_pt import ReSTIRPT, generate_candidates, primary_hits
from torch_restcv.numerics import GuardStats
from torch_restcv.sampling import Sampler
from torch_restcv.shift import RcRule
from torch_restcv.testing.restir_pt_runs import (DEPTH, H, W, assert_unbiased, box_of, moving_cameras, rel_mse,
                                                 run_frames, settings, SharedSceneBox)



@pytest.mark.parametrize("variant", ["diffuse", "glossy"])
def test_candidates_equal_path_tracer_events(variant, boxes):
    """Sum of the streamed events (+ emission seen directly) is exactly pt's path (same keys, no RR)."""
    box = box_of(boxes, variant)
    o, d, hit = box.rays(box.scene.camera)
    prim = primary_hits(box.ctx, hit, o, d)
    tracer = trc.integrators.PathTracer(box.ctx, DEPTH, russian_roulette=False)
    for f in range(2):
        out = generate_candidates(box.ctx, prim, Sampler(5, f), DEPTH, RcRule())
        mine = out.emitted + out.reservoir.F + out.extra
        ref = tracer.trace(o, d, hit, torch.arange(W * H), 0, Sampler(5, f), GuardStats()).radiance
        assert torch.allclose(mine, ref, rtol=1e-4, atol=1e-5)
        assert bool((out.reservoir.M == 1).all())


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["diffuse", "glossy"])
def test_candidates_unbiased(variant, boxes):
    box = box_of(boxes, variant)
    frames = run_frames(box, settings(candidates=2), 192)
    assert_unbiased(frames, box.reference(box.scene.camera), f"candidates {variant}")


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["diffuse", "glossy"])
def test_spatial_unbiased_and_lower_error(variant, boxes):
    box = box_of(boxes, variant)
    ref = box.reference(box.scene.camera)
    frames = run_frames(box, settings(spatial=True, radius=4.0), 512)
    assert_unbiased(frames, ref, f"spatial {variant}")
    # Error against no reuse (one selected event per pixel) and against pt at 1 spp (all events summed).
    # At 24 x 24 few neighbours pass the rejection tests, so the gain is modest here.
    base = run_frames(box, settings(), 512)
    ratio = rel_mse(frames, ref) / rel_mse(base, ref)
    print(f"relMSE(spatial) / relMSE(no reuse) {variant}: {ratio:.3f}; vs pt 1spp: {rel_mse(frames, ref) / pt_rel_mse(box, ref):.3f}")
    assert ratio < 0.95


def pt_rel_mse(box, ref, n=64):
    r = trc.Renderer(box.scene, box.cfg.model_copy(update={"seed": 3}))
    return rel_mse(torch.stack([r.render_frame(i).color.view(-1, 3) for i in range(n)]), ref)


@pytest.mark.slow
@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("spatial", [False, True])
def test_temporal_unbiased(spatial, moving, boxes):
    box = box_of(boxes, "diffuse")
    cams = moving_cameras(box.scene.camera, 4) if moving else None
    s = settings(temporal=True, spatial=spatial)
    frames = run_frames(box, s, 128, seq_len=4, cameras=cams)
    ref = box.reference(box.scene.camera)
    assert_unbiased(frames, ref, f"temporal spatial={spatial} moving={moving}")
    if spatial and not moving:  # the full pipeline after 3 frames of history is well below pt at 1 spp
        ratio = rel_mse(frames, ref) / pt_rel_mse(box, ref)
        print(f"relMSE(temporal+spatial, frame 4) / relMSE(pt 1spp): {ratio:.3f}")
        assert ratio < 0.6


def test_renderer_dispatch_state_and_stats():
    scene = trc.scenes.cornell_box(width=16, height=16)
    cfg = trc.RenderConfig(method="restir_pt", max_depth=4, pt_reuse={"neighbors": 2, "radius": 4.0})
    assert isinstance(cfg.pt_reuse, trc.config.PTReuseSettings) and cfg.pt_reuse.neighbors == 2
    r = trc.Renderer(scene, cfg)
    f0 = r.render_frame()
    assert f0.color.shape == (16, 16, 3) and bool(torch.isfinite(f0.color).all())
    assert {"time.candidates", "time.spatial", "time.total"} <= set(f0.stats) and "time.temporal" not in f0.stats
    f1 = r.render_frame()
    assert f1.stats["time.temporal"] > 0 and f1.stats["restir_pt.temporal_reused"] > 0
    assert all(v == 0 for v in f1.stats["nonfinite"].values())
    r.reset()
    assert "time.temporal" not in r.render_frame().stats
    with pytest.raises(trc.ConfigError):
        trc.RenderConfig(method="restir_pt", pt_reuse={"neighbours": 3})
    with pytest.raises(trc.ConfigError):
        trc.Renderer(scene, trc.RenderConfig(method="restir_pt", spp=2))


@pytest.mark.slow
def test_veach_mis_temporal_spatial_unbiased():
    """The glossy plates and the 3000x brighter small light of veach-mis (tessellated spheres). Its
    pixels are heavy-tailed (the small light through the glossy plates), so 384 sequences detect 3 % of
    the image, not 1 %: the power is stated, with that bar; the 1 % bar is met on the Cornell boxes."""
    box = SharedSceneBox("veach-mis/scene_tess.xml")
    cams = moving_cameras(box.scene.camera, 3)
    frames = run_frames(box, settings(temporal=True, spatial=True), 384, seq_len=3, cameras=cams)
    assert_unbiased(frames, box.reference(box.scene.camera), "veach-mis temporal+spatial moving",
                    image_bar=0.03, reuse_bar=0.05)


@pytest.mark.slow
def test_two_spatial_rounds_unbiased(boxes):
    """Several spatial rounds per frame (with the confidence normalisation M / (0.8 N) between them)."""
    box = box_of(boxes, "diffuse")
    frames = run_frames(box, settings(spatial=True, spatial_rounds=2, radius=4.0), 256)
    assert_unbiased(frames, box.reference(box.scene.camera), "spatial 2 rounds")


def test_reuse_passes_use_the_shared_screen_space_toolkit(boxes, monkeypatch):
    """ReSTIR PT and ReSTIR DI run the one reuse-pass driver (integrators/passes.py), which calls the
    pairwise / Talbot weights, neighbour pattern and rejection of integrators/screen.py (the ones
    tests/test_reservoir.py and test_restir_di.py check)."""
    from torch_restcv.integrators import passes, restir_di, screen
    from torch_restcv.integrators.restir_pt import integrator, reuse

    for name in ("pairwise_canonical_weight", "pairwise_neighbor_weight", "talbot_weights", "reproject", "similar",
                 "spatial_neighbors"):
        assert getattr(passes, name) is getattr(screen, name), name
    assert reuse.spatial_pass is passes.spatial_pass and integrator.temporal_pass is passes.temporal_pass
    assert restir_di.spatial_pass is passes.spatial_pass and restir_di.temporal_pass is passes.temporal_pass
    calls = []

    def spy(*a, **kw):
        calls.append(a[0].shape[0])
        return screen.pairwise_neighbor_weight(*a, **kw)

    monkeypatch.setattr(passes, "pairwise_neighbor_weight", spy)
    box = box_of(boxes, "diffuse")
    o, d, hit = box.rays(box.scene.camera)
    frame = FrameInputs(hit=hit, o=o, d=d, camera=box.scene.camera, prev_camera=None, prev_ctx=None,
                        sampler=Sampler(1, 0), guards=GuardStats(), width=W, height=H)
    out = ReSTIRPT(box.ctx, settings(spatial=True), DEPTH).render(frame, None)
    # once per round, over the accepted pairs of all 3 neighbour slots (2 shifts each)
    assert len(calls) == 1 and 2 * calls[0] == out.stats["restir_pt.spatial_shifts"] > 0


def test_method_registry():
    """Every method has one registered integrator; V-buffer methods refuse spp > 1; names are unique."""
    from torch_restcv.integrators import INTEGRATORS, register_integrator
    from torch_restcv.integrators.restir_di import ReSTIRDI

    assert set(INTEGRATORS) == set(trc.METHODS)
    assert INTEGRATORS["restcv"] is ReSTIRPT and INTEGRATORS["restcv_di"] is ReSTIRDI
    scene = trc.scenes.cornell_box(width=8, height=8)
    r = trc.Renderer(scene, trc.RenderConfig(method="stcv", max_depth=3))
    assert isinstance(r.integrator, ReSTIRPT) and r.integrator.di is not None and r.integrator.di.cv
    with pytest.raises(trc.ConfigError, match="spp"):
        trc.Renderer(scene, trc.RenderConfig(method="restir_di", spp=2))
    with pytest.raises(ValueError, match="already registered"):
        register_integrator("restir_pt")(ReSTIRDI)


def test_spatial_rounds_normalise_by_the_patterns_neighbour_count():
    """With several spatial rounds, M is divided by 0.8 x the neighbours the pattern visits between them.
    ``four_connected`` always visits 4, so its frames must not depend on the (unused) ``neighbors`` field;
    normalising by ``neighbors`` instead changes M, hence the next rounds' and frames' resampling."""
    scene = trc.scenes.cornell_box(width=12, height=10)

    def frames(neighbors):
        cfg = trc.RenderConfig(method="restir_pt", seed=3, max_depth=4, aovs=[],
                               pt_reuse={"pattern": "four_connected", "spatial_rounds": 2, "neighbors": neighbors})
        r = trc.Renderer(scene, cfg)
        return [r.render_frame().color.clone() for _ in range(3)]

    for a, b in zip(frames(4), frames(9)):
        assert torch.equal(a, b)


def test_module_parameter_table_states_the_settings_defaults():
    """The parameter table of ``integrators/restir_pt/integrator.py``'s docstring lists every
    ``PTReuseSettings`` field with its current default (it had kept the release's radius 20 and the
    roughness rule after both defaults moved)."""
    import re

    from torch_restcv.config import PTReuseSettings
    from torch_restcv.integrators.restir_pt import integrator

    table = integrator.__doc__.split("================== ========= ")[2]
    rows = dict(re.findall(r"^([a-z_]+)\s+(\S+)\s", table, re.M))
    assert set(rows) == set(PTReuseSettings.model_fields)

    def spellings(value) -> set[str]:
        if isinstance(value, bool):
            return {str(value).lower()}
        if isinstance(value, float) and value.is_integer():
            return {str(int(value)), str(value)}
        return {str(value)}

    defaults = PTReuseSettings()
    wrong = {name: (text, getattr(defaults, name)) for name, text in rows.items()
             if text not in spellings(getattr(defaults, name))}
    assert not wrong, f"docstring defaults differ from PTReuseSettings (docstring, field): {wrong}"
