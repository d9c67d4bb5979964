#!/usr/bin/env python3
"""Study (not a test): ReSTIR DI error at equal time as a function of ``di.light_candidates``.

For every scene and candidate count K, ``--seqs`` sequences of ``--frames`` frames (static camera) are
rendered with ``restir_di``; the error of a frame is its relMSE against a converged ``pt``
(max_depth 2) reference, ``mean((x - ref)^2 / (ref^2 + 1e-2))`` minus the reference's own share,
averaged over the frames after ``--skip`` warm-up frames and over the sequences. Frame time is CPU
time (``time.process_time``, robust against other processes on a shared machine; torch and Embree
run single-threaded). The figure of merit is ``relMSE x time`` (inverse efficiency: lower is
better; equal-time relMSE ratios are ratios of it when error falls as 1 / time).

    python scripts/di_candidates.py --res 64 --counts 4 8 16 32
    python scripts/di_candidates.py --scenes builtin:diffuse ../shared/scenes/veach-ajar/scene.xml
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402


def _scene(name: str, res: int):
    if name.startswith("builtin:"):
        return trc.scenes.cornell_box(name.split(":", 1)[1], width=res, height=res)
    return trc.load_scene(name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=["builtin:diffuse"])
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--counts", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--method", default="restir_di")
    ap.add_argument("--seqs", type=int, default=3)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--skip", type=int, default=3)
    ap.add_argument("--ref-spp", type=int, default=1024)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for name in args.scenes:
        sc = _scene(name, args.res)
        base = dict(width=args.res, height=args.res, aovs=[], threads=1, max_depth=2)
        ref = trc.render_reference(sc, trc.RenderConfig(method="pt", seed=99, **base), spp=args.ref_spp, passes=32)
        R, V = ref.color.numpy().astype(np.float64), ref.variance.numpy().astype(np.float64)
        den = R ** 2 + 1e-2
        ref_share = float(np.mean(V / den))
        rows = []
        for K in (args.counts if R.any() else []):
            errs, times = [], []
            for s in range(args.seqs):
                cfg = trc.RenderConfig(method=args.method, seed=11 + s, di={"light_candidates": K}, **base)
                r = trc.Renderer(sc, cfg)
                for f in range(args.frames):
                    t0 = time.process_time()
                    img = r.render_frame().color.numpy().astype(np.float64)
                    dt = time.process_time() - t0
                    if f >= args.skip:
                        errs.append(float(np.mean((img - R) ** 2 / den)) - ref_share)
                        times.append(dt)
            rows.append((K, float(np.mean(errs)), float(np.median(times))))
        print(f"{name} {args.res}x{args.res} {args.method}: reference mean {R.mean():.3g}, its relMSE share {ref_share:.2e}")
        if not R.any():
            print("  (black reference: no direct light reaches the visible surfaces; nothing to compare)")
            continue
        print(f"{'K':>4s} {'relMSE':>10s} {'frame ms':>9s} {'relMSE x s':>11s} {'vs K=' + str(rows[-1][0]):>8s}")
        for K, e, t in rows:
            print(f"{K:4d} {e:10.3e} {t * 1e3:9.1f} {e * t:11.3e} {e * t / (rows[-1][1] * rows[-1][2]):8.2f}")


if __name__ == "__main__":
    main()
