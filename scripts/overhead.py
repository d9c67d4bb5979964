#!/usr/bin/env python3
"""restcv frame time over restir_pt frame time, measured side by side (interleaved frames, one process).

    python scripts/overhead.py                         # cornell-box + veach-ajar, 128 px, 8 frames each
    python scripts/overhead.py --res 256 --frames 6 --scenes cornell-box

Both renderers are built first and warmed up; then their frames alternate, so a load change on
the machine hits both alike. Prints the median ms/frame of each method, the ratio, and the ratio
of the DI part alone (restcv_di over restir_di) and of the path part alone.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402

SCENES = {"cornell-box": "cornell-box/scene.xml", "veach-ajar": "veach-ajar/scene.xml",
          "veach-mis-colorized": "veach-mis-colorized/scene_tess.xml", "bathroom": "bathroom/scene.xml"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["cornell-box", "veach-ajar"], choices=sorted(SCENES))
    ap.add_argument("--res", type=int, default=128, help="longer image side")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch and Embree threads")
    ap.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "scenes")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    print("| scene | size | restir_pt ms | restcv ms | restcv / restir_pt | DI part | path part |")
    print("|---|---|---|---|---|---|---|")
    for name in args.scenes:
        scene = trc.load_scene(str(args.shared / SCENES[name]))
        w0, h0 = scene.camera.width, scene.camera.height
        w, h = (args.res, max(1, round(args.res * h0 / w0))) if w0 >= h0 else (max(1, round(args.res * w0 / h0)), args.res)
        rs = {m: trc.Renderer(scene, trc.RenderConfig(method=m, width=w, height=h, max_depth=8, aovs=[],
                                                       threads=args.threads)) for m in ("restir_pt", "restcv")}
        for _ in range(args.warmup):
            for r in rs.values():
                r.render_frame()
        t = {m: [] for m in rs}
        di = {m: [] for m in rs}
        for _ in range(args.frames):
            for m, r in rs.items():
                s = r.render_frame().stats
                t[m].append(s["time.total"])
                di[m].append(s.get("time.di", 0.0))
        med = {m: statistics.median(v) for m, v in t.items()}
        mdi = {m: statistics.median(v) for m, v in di.items()}
        path = {m: statistics.median([a - b for a, b in zip(t[m], di[m])]) for m in rs}
        print(f"| {name} | {w}x{h} | {1e3 * med['restir_pt']:.0f} | {1e3 * med['restcv']:.0f} | "
              f"{med['restcv'] / med['restir_pt']:.2f}x | {mdi['restcv'] / max(mdi['restir_pt'], 1e-9):.2f}x | "
              f"{path['restcv'] / max(path['restir_pt'], 1e-9):.2f}x |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
