"""Delta lights (``point``, ``spot``) under every reuse method: their NEE is resampled (ReSTIR DI's
delta candidates at the primary hit, ReSTIR PT's delta-ended paths at the lengths the path reservoir
holds; tests/test_delta_lights_di.py, tests/test_delta_lights_paths.py) or added unresampled beside the reservoirs
(the settings off), and the mean of independent sequences must match pixel-centre ``pt``.

Statistics as in ``tests/test_path_reuse_direct_light.py``: z of the image total and of 4 x 4 block sums, with
standard errors from the sequences' own spread plus the reference's variance.
"""
from __future__ import annotations

import numpy as np
import pytest

import torch_restcv as trc
from torch_restcv.integrators.restir_di import ReSTIRDI
from torch_restcv.integrators.restir_pt import candidates
from torch_restcv.scene import load_scene
from torch_restcv.testing.cache import reference_arrays
from torch_restcv.testing.scenes import BOX, DELTA_LIGHTS, area_light, scene_xml
from torch_restcv.testing.sequences import reseeded_last_frames, small_config
from torch_restcv.testing.stats import sequence_z_scores

RES, NSEQ, FRAMES = 16, 12, 2
AREA = area_light("{L}")


def _scene(tmp_path, area_radiance=4.0):
    return load_scene(scene_xml(tmp_path, DELTA_LIGHTS["point"] + DELTA_LIGHTS["spot"] + AREA.format(L=area_radiance),
                                obj=BOX))


def _cfg(method, max_depth, seed=0, **kw):
    return small_config(method, RES, max_depth=max_depth, seed=seed, **kw)


def _sequences(scene, cfg):
    """Last frames of NSEQ independent sequences (one Renderer, reseeded and reset per sequence)."""
    return reseeded_last_frames(scene, cfg, NSEQ, FRAMES, seed0=1000)


def _z(scene, method, max_depth, **kw):
    ref, ref_var = reference_arrays(scene, _cfg("pt", max_depth, seed=99), spp=1024, passes=16)
    imgs = _sequences(scene, _cfg(method, max_depth, **kw))
    return sequence_z_scores(imgs, ref, ref_var)


# DI-only methods estimate pt's max_depth = 2 integral; the path-reuse methods take lengths <= 2 from
# ReSTIR DI (default ``direct``) or resample them themselves (``direct: reservoir``).
CASES = [("restir_di", 2, {}), ("restcv_di", 2, {}), ("restir_pt", 3, {}), ("decoupled", 3, {}), ("stcv", 3, {}),
         ("restcv", 3, {}), ("const_ratio", 3, {}),
         ("restir_pt", 3, {"pt_reuse": {"direct": "reservoir"}})]


@pytest.mark.parametrize("method, depth, kw", CASES, ids=[f"{m}-{d}{'-reservoir' if k else ''}" for m, d, k in CASES])
def test_reuse_methods_with_delta_lights_unbiased(tmp_path, method, depth, kw):
    scene = _scene(tmp_path)
    assert len(scene.delta_lights) == 2
    z_tot, z = _z(scene, method, depth, **kw)
    msg = f"{method} (max_depth {depth}) with delta lights: z_total={z_tot:+.2f}, worst block |z|={np.abs(z).max():.2f}"
    print(msg)
    assert abs(z_tot) < 3.5, msg
    assert float(np.abs(z).max()) < 5.0, msg
    assert int((np.abs(z) > 3.0).sum()) <= max(1, z.size // 8), msg


@pytest.mark.parametrize("part", ["di", "candidates"])
def test_dropping_the_delta_term_is_detected(tmp_path, monkeypatch, part):
    """The statistical test can fail: without ReSTIR DI's unresampled delta term (``restcv``: n = 2,
    ``di.delta_candidates: false``; the resampled one: tests/test_delta_lights_di.py) or the
    candidates' (``restir_pt`` with ``direct: reservoir``: every n), the frames miss pt by many standard
    errors (delta lights about 10x brighter than the area light)."""
    scene = _scene(tmp_path, area_radiance=0.4)
    if part == "di":
        monkeypatch.setattr(ReSTIRDI, "_delta_direct", lambda self, surf, key0, guards: 0.0)
    else:
        monkeypatch.setattr(candidates._Candidates, "delta_nee", lambda self, lanes, v, m, es, visible: None)
    if part == "di":
        z_tot, _ = _z(scene, "restcv", 3, di={"delta_candidates": False})
    else:
        z_tot, _ = _z(scene, "restir_pt", 3, pt_reuse={"direct": "reservoir"})
    print(f"restcv without the {part} delta term: z_total={z_tot:+.2f}")
    assert z_tot < -10.0


@pytest.mark.parametrize("method", ["restcv", "restir_di"])
def test_no_delta_lights_no_delta_stage(tmp_path, monkeypatch, method):
    """Scenes without delta lights never sample one (no extra RNG draws, shadow rays or timings)."""
    from torch_restcv.integrators import restir_di
    from torch_restcv.tracing import bounce

    def boom(*a, **k):
        raise AssertionError("delta-light NEE in a scene without delta lights")

    monkeypatch.setattr(bounce, "sample_delta_light", boom)
    monkeypatch.setattr(restir_di, "sample_delta_light", boom)
    scene = load_scene(scene_xml(tmp_path, AREA.format(L=4.0), obj=BOX))
    assert scene.delta_lights is None
    fr = trc.Renderer(scene, _cfg(method, 3)).render_frame()
    assert float(fr.color.sum()) > 0 and "time.di.delta_lights" not in fr.stats


@pytest.mark.parametrize("delta_ends", [False, True])
@pytest.mark.parametrize("direct, first", [("none", 2), ("reservoir", 1), ("unresampled", 1)])
def test_candidates_take_delta_nee_of_their_own_path_lengths(tmp_path, monkeypatch, direct, first, delta_ends):
    """With ``direct="none"`` the candidates' delta NEE starts at x_2 (n = 3; n = 2 is ReSTIR DI's),
    otherwise at x_1. ``RcRule.delta_ends`` off: every event lands in ``extra``, none in the reservoir
    (F and the selected sample are those of a run without delta NEE). On: the events of the lengths the
    reservoir holds land in it (F grows, ``extra`` does not), the n = 2 ones of ``direct="unresampled"``
    in ``extra``; the resampled ones in tests/test_delta_lights_paths.py."""
    import torch

    from torch_restcv.integrators.restir_pt import generate_candidates
    from torch_restcv.numerics import GuardStats
    from torch_restcv.sampling import Sampler
    from torch_restcv.testing.shift_checks import primary_at_centres
    from torch_restcv.shift import RcRule

    r = trc.Renderer(_scene(tmp_path), _cfg("restir_pt", 4))
    ctx, _, prim = primary_at_centres(r, RES, RES)
    rule = RcRule("hybrid", 0.2, 0.1, None, delta_ends=delta_ends)
    seen = []
    orig = candidates._Candidates.delta_nee

    def spy(self, lanes, v, m, es, visible):
        seen.append(m)
        orig(self, lanes, v, m, es, visible)

    monkeypatch.setattr(candidates._Candidates, "delta_nee", spy)
    with_delta = generate_candidates(ctx, prim, Sampler(3, 0), 4, rule, 1, direct, GuardStats())
    assert min(seen) == first and max(seen) == 3
    monkeypatch.setattr(candidates._Candidates, "delta_nee", lambda *a: None)
    without = generate_candidates(ctx, prim, Sampler(3, 0), 4, rule, 1, direct, GuardStats())
    d_extra = with_delta.extra - without.extra
    d_F = with_delta.reservoir.F - without.reservoir.F
    if not delta_ends:
        torch.testing.assert_close(with_delta.reservoir.F, without.reservoir.F)
        torch.testing.assert_close(with_delta.reservoir.W, without.reservoir.W)
        assert float(d_extra.amin()) >= 0 and float(d_extra.sum()) > 0
        return
    assert float(d_F.amin()) >= -1e-6 and float(d_F.sum()) > 0
    assert bool(with_delta.reservoir.sample.delta_end.any())
    if direct == "unresampled":
        assert float(d_extra.amin()) >= 0 and float(d_extra.sum()) > 0
    else:
        torch.testing.assert_close(with_delta.extra, without.extra)
