#!/usr/bin/env python3
"""Where a frame's time goes: per pass, the compiled graphs, Embree and the eager code between them (not a test).

    python scripts/frame_budget.py                                     # Cornell box 128 px, pt / restir_pt / restcv, compiled
    python scripts/frame_budget.py --scenes veach-ajar --res 256 --compile off
    python scripts/frame_budget.py --builtin --res 128                 # the built-in Cornell box (no shared scenes)

A frame of a reuse method is passes (``frame.stats["time.<pass>"]``: primary, di, candidates, temporal,
spatial, ...), and inside a pass three kinds of work alternate: compiled stage graphs
(``integrators/compiled.py``, ``compile: on``), Embree's ray queries (``accel/embree.py``, inside a graph as
the ``torch_restcv::intersect`` / ``occluded`` custom ops or called from eager code), and the eager torch and
Python code between them (row selections, gathers, reservoir updates, the passes' weights). This script
records the wall-clock interval of every pass, every compiled stage call and every Embree query of a frame
(wrappers installed on those three classes for the run, nothing else changed), and attributes each interval
to the innermost pass that contains it. Per method it prints, for the median of the timed frames:

* per pass: its milliseconds, the share in compiled graphs (their Embree calls taken out), in Embree, and the
  rest (eager code and Python), plus the number of compiled stage calls;
* the whole frame: the same split as shares of it, the stage calls and the rays it traced;
* the compiled stages by time (calls, ms, Embree inside).

The renderers of a scene and size are built and warmed up first (3 frames: the compile, the temporal state),
then their frames alternate, so a load change hits every method alike. One torch and one Embree thread,
``max_depth`` 8, the methods' defaults. A cold inductor cache makes the warm-up minutes long.
"""
from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from torch_restcv.accel.embree import EmbreeIntersector  # noqa: E402
from torch_restcv.integrators import compiled  # noqa: E402
from torch_restcv.integrators.context import RenderContext  # noqa: E402

SCENES = {"cornell-box": "cornell-box/scene.xml", "veach-ajar": "veach-ajar/scene.xml",
          "veach-mis": "veach-mis/scene_tess.xml", "bathroom": "bathroom/scene.xml"}


class Recorder:
    """Wall-clock intervals of one frame: passes (name, t0, t1), compiled stage calls, Embree queries."""

    def __init__(self):
        self.on = False
        self.passes: list[tuple[str, float, float]] = []
        self.stages: list[tuple[str, float, float]] = []
        self.embree: list[tuple[float, float]] = []

    def clear(self):
        for intervals in (self.passes, self.stages, self.embree):
            intervals.clear()

    @contextlib.contextmanager
    def installed(self):
        """Wrap the three recorded calls for the duration of the block (the originals are put back after it);
        nothing is recorded while :attr:`on` is false."""
        rec = self
        timed, call = RenderContext.timed, compiled._CompiledStage.__call__
        intersect, occluded = EmbreeIntersector.intersect, EmbreeIntersector.occluded

        def timed_rec(ctx, stage, t0):
            if rec.on and "." not in stage:   # the passes; "di.shadow" and the like are parts of a pass
                rec.passes.append((stage, t0, time.perf_counter()))
            return timed(ctx, stage, t0)

        def call_rec(stage, *a, **k):
            if not rec.on or stage.fn is stage.eager:
                return call(stage, *a, **k)
            t0 = time.perf_counter()
            out = call(stage, *a, **k)
            rec.stages.append((stage.name, t0, time.perf_counter()))
            return out

        def query(fn):
            def wrapped(self, *a, **k):
                if not rec.on:
                    return fn(self, *a, **k)
                t0 = time.perf_counter()
                out = fn(self, *a, **k)
                rec.embree.append((t0, time.perf_counter()))
                return out
            return wrapped

        RenderContext.timed = timed_rec
        compiled._CompiledStage.__call__ = call_rec
        EmbreeIntersector.intersect, EmbreeIntersector.occluded = query(intersect), query(occluded)
        try:
            yield self
        finally:
            RenderContext.timed, compiled._CompiledStage.__call__ = timed, call
            EmbreeIntersector.intersect, EmbreeIntersector.occluded = intersect, occluded

    def frame(self, renderer) -> dict:
        """Render one frame of ``renderer`` recorded; its :meth:`budget`, with the frame's ``rays``."""
        self.clear()
        self.on = True
        try:
            t0 = time.perf_counter()
            frame = renderer.render_frame()
            t1 = time.perf_counter()
        finally:
            self.on = False
        return {**self.budget(t0, t1), "rays": int(frame.stats["rays"])}

    def budget(self, t_start: float, t_end: float) -> dict:
        """The frame's split: {pass: {"ms", "graphs", "embree", "calls"}} and {stage: {"ms", "embree", "calls"}}."""
        passes = [("frame", t_start, t_end)] + self.passes

        def owner(a: float, b: float, skip=None) -> str:
            """The innermost pass (other than ``skip``) whose interval holds [a, b]; the frame holds all."""
            inside = [p for p in passes if p is not skip and p[1] <= a and b <= p[2]]
            return min(inside, key=lambda p: p[2] - p[1])[0]

        out = defaultdict(lambda: {"ms": 0.0, "graphs": 0.0, "embree": 0.0, "calls": 0})
        nested = defaultdict(float)   # per pass, the time of the passes nested in it (restir_pt's "primary")
        for p in passes:
            out[p[0]]["ms"] += 1e3 * (p[2] - p[1])
            if p is not passes[0]:
                nested[owner(p[1], p[2], skip=p)] += 1e3 * (p[2] - p[1])
        stages = defaultdict(lambda: {"ms": 0.0, "embree": 0.0, "calls": 0})
        for name, a, b in self.stages:
            inner = sum(min(b, e1) - max(a, e0) for e0, e1 in self.embree if e0 < b and e1 > a)
            p = owner(a, b)
            out[p]["graphs"] += 1e3 * (b - a - inner)
            out[p]["calls"] += 1
            stages[name]["ms"] += 1e3 * (b - a)
            stages[name]["embree"] += 1e3 * inner
            stages[name]["calls"] += 1
        for a, b in self.embree:
            out[owner(a, b)]["embree"] += 1e3 * (b - a)
        for name, v in out.items():
            v["own"] = v["ms"] - nested.get(name, 0.0)
        return {"passes": dict(out), "stages": dict(stages)}


def _median_frame(budgets: list[dict]) -> dict:
    return sorted(budgets, key=lambda b: b["passes"]["frame"]["ms"])[len(budgets) // 2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["cornell-box"], choices=sorted(SCENES))
    ap.add_argument("--builtin", action="store_true", help="the built-in Cornell box (trc.scenes.cornell_box) instead")
    ap.add_argument("--scenes-dir", default=str(REPO.parent / "shared" / "scenes"))
    ap.add_argument("--res", nargs="+", type=int, default=[128], help="longer side in pixels")
    ap.add_argument("--methods", nargs="+", default=["pt", "restir_pt", "restcv"])
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--compile", choices=["off", "on"], default="on", help="RenderConfig.compile")
    ap.add_argument("--top", type=int, default=8, help="compiled stages listed per method")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    with Recorder().installed() as rec:
        return _run(a, rec)


def _run(a, rec: Recorder) -> int:
    jobs = [("cornell-box (built-in)", None)] if a.builtin else [(n, Path(a.scenes_dir) / SCENES[n]) for n in a.scenes]
    for label, path in jobs:
        if path is not None and not path.exists():
            print(f"{path} not found; skipped (--builtin renders the built-in Cornell box)", file=sys.stderr)
            continue
        for res in a.res:
            scene = trc.scenes.cornell_box(width=res, height=res) if path is None else trc.load_scene(str(path))
            cam = scene.camera
            w, h = (res, max(1, round(res * cam.height / cam.width))) if cam.width >= cam.height \
                else (max(1, round(res * cam.width / cam.height)), res)
            rs = {m: trc.Renderer(scene, trc.RenderConfig(method=m, width=w, height=h, max_depth=a.max_depth, threads=1,
                                                          seed=0, aovs=[], compile=a.compile)) for m in a.methods}
            for r in rs.values():
                for _ in range(3):
                    r.render_frame()
            budgets = {m: [] for m in rs}
            for _ in range(a.frames):
                for m, r in rs.items():
                    budgets[m].append(rec.frame(r))
            pt_ms = statistics.median(b["passes"]["frame"]["ms"] for b in budgets["pt"]) if "pt" in budgets else None
            print(f"\n## {label} {w}x{h}, compile {a.compile}, median of {a.frames} frames\n")
            print("| method | pass | ms | own ms (nested passes out) | compiled graphs | Embree | eager + Python | stage calls |")
            print("|---|---|---|---|---|---|---|---|")
            # (the whole-frame row: the shares of the frame, and the rays it traced in its last column)
            for m, bs in budgets.items():
                b = _median_frame(bs)
                frame_ms = b["passes"]["frame"]["ms"]
                ratio = f" ({frame_ms / pt_ms:.1f}x pt)" if pt_ms and m != "pt" else ""
                order = ["frame"] + sorted((p for p in b["passes"] if p != "frame"), key=lambda p: -b["passes"][p]["ms"])
                for p in order:
                    v = b["passes"][p]
                    rest = v["own"] - v["graphs"] - v["embree"]
                    name = f"{m}{ratio}" if p == "frame" else ""
                    own = v["own"]
                    print(f"| {name} | {p if p != 'frame' else 'outside the passes'} | "
                          f"{own if p == 'frame' else v['ms']:.1f} | {own:.1f} | {v['graphs']:.1f} | {v['embree']:.1f} | "
                          f"{rest:.1f} | {v['calls']} |")
                tot = {k: sum(v[k] for v in b["passes"].values()) for k in ("graphs", "embree")}
                print(f"| | **whole frame** | {frame_ms:.1f} | | {tot['graphs']:.1f} ({100 * tot['graphs'] / frame_ms:.0f} %) | "
                      f"{tot['embree']:.1f} ({100 * tot['embree'] / frame_ms:.0f} %) | "
                      f"{frame_ms - tot['graphs'] - tot['embree']:.1f} "
                      f"({100 * (frame_ms - tot['graphs'] - tot['embree']) / frame_ms:.0f} %) | "
                      f"{sum(v['calls'] for v in b['passes'].values())} calls, {b['rays']} rays |")
            for m, bs in budgets.items():
                b = _median_frame(bs)
                top = sorted(b["stages"].items(), key=lambda kv: -kv[1]["ms"])[:a.top]
                if top:
                    print(f"\n{m}: compiled stages by time: " + "; ".join(
                        f"{n} {v['ms']:.1f} ms ({v['calls']} calls, Embree {v['embree']:.1f})" for n, v in top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
