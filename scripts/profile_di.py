#!/usr/bin/env python3
"""Profile (not a test): the ReSTIR DI stages of ``restir_di`` / ``restir_pt`` / ``restcv`` frames,
optionally side by side with another checkout of the package.

Every (repository, method) pair runs in its own worker process (its own ``sys.path``, so two
checkouts of ``torch_restcv`` can be compared); the workers are warmed up, then asked for one frame
each in turn, ``--frames`` rounds, so that load on a shared machine hits all of them alike. The
table gives the median over the rounds of every ``frame.stats["time.*"]`` stage in ms (the
``di.*`` rows are the ReSTIR DI stages: ``di.light_candidates``, ``di.bsdf_candidate``, ``di.ris``,
``di.initial_visibility`` inside ``di.initial``; ``di.shadow`` / ``di.bsdf_ray`` are the Embree
parts of all of them; the script renders eager: with ``compile: on`` the initial pass is one graph and only
``di.initial`` is timed), the frame's CPU time (``cpu_total``, process time: less sensitive than the
wall-clock stages to other processes on a shared machine) and each method's frame time over the
``pt`` 1-spp frame of its checkout (wall and CPU).

    python scripts/profile_di.py --res 64                       # built-in Cornell box, this checkout
    python scripts/profile_di.py --res 128 --methods pt restir_di restir_pt --base /tmp/base
    python scripts/profile_di.py --scene ../shared/scenes/veach-ajar/scene.xml --res 128
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def worker(repo: str, method: str, scene: str, res: int, max_depth: int, warmup: int) -> None:
    """Render frames on request: one JSON line of stats per ``frame`` line read from stdin."""
    sys.path.insert(0, repo)
    import torch

    import torch_restcv as trc
    torch.set_num_threads(1)
    sc = (trc.scenes.cornell_box(scene.split(":", 1)[1], width=res, height=res) if scene.startswith("builtin:")
          else trc.load_scene(scene))
    cfg = trc.RenderConfig(method=method, width=res, height=res, spp=1, max_depth=max_depth, seed=0, threads=1, aovs=[])
    r = trc.Renderer(sc, cfg)
    for _ in range(warmup):
        r.render_frame()
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip() != "frame":
            break
        c0 = time.process_time()
        f = r.render_frame()
        stats = {k: v for k, v in f.stats.items() if k.startswith("time.")}
        stats["time.cpu_total"] = time.process_time() - c0
        print(json.dumps(stats), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="builtin:diffuse", help="builtin:<variant> or a scene file")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--max-depth", type=int, default=8)
    ap.add_argument("--methods", nargs="+", default=["pt", "restir_di", "restir_pt"])
    ap.add_argument("--base", default=None, help="another checkout to compare against (its repository root)")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--worker", nargs=2, metavar=("REPO", "METHOD"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    scene = args.scene if args.scene.startswith("builtin:") else str(Path(args.scene).resolve())
    if args.worker:
        worker(args.worker[0], args.worker[1], scene, args.res, args.max_depth, args.warmup)
        return
    repos = {"new": str(REPO)}
    if args.base:
        repos = {"base": str(Path(args.base).resolve()), **repos}
    procs = {}
    for tag, repo in repos.items():
        for m in args.methods:
            cmd = [sys.executable, __file__, "--worker", repo, m, "--scene", scene, "--res", str(args.res),
                   "--max-depth", str(args.max_depth), "--warmup", str(args.warmup)]
            p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=repo)
            procs[(tag, m)] = p
    for p in procs.values():   # sequential warm-up: wait until each worker is ready
        assert p.stdout.readline().strip() == "ready"
    runs: dict = {key: [] for key in procs}
    for _ in range(args.frames):
        for key, p in procs.items():   # interleaved: one frame of each worker per round
            p.stdin.write("frame\n")
            p.stdin.flush()
            runs[key].append(json.loads(p.stdout.readline()))
    for p in procs.values():
        p.stdin.close()
        p.wait()
    med = {key: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for key, rs in runs.items()}
    stages = sorted({k for m in med.values() for k in m}, key=lambda k: (k in ("time.total", "time.cpu_total"), k))
    cols = list(procs)
    print(f"scene {args.scene}, {args.res}x{args.res}, max_depth {args.max_depth}, median of {args.frames} frames (ms)")
    print(f"{'stage':28s}" + "".join(f"{t + ':' + m:>18s}" for t, m in cols))
    for s in stages:
        print(f"{s[5:]:28s}" + "".join(f"{med[c][s] * 1e3:18.1f}" if s in med[c] else f"{'-':>18s}" for c in cols))
    for tag in repos:
        if (tag, "pt") in med:
            for k in ("total", "cpu_total"):
                pt = med[(tag, "pt")][f"time.{k}"]
                print(f"{tag} ({k}): " + ", ".join(f"{m} / pt = {med[(tag, m)][f'time.{k}'] / pt:.2f}"
                                                    for m in args.methods if m != "pt"))


if __name__ == "__main__":
    main()
