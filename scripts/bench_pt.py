#!/usr/bin/env python3
"""Benchmark: ``pt`` paths/s against Mitsuba 3 on the same scene, resolution, spp and max_depth.

A thin wrapper over :mod:`torch_restcv.bench` (the Mitsuba code lives in ``torch_restcv/bench/mitsuba.py``,
the per-frame measurement in ``torch_restcv/bench/measure.py``); ``torch-restcv bench`` is the full suite
(errors against references, equal-time tables, plots). This script only prints the speed table.

    python scripts/bench_pt.py                       # cornell-box + veach-ajar, 256x256, 16 spp
    python scripts/bench_pt.py --res 128 --spp 4 --scenes cornell-box --json out/bench_pt.json

Mitsuba's ``llvm_ad_rgb`` variant is used where it loads (needs Debian's libllvm19), else ``scalar_rgb``.
Its first render (JIT compilation) is excluded from the timing, as is our scene build and one warm-up frame.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

import torch_restcv as trc  # noqa: E402
from torch_restcv.bench.config import entry_resolution  # noqa: E402
from torch_restcv.bench.measure import machine_info, measure_series  # noqa: E402
from torch_restcv.bench.mitsuba import MitsubaBaseline, mitsuba_variant  # noqa: E402

SCENES = {
    "cornell-box": "cornell-box/scene.xml",
    "veach-ajar": "veach-ajar/scene.xml",
    "veach-mis": "veach-mis/scene_tess.xml",
    "bathroom": "bathroom/scene.xml",
    "staircase": "staircase/scene.xml",
}


def bench_scene(name: str, path: Path, res: int, spp: int, max_depth: int, repeats: int, mi, variant: str) -> dict:
    scene = trc.load_scene(str(path))
    w, h = entry_resolution(res, scene.camera.width, scene.camera.height)  # longer side = res
    cfg = trc.RenderConfig(method="pt", width=w, height=h, spp=spp, max_depth=max_depth, aovs=[])
    ours, _ = measure_series(scene, cfg, frames=repeats, warmup=1, ref=None, metrics=[])
    _, times = MitsubaBaseline(mi, variant, name, path, {}, w, h, max_depth).timed(spp, repeats)
    ours_s, theirs = ours["ms"]["median"] / 1e3, float(np.median(times))
    paths = w * h * spp
    return {
        "scene": name, "width": w, "height": h, "spp": spp, "max_depth": max_depth, "triangles": scene.num_triangles,
        "ours_s": ours_s, "mitsuba_s": theirs, "mitsuba_variant": variant,
        "ours_paths_per_s": paths / ours_s, "mitsuba_paths_per_s": paths / theirs, "ratio": theirs / ours_s,
        "embree_share": ours["embree_share"], "stages_s": {k: v / 1e3 for k, v in ours["stages_ms"].items()},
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
    try:
        mi, variant = mitsuba_variant(args.variant)
    except RuntimeError as e:
        raise SystemExit(str(e)) from None
    rows = []
    for name in args.scenes:
        path = Path(args.scenes_dir) / SCENES[name]
        if not path.exists():
            print(f"skip {name}: {path} not found")
            continue
        rows.append(bench_scene(name, path, args.res, args.spp, args.max_depth, args.repeats, mi, variant))
    m = machine_info()
    print(f"\nmachine: {m['cpu']}, {m['cores']} cores, torch {m['torch']}, threads {m['torch_threads']}, "
          f"Mitsuba {mi.__version__} ({variant}), git {(m['git'] or '?')[:10]}\n")
    print("| scene | res | spp | max_depth | ours (s) | Mitsuba (s) | ours Mpaths/s | Mitsuba Mpaths/s | ratio | Embree share |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['width']}x{r['height']} | {r['spp']} | {r['max_depth']} | {r['ours_s']:.3f} | {r['mitsuba_s']:.3f} | "
              f"{r['ours_paths_per_s'] / 1e6:.3f} | {r['mitsuba_paths_per_s'] / 1e6:.3f} | {r['ratio']:.2f}x | {100 * r['embree_share']:.0f}% |")
    for r in rows:
        print(f"\n{r['scene']} stages: " + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in r["stages_s"].items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
