#!/usr/bin/env python3
"""Compiled frames with and without the lane split (integrators/lane_split.py), side by side in one process.

    python scripts/lane_split_ab.py                                   # pt, restir_pt, restcv; Cornell box 128 px
    python scripts/lane_split_ab.py --methods pt --res 256 --spp 4 --frames 8
    python scripts/lane_split_ab.py --scenes veach-ajar --res 128 --methods restcv

For each scene, size and method two renderers are built with ``compile: on``, one with
``compiled.LANE_SPLIT = False`` and one with it on (each gets its own compiled stages), warmed up (3 frames:
the compile, and the temporal state), and then their frames alternate, so a load change hits both alike.
Prints the median ms/frame of each, their ratio, Embree's share of each frame (``embree_seconds`` over
``time.total``), and the largest difference of the two frames' colour (the two forms compile the same
arithmetic, so it is float rounding at most). One torch and one Embree thread,
max_depth 8, the methods' defaults. The first run of a process compiles every stage twice (minutes with a cold
inductor cache).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from torch_restcv.integrators import compiled  # noqa: E402

SCENES = {"cornell-box": "cornell-box/scene.xml", "veach-ajar": "veach-ajar/scene.xml",
          "veach-mis": "veach-mis/scene_tess.xml", "bathroom": "bathroom/scene.xml"}


def _renderer(scene, method: str, w: int, h: int, spp: int, max_depth: int, split: bool):
    compiled.LANE_SPLIT = split
    try:
        r = trc.Renderer(scene, trc.RenderConfig(method=method, width=w, height=h, spp=spp, max_depth=max_depth,
                                                 threads=1, seed=0, aovs=[], compile="on"))
        for _ in range(3):
            frame = r.render_frame()
    finally:
        compiled.LANE_SPLIT = True
    if frame.stats.get("compile.eager"):
        print(f"  ({method}, split {split}: stages left eager: {frame.stats['compile.eager']})", file=sys.stderr)
    return r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["cornell-box"], choices=sorted(SCENES))
    ap.add_argument("--scenes-dir", default=str(REPO.parent / "shared" / "scenes"))
    ap.add_argument("--res", nargs="+", type=int, default=[128], help="longer side in pixels")
    ap.add_argument("--methods", nargs="+", default=["pt", "restir_pt", "restcv"])
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--max-depth", type=int, default=8)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("| scene, size, method | without split (ms) | with split (ms) | ratio | Embree share | colour max abs diff |")
    print("|---|---|---|---|---|---|")
    for name in a.scenes:
        path = Path(a.scenes_dir) / SCENES[name]
        if not path.exists():
            print(f"{path} not found; skipped", file=sys.stderr)
            continue
        scene = trc.load_scene(str(path))
        for res in a.res:
            cw, ch = scene.camera.width, scene.camera.height
            w, h = (res, max(1, round(res * ch / cw))) if cw >= ch else (max(1, round(res * cw / ch)), res)
            for method in a.methods:
                t0 = time.perf_counter()
                rs = {s: _renderer(scene, method, w, h, a.spp, a.max_depth, s) for s in (False, True)}
                print(f"  ({name} {w}x{h} {method}: built and warmed up in {time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr)
                times = {s: [] for s in rs}
                embree = {s: [] for s in rs}
                colour = {}
                for _ in range(a.frames):
                    for s, r in rs.items():
                        frame = r.render_frame()
                        times[s].append(frame.stats["time.total"])
                        embree[s].append(frame.stats["embree_seconds"] / frame.stats["time.total"])
                        colour[s] = frame.color
                off, on = statistics.median(times[False]), statistics.median(times[True])
                share = " -> ".join(f"{statistics.median(embree[s]):.0%}" for s in (False, True))
                diff = float((colour[True] - colour[False]).abs().max())
                print(f"| {name} {w}x{h} {a.spp} spp, `{method}` | {1e3 * off:.1f} | {1e3 * on:.1f} | "
                      f"{off / on:.2f}x | {share} | {diff:.1e} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
