#!/usr/bin/env python3
"""Benchmark: ``pt`` paths/s against Mitsuba 3 on the same scene, resolution, spp and max_depth.

Both renderers run in this one process, one after the other, with the same thread count, and the
script prints a table with our time, Mitsuba's time, the ratio (ours / Mitsuba's speed; > 1 means we
are faster), the share of our frame time spent inside Embree calls and the time per stage.

    python scripts/bench_pt.py                       # cornell-box + veach-ajar, 256x256, 16 spp
    python scripts/bench_pt.py --res 128 --spp 4 --scenes cornell-box --json out/bench_pt.json

Mitsuba's ``llvm_ad_rgb`` variant is used where it loads (needs Debian's libllvm19), else ``scalar_rgb``
(much slower; the ratio is then labelled with the variant). Its first render (JIT compilation) is
excluded from the timing, as is our scene build.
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

SCENES = {
    "cornell-box": "cornell-box/scene.xml",
    "veach-ajar": "veach-ajar/scene.xml",
    "veach-mis": "veach-mis/scene_tess.xml",
    "bathroom": "bathroom/scene.xml",
    "staircase": "staircase/scene.xml",
}


def mitsuba_variant(requested: str | None):
    import mitsuba as mi

    for v in ([requested] if requested else ["llvm_ad_rgb", "scalar_rgb"]):
        try:
            mi.set_variant(v)
            return mi, v
        except Exception:  # noqa: BLE001 - any failure to load a variant means: try the next
            continue
    raise SystemExit("no usable Mitsuba variant")


def bench_scene(name: str, path: Path, res: int, spp: int, max_depth: int, repeats: int, mi, variant: str) -> dict:
    # Keep the scene's aspect ratio, longer side = res.
    scene = trc.load_scene(str(path))
    w0, h0 = scene.camera.width, scene.camera.height
    w, h = (res, max(1, round(res * h0 / w0))) if w0 >= h0 else (max(1, round(res * w0 / h0)), res)
    cfg = trc.RenderConfig(method="pt", width=w, height=h, spp=spp, max_depth=max_depth, aovs=[])
    r = trc.Renderer(scene, cfg)
    r.render_frame()  # warm-up
    times, stages, embree = [], {}, []
    for _ in range(repeats):
        f = r.render_frame()
        times.append(f.stats["time.total"])
        embree.append(f.stats["embree_seconds"] / f.stats["time.total"])
        for k, v in f.stats.items():
            if k.startswith("time."):
                stages.setdefault(k, []).append(v)
    ours = sorted(times)[len(times) // 2]

    ms = mi.load_file(str(path), resx=w, resy=h, spp=spp)
    integ = mi.load_dict({"type": "path", "max_depth": max_depth})
    mi.render(ms, integrator=integ, spp=spp, seed=0)  # JIT / warm-up
    mt = []
    for i in range(repeats):
        t0 = time.perf_counter()
        img = mi.render(ms, integrator=integ, spp=spp, seed=i + 1)
        _ = float(img.numpy().mean())  # force evaluation
        mt.append(time.perf_counter() - t0)
    theirs = sorted(mt)[len(mt) // 2]
    paths = w * h * spp
    return {
        "scene": name, "width": w, "height": h, "spp": spp, "max_depth": max_depth, "triangles": scene.num_triangles,
        "ours_s": ours, "mitsuba_s": theirs, "mitsuba_variant": variant,
        "ours_paths_per_s": paths / ours, "mitsuba_paths_per_s": paths / theirs, "ratio": theirs / ours,
        "embree_share": sorted(embree)[len(embree) // 2],
        "stages_s": {k: sorted(v)[len(v) // 2] for k, v in stages.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["cornell-box", "veach-ajar"], choices=sorted(SCENES))
    ap.add_argument("--scenes-dir", default=str(REPO.parent / "shared" / "scenes"))
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb, else scalar_rgb)")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    mi, variant = mitsuba_variant(args.variant)
    rows = []
    for name in args.scenes:
        path = Path(args.scenes_dir) / SCENES[name]
        if not path.exists():
            print(f"skip {name}: {path} not found")
            continue
        rows.append(bench_scene(name, path, args.res, args.spp, args.max_depth, args.repeats, mi, variant))
    print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}, Mitsuba {mi.__version__} ({variant})\n")
    print("| scene | res | spp | max_depth | ours (s) | Mitsuba (s) | ours Mpaths/s | Mitsuba Mpaths/s | ratio | Embree share |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['width']}x{r['height']} | {r['spp']} | {r['max_depth']} | {r['ours_s']:.3f} | {r['mitsuba_s']:.3f} | "
              f"{r['ours_paths_per_s'] / 1e6:.3f} | {r['mitsuba_paths_per_s'] / 1e6:.3f} | {r['ratio']:.2f}x | {100 * r['embree_share']:.0f}% |")
    for r in rows:
        print(f"\n{r['scene']} stages: " + ", ".join(f"{k[5:]} {v * 1e3:.0f} ms" for k, v in r["stages_s"].items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
