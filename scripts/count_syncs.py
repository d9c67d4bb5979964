#!/usr/bin/env python3
"""Host-syncing torch ops per frame, by kind, beside the frame's Embree batches.

    python scripts/count_syncs.py                               # built-in Cornell box, 16x16, depth 8
    python scripts/count_syncs.py --methods pt restcv --res 64 --variant glossy

Uses ``RenderConfig.count_syncs`` (a torch dispatch mode, torch_restcv/syncs.py); prints one row
per method with the counts of its last frame (after ``--frames - 1`` warm-up frames, so temporal
reuse is on).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch_restcv as trc  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--methods", nargs="+", default=["pt", "restir_pt", "restcv"])
    ap.add_argument("--variant", default="diffuse", help="built-in Cornell box variant")
    ap.add_argument("--res", type=int, default=16)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--frames", type=int, default=2)
    args = ap.parse_args(argv)
    scene = trc.scenes.cornell_box(args.variant, width=args.res, height=args.res)
    kinds = ["nonzero", "item", "unique", "index(bool)", "masked_select", "repeat_interleave", "bincount"]
    print("| method | total | " + " | ".join(kinds) + " | embree_batches |")
    print("|---" * (len(kinds) + 3) + "|")
    for m in args.methods:
        cfg = trc.RenderConfig(method=m, width=args.res, height=args.res, max_depth=args.max_depth, seed=0,
                               count_syncs=True, threads=1)
        r = trc.Renderer(scene, cfg)
        for _ in range(args.frames):
            s = r.render_frame().stats["syncs"]
        print(f"| {m} | {s['total']} | " + " | ".join(str(s.get(k, 0)) for k in kinds) + f" | {s['embree_batches']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
