#!/usr/bin/env python3
"""Benchmark (not a test): frame time of ``restir_pt`` against ``pt`` at 1 spp, split per stage.

Both methods run in this one process, one after the other, on the same scene, resolution, max_depth
and thread count. Each is warmed up for ``--warmup`` frames (ReSTIR PT then has temporal history),
then ``--frames`` frames are timed; the table gives the mean per stage (``frame.stats["time.*"]``:
primary, paths / candidates, temporal, spatial, aovs), the frame total, the share of the frame spent
inside Embree calls (``embree_seconds``, host copies included) and the rays per frame.

    python scripts/bench_restir_pt.py                               # cornell-box, 256x256
    python scripts/bench_restir_pt.py --scenes cornell-box veach-ajar --res 128 --moving
    python scripts/bench_restir_pt.py --json out/bench_restir_pt.json

``--moving`` orbits the camera by 0.25 degrees per frame around the scene's view target (a point 3
units ahead of the camera), so temporal reuse sees real reprojection.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402

SCENES = {"cornell-box": "cornell-box/scene.xml", "veach-ajar": "veach-ajar/scene.xml"}
STAGES = ("primary", "paths", "candidates", "temporal", "spatial", "aovs")


def _orbit_for(camera, degrees_per_frame: float = 0.25):
    from torch_restcv.scene.animation import Animation, orbit

    m = camera.to_world.double().cpu()
    o, fwd, up = m[:3, 3], m[:3, 2], m[:3, 1]
    c = o + 3.0 * fwd
    # Orbit about the camera's up axis through c, starting at the scene camera's position.
    r_vec = o - c
    h = float(r_vec @ up)
    flat = r_vec - h * up
    return Animation(camera=orbit(c.tolist(), float(flat.norm()), h, degrees_per_frame, up=up.tolist(),
                                  start_degrees=0.0))


def bench(scene, method: str, res: int, max_depth: int, frames: int, warmup: int, threads: int, moving: bool) -> dict:
    cfg = trc.RenderConfig(method=method, width=res, height=res, spp=1, max_depth=max_depth, seed=0,
                           threads=threads, aovs=[])
    anim = _orbit_for(scene.camera) if moving else None
    r = trc.Renderer(scene, cfg, animation=anim)
    for _ in range(warmup):
        r.render_frame()
    acc: dict[str, float] = {}
    for _ in range(frames):
        f = r.render_frame()
        for k, v in f.stats.items():
            if k.startswith("time.") or k in ("embree_seconds", "rays"):
                acc[k] = acc.get(k, 0.0) + float(v)
    return {k: v / frames for k, v in acc.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["cornell-box"], choices=sorted(SCENES))
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--frames", type=int, default=3, help="timed frames per method")
    ap.add_argument("--warmup", type=int, default=1, help="untimed frames first (temporal history)")
    ap.add_argument("--threads", type=int, default=0, help="Embree threads (0: all cores)")
    ap.add_argument("--torch-threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument("--moving", action="store_true", help="orbit the camera (0.25 deg/frame)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    shared = REPO.parent / "shared" / "scenes"
    results = {}
    for name in args.scenes:
        path = shared / SCENES[name]
        if not path.exists():
            print(f"skip {name}: {path} not found", file=sys.stderr)
            continue
        scene = trc.load_scene(str(path), resx=args.res, resy=args.res)
        results[name] = {m: bench(scene, m, args.res, args.max_depth, args.frames, args.warmup, args.threads, args.moving)
                         for m in ("pt", "restir_pt")}
    print(f"\n{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), {args.res}x{args.res}, max_depth {args.max_depth}, 1 spp, "
          f"mean of {args.frames} frames after {args.warmup} warm-up{', moving camera' if args.moving else ''}\n")
    cols = ["scene", "stage", "pt (ms)", "restir_pt (ms)", "restir_pt / pt"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("---" for _ in cols) + "|")
    for name, rr in results.items():
        pt, rp = rr["pt"], rr["restir_pt"]
        rows = [(s, pt.get(f"time.{s}"), rp.get(f"time.{s}")) for s in STAGES]
        rows = [row for row in rows if row[1] is not None or row[2] is not None]
        rows.append(("**total**", pt["time.total"], rp["time.total"]))
        for stage, a, b in rows:
            fa = "-" if a is None else f"{1e3 * a:.1f}"
            fb = "-" if b is None else f"{1e3 * b:.1f}"
            ratio = f"{b / a:.2f}" if a and b else ""
            print(f"| {name} | {stage} | {fa} | {fb} | {ratio} |")
        ea, eb = pt["embree_seconds"] / pt["time.total"], rp["embree_seconds"] / rp["time.total"]
        print(f"| {name} | Embree share | {100 * ea:.0f}% | {100 * eb:.0f}% | |")
        print(f"| {name} | Mrays / frame | {pt['rays'] / 1e6:.2f} | {rp['rays'] / 1e6:.2f} | {rp['rays'] / pt['rays']:.2f} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
