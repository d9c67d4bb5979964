#!/usr/bin/env python3
"""Profile one frame (not a test): where the time of ``pt`` / ``restir_pt`` / ``restcv`` goes.

Renders ``--warmup`` frames, then profiles ``--frames`` frames with either the Python profiler
(``--tool cprofile``, default: functions by own time and by cumulative time) or torch's operator
profiler (``--tool torch``: aten ops by self CPU time, which shows the cost of each kind of
elementwise op, gather and reduction). Prints the frame's stage timings and the Embree share first.

    python scripts/profile_frame.py --method pt --scene cornell-box --res 128
    python scripts/profile_frame.py --method restcv --scene veach-ajar --tool torch --top 30
    python scripts/profile_frame.py --builtin diffuse --method pt --res 64 --no-specialize
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402

SCENES = {"cornell-box": "cornell-box/scene.xml", "veach-ajar": "veach-ajar/scene.xml",
          "veach-mis": "veach-mis/scene_tess.xml", "bathroom": "bathroom/scene.xml", "staircase": "staircase/scene.xml"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="cornell-box", choices=sorted(SCENES))
    ap.add_argument("--builtin", default=None, help="use the built-in Cornell box variant instead (diffuse, glossy, plastic)")
    ap.add_argument("--scenes-dir", default=str(REPO.parent / "shared" / "scenes"))
    ap.add_argument("--method", default="pt")
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--spp", type=int, default=1)
    ap.add_argument("--jitter", action="store_true")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (Embree threads follow RenderConfig.threads=1 too)")
    ap.add_argument("--tool", choices=["cprofile", "torch"], default="cprofile")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--no-specialize", action="store_true", help="RenderConfig.specialize = False (every stage on)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.builtin:
        scene = trc.scenes.cornell_box(args.builtin, width=args.res, height=args.res)
    else:
        path = Path(args.scenes_dir) / SCENES[args.scene]
        if not path.exists():
            raise SystemExit(f"{path} not found (use --builtin diffuse)")
        scene = trc.load_scene(str(path))
    cfg = trc.RenderConfig(method=args.method, width=args.res, height=args.res, spp=args.spp, jitter=args.jitter, max_depth=args.max_depth,
                           seed=0, threads=args.threads, specialize=not args.no_specialize)
    r = trc.Renderer(scene, cfg)
    for _ in range(args.warmup):
        r.render_frame()
    print(f"skipped stages: {', '.join(r.pipeline.skipped()) or '(none)'}")
    if args.tool == "cprofile":
        pr = cProfile.Profile()
        pr.enable()
        frames = [r.render_frame() for _ in range(args.frames)]
        pr.disable()
    else:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            frames = [r.render_frame() for _ in range(args.frames)]
    f = frames[-1]
    total = f.stats["time.total"]
    print(f"frame {total * 1e3:.1f} ms, Embree {100 * f.stats['embree_seconds'] / total:.0f}%, rays {f.stats['rays']}")
    print("stages: " + ", ".join(f"{k[5:]} {v * 1e3:.1f} ms" for k, v in f.stats.items() if k.startswith("time.")))
    if args.tool == "cprofile":
        for key in ("tottime", "cumulative"):
            s = io.StringIO()
            pstats.Stats(pr, stream=s).sort_stats(key).print_stats(args.top)
            print(s.getvalue())
    else:
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top))


if __name__ == "__main__":
    main()
