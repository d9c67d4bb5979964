"""scripts/frame_budget.py: a frame's time split into passes, compiled graphs, Embree and the eager rest.

The split is what docs/performance.md's profiles of the reuse frames rest on, so its attribution is checked on
intervals whose answer is known, and its recording on real frames against what the renderer measures itself
(``frame.stats``)."""
from __future__ import annotations

import importlib.util

import pytest

import torch_restcv as trc
from torch_restcv.accel.embree import EmbreeIntersector
from torch_restcv.integrators import compiled
from torch_restcv.integrators.context import RenderContext
from torch_restcv.testing.checkout import REPO
from torch_restcv.testing.stages import fresh_stages

_spec = importlib.util.spec_from_file_location("frame_budget", REPO / "scripts" / "frame_budget.py")
frame_budget = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(frame_budget)


def test_intervals_go_to_the_innermost_pass():
    # seconds; the frame 0-10: "primary" 1-2, "paths" 2-9 with "inner" 2.5-2.8 nested in it; one stage call 3-5
    # in paths with an Embree query 3.5-4.5 inside it; Embree 6-7 in paths' eager code, 1.2-1.5 in primary.
    rec = frame_budget.Recorder()
    rec.passes += [("primary", 1.0, 2.0), ("inner", 2.5, 2.8), ("paths", 2.0, 9.0)]
    rec.stages += [("radiance_vertex", 3.0, 5.0)]
    rec.embree += [(3.5, 4.5), (6.0, 7.0), (1.2, 1.5)]
    b = rec.budget(0.0, 10.0)
    p, s = b["passes"], b["stages"]
    assert p["frame"]["ms"] == pytest.approx(10e3) and p["frame"]["own"] == pytest.approx(2e3)
    assert p["paths"]["ms"] == pytest.approx(7e3) and p["paths"]["own"] == pytest.approx(7e3 - 300)
    assert p["paths"]["graphs"] == pytest.approx(1e3)      # the stage's 2 s less its Embree second
    assert p["paths"]["embree"] == pytest.approx(2e3)      # inside the stage and in the eager code
    assert p["paths"]["calls"] == 1 and p["primary"]["calls"] == 0
    assert p["primary"]["embree"] == pytest.approx(300) and p["inner"]["embree"] == 0
    assert s == {"radiance_vertex": {"ms": pytest.approx(2e3), "embree": pytest.approx(1e3), "calls": 1}}
    # the passes' own times add up to the frame
    assert sum(v["own"] for v in p.values()) == pytest.approx(10e3)


def test_a_recorded_frame_adds_up_and_the_wrappers_go_away():
    originals = (RenderContext.timed, compiled._CompiledStage.__call__, EmbreeIntersector.intersect,
                 EmbreeIntersector.occluded)
    r = trc.Renderer(trc.scenes.cornell_box(width=16, height=16),
                     trc.RenderConfig(method="restir_pt", width=16, height=16, max_depth=4, seed=0, threads=1, aovs=[]))
    r.render_frame()   # the temporal pass has a history in the recorded frame
    with frame_budget.Recorder().installed() as rec:
        b = rec.frame(r)
        kept = (len(rec.passes), len(rec.embree))
        stats = r.render_frame().stats   # not recorded: rec.on is off outside rec.frame
        assert (len(rec.passes), len(rec.embree)) == kept and kept[1] > 0
    assert (RenderContext.timed, compiled._CompiledStage.__call__, EmbreeIntersector.intersect,
            EmbreeIntersector.occluded) == originals
    p = b["passes"]
    assert {"primary", "di", "candidates", "temporal", "spatial"} <= set(p)
    assert sum(v["own"] for v in p.values()) == pytest.approx(p["frame"]["ms"], rel=1e-9)
    assert all(v["own"] >= -1e-6 and v["graphs"] == 0 and v["calls"] == 0 for v in p.values())   # eager
    assert all(v["embree"] <= v["own"] + 1e-6 for v in p.values())
    assert b["rays"] > 0 and "embree_seconds" in stats


def test_compiled_stage_calls_are_recorded_with_their_embree_queries(monkeypatch):
    # dynamo's capture only (the "eager" backend): the stage calls and the custom ops inside them, no codegen
    fresh_stages(monkeypatch, "eager")
    r = trc.Renderer(trc.scenes.cornell_box(width=16, height=16),
                     trc.RenderConfig(method="pt", width=16, height=16, max_depth=3, seed=0, threads=1, aovs=[],
                                      compile="on"))
    r.render_frame()
    with frame_budget.Recorder().installed() as rec:
        b = rec.frame(r)
    paths, stage = b["passes"]["paths"], b["stages"]["radiance_vertex"]
    assert stage["calls"] == paths["calls"] >= 2        # one call per bounce (depth 3: at most 3)
    assert 0 < stage["embree"] < stage["ms"]            # its shadow and continuation rays ran inside the graph
    assert paths["graphs"] == pytest.approx(stage["ms"] - stage["embree"])
    assert paths["embree"] >= stage["embree"]
