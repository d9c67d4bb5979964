#!/usr/bin/env python
"""Accuracy sweep (a benchmark, not a test): random scenes x every unbiased method, bias-tested.

For each random scene (``torch_restcv.testing.generate_scene(seed)``, seeds ``--seed0 ..``):

* ``pt`` (jittered primary rays, box filter) against Mitsuba 3 (``path``, ``scalar_rgb``) on the
  static file: both are the mean of ``--passes`` independent passes, each side's variance from the
  spread of its passes.
* every reuse method at steady state (frame ``--frames`` of ``--sequences`` independent sequences,
  rendered as the replicas of one render, with the scene's camera / object motion when it has one) against our converged pixel-centre ``pt``
  at the last frame's camera and geometry (Mitsuba's film integrates the pixel, the V-buffer methods
  see the pixel centre: like is compared with like).

Statistics (``torch_restcv.testing.stats``): B x B block sums and the image total, per channel,
z from the spread of the independent estimates plus the reference's variance, two-sided p from
t(n - 1), Holm-Bonferroni per method over scenes x channels x (blocks + total) at ``--alpha``.
The table gives per scene and method the largest |z| (``*``: a hypothesis Holm rejects); the
script exits 1 when any method fails, 0 otherwise. ``const_ratio`` runs with one CV update round
(the README claims unbiasedness only there).

Every unit of work (a scene's references, one scene x method) is cached as ``.npz`` under
``--out`` (keyed by its settings), so an interrupted sweep resumes, and ``--report`` alone prints
the table of what is there. Units run in ``--jobs`` processes (one torch / Embree thread each),
scene by scene, a scene's cheap units (references, DI methods) first.
The DI methods are compared with ``pt`` at ``max_depth`` 2 (what they estimate).

    nice -n 10 python scripts/accuracy_sweep.py --scenes 20 --size 16 --jobs 2 --out out/accuracy_sweep
    python scripts/accuracy_sweep.py --scenes 20 --out out/accuracy_sweep --report
    python scripts/accuracy_sweep.py --scenes 1 --seed0 7 --methods restcv --sequences 8 --frames 4   # a quick look
"""
from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("torch_restcv") is None:   # a checkout that is not installed
    sys.path.insert(0, str(REPO))

REUSE_METHODS = ["restir_di", "restcv_di", "restir_pt", "decoupled", "stcv", "restcv", "const_ratio"]
ALL_METHODS = ["pt", *REUSE_METHODS]
DI_METHODS = ("restir_di", "restcv_di")   # compared with pt at max_depth 2


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=20, help="number of random scenes (seeds seed0 .. seed0 + scenes - 1)")
    p.add_argument("--seed0", type=int, default=0, help="first scene seed")
    p.add_argument("--size", type=int, default=16, help="image width = height")
    p.add_argument("--methods", nargs="+", default=ALL_METHODS, choices=ALL_METHODS)
    p.add_argument("--sequences", type=int, default=32, help="independent sequences per reuse method (>= 2)")
    p.add_argument("--frames", type=int, default=24, help="frames per sequence; the last is measured (steady state)")
    p.add_argument("--passes", type=int, default=32, help="independent passes of each reference")
    p.add_argument("--ref-spp", type=int, default=2048, help="spp of our pixel-centre pt reference")
    p.add_argument("--pt-spp", type=int, default=2048, help="spp of our jittered pt compared with Mitsuba")
    p.add_argument("--mitsuba-spp", type=int, default=4096, help="spp of the Mitsuba reference")
    p.add_argument("--average", type=int, default=1,
                   help="static scenes: each sequence contributes the mean of its last K frames (still unbiased; "
                        "turns two-point pixels, e.g. a light seen through glass, into binomials whose spread the "
                        "sequences estimate); moving scenes always use the last frame (one reference pose)")
    p.add_argument("--radius", type=float, default=6.0, help="spatial reuse radius in pixels (DI and PT), for small images")
    p.add_argument("--block", type=int, default=4, help="block side for the block sums")
    p.add_argument("--delta-lights", action="store_true",
                   help="scenes with point / spot / directional lights too (generate_scene(..., delta_lights=True))")
    p.add_argument("--textured-emitters", action="store_true",
                   help="quad lights with EXR radiance textures (generate_scene(..., textured_emitters=True))")
    p.add_argument("--lights", default=None,
                   help="one lighting of torch_restcv.testing.LIGHTINGS (e.g. environment+delta: no area light); "
                        "overrides --delta-lights / --textured-emitters")
    p.add_argument("--alpha", type=float, default=0.01, help="family-wise level per method (Holm-Bonferroni)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--out", type=Path, default=REPO / "out" / "accuracy_sweep")
    p.add_argument("--report", action="store_true", help="only print the table of the cached results")
    a = p.parse_args(argv)
    if a.sequences < 2 or a.passes < 2:
        p.error("--sequences and --passes must be >= 2 (the bounds come from their spread)")
    if a.size % a.block:
        p.error(f"--size {a.size} must be a multiple of --block {a.block}")
    return a


# ---- Units of work -------------------------------------------------------------------------------
def _key(args, *parts) -> str:
    """File stem of a unit: readable prefix + hash of every setting that changes its result."""
    settings = dict(size=args.size, frames=args.frames, passes=args.passes, ref_spp=args.ref_spp, pt_spp=args.pt_spp,
                    mitsuba_spp=args.mitsuba_spp, sequences=args.sequences, radius=args.radius, replicas=True,
                    negative="keep")
    if args.average != 1:
        settings["average"] = args.average
    if args.delta_lights:
        settings["delta_lights"] = True
    if args.textured_emitters:
        settings["textured_emitters"] = True
    if args.lights:
        settings["lights"] = args.lights
    h = hashlib.sha256(json.dumps([settings, parts], sort_keys=True).encode()).hexdigest()[:10]
    return "_".join(str(p) for p in parts) + "_" + h


def _scene(args, seed):
    from torch_restcv.testing import generate_scene

    kind = "_".join(k for k, on in (("delta", args.delta_lights), ("textured", args.textured_emitters)) if on) or "plain"
    if args.lights:
        kind = args.lights.replace("+", "_")
    return generate_scene(seed, args.out / "scenes" / kind, width=args.size, height=args.size, frames=args.frames,
                          delta_lights=args.delta_lights, textured_emitters=args.textured_emitters, lights=args.lights)


def _mitsuba_reference(args, rs):
    import mitsuba as mi

    mi.set_variant("scalar_rgb")   # llvm_ad_rgb aborts in LLVM's instruction selection (fminimum) on these scenes
    scene = mi.load_file(str(rs.xml))
    spp = max(1, args.mitsuba_spp // args.passes)
    imgs = np.stack([np.array(mi.render(scene, spp=spp, seed=k), np.float64)[..., :3] for k in range(args.passes)])
    return imgs.mean(0), imgs.var(0, ddof=1) / args.passes


def _cfg(args, rs, method, seed, **kw):
    import torch_restcv as trc

    kw.setdefault("max_depth", rs.max_depth)
    # negative: keep, the raw estimate (the default clamp of the CV methods is biased by design,
    # docs/negative-pixels.md; under it stcv fails this sweep on the first random scene).
    return trc.RenderConfig(method=method, seed=seed, aovs=[], threads=1, pt_reuse={"radius": args.radius},
                            di={"radius": args.radius}, negative="keep", **kw)


def run_unit(job):
    """One unit: ``("refs", seed)`` or ``(method, seed)``; writes its .npz and returns (name, seconds)."""
    import torch

    torch.set_num_threads(1)
    args, what, seed = job
    path = args.out / "units" / (_key(args, what, seed) + ".npz")
    if path.exists():
        return path.stem, 0.0
    t0 = time.perf_counter()
    import torch_restcv as trc
    from torch_restcv.io import atomic_write

    rs = _scene(args, seed)
    if what == "refs":
        mi_mean, mi_var = _mitsuba_reference(args, rs)
        static = rs.load()
        pt = trc.render_reference(static, _cfg(args, rs, "pt", 7, jitter=True), spp=args.pt_spp, passes=args.passes)
        final = rs.load(frame=rs.frames - 1)
        ref = trc.render_reference(final, _cfg(args, rs, "pt", 8), spp=args.ref_spp, passes=args.passes)
        # The DI methods estimate emission seen directly + direct light: pt at max_depth 2.
        di = trc.render_reference(final, _cfg(args, rs, "pt", 9, max_depth=min(rs.max_depth, 2)), spp=args.ref_spp,
                                  passes=args.passes)
        data = dict(mitsuba=mi_mean, mitsuba_var=mi_var, pt=pt.color.double().numpy(), pt_var=pt.variance.double().numpy(),
                    ref=ref.color.double().numpy(), ref_var=ref.variance.double().numpy(),
                    ref_di=di.color.double().numpy(), ref_di_var=di.variance.double().numpy())
    else:
        scene = trc.load_scene(rs.xml)
        # The sequences are the replicas of one render (RenderConfig.replicas: independent, no reuse
        # across them, tests/test_replicas.py), several times cheaper than one Renderer each.
        r = trc.Renderer(scene, _cfg(args, rs, what, 1000, replicas=args.sequences), animation=rs.animation)
        k = 1 if rs.animation is not None else max(1, min(args.average, args.frames))
        acc = 0.0
        for f in range(args.frames):
            fr = r.render_frame()
            if f >= args.frames - k:
                acc = acc + fr.color.double().numpy() / k
        cw = [float(fr.stats.get("restir_pt.center_weight", [float("nan")])[-1])]
        bad = sum(fr.stats["nonfinite"].values())
        data = dict(frames=acc, center_weight=np.array(cw), nonfinite=np.array(bad))
    atomic_write(path, lambda p: np.savez(p, **data))
    return path.stem, time.perf_counter() - t0


# ---- Statistics and the table --------------------------------------------------------------------
def collect(args, seeds):
    """{method: {seed: z (B + 1, C)}} for the units present, and the dof of each method's test."""
    from torch_restcv.testing.stats import z_scores, z_scores_of_means

    z, dof = {m: {} for m in args.methods}, {}
    for seed in seeds:
        rp = args.out / "units" / (_key(args, "refs", seed) + ".npz")
        if not rp.exists():
            continue
        refs = np.load(rp)
        if "pt" in args.methods:
            z["pt"][seed] = z_scores_of_means(refs["pt"], refs["pt_var"], refs["mitsuba"], refs["mitsuba_var"], args.block)
            dof["pt"] = args.passes - 1
        for m in args.methods:
            up = args.out / "units" / (_key(args, m, seed) + ".npz")
            if m == "pt" or not up.exists():
                continue
            u = np.load(up)
            ref, var = (refs["ref_di"], refs["ref_di_var"]) if m in DI_METHODS else (refs["ref"], refs["ref_var"])
            z[m][seed] = z_scores(u["frames"], ref, var, args.block)
            dof[m] = args.sequences - 1
    return z, dof


def report(args, seeds) -> bool:
    """Print the table; True when every method passes on every scene present."""
    from torch_restcv.testing.scenegen import RandomScene  # noqa: F401  (documentation of the summary fields)
    from torch_restcv.testing.stats import holm_adjusted, p_values

    z, dof = collect(args, seeds)
    ok_all = True
    fails = []
    holm = {}
    for m in args.methods:
        if not z[m]:
            continue
        ss = sorted(z[m])
        p = np.stack([p_values(z[m][s], dof[m]) for s in ss])       # (S, B + 1, C)
        adj = holm_adjusted(p)
        holm[m] = {s: adj[i] for i, s in enumerate(ss)}
        for i, s in enumerate(ss):
            rej = np.isfinite(adj[i]) & (adj[i] <= args.alpha)
            if rej.any():
                ok_all = False
                b, c = np.argwhere(rej)[0]
                where = "total" if b == adj.shape[1] - 1 else f"block {b}"
                fails.append(f"{m} scene {s}: {int(rej.sum())} rejected, first {where} channel {'RGB'[c]} "
                             f"z {z[m][s][b, c]:+.2f} (Holm p {adj[i][b, c]:.2g})")
    header = f"{'seed':>4} {'kind':<5} {'d':>1} {'mot':<3} " + " ".join(f"{m:>11}" for m in args.methods)
    print(header)
    for s in seeds:
        info = _summary(args, s)
        cells = []
        for m in args.methods:
            if s not in z[m]:
                cells.append(f"{'-':>11}")
                continue
            zz = z[m][s]
            rej = np.isfinite(holm[m][s]) & (holm[m][s] <= args.alpha)
            tested = np.abs(zz[~np.isnan(zz)])
            worst = float(tested.max()) if tested.size else float("nan")
            cells.append(f"{worst:>10.2f}{'*' if rej.any() else ' '}")
        print(f"{s:>4} {info.get('kind', '?'):<5} {info.get('max_depth', '?'):>1} "
              f"{'yes' if info.get('motion') else 'no':<3} " + " ".join(cells))
    line = []
    for m in args.methods:
        if m not in holm:
            line.append(f"{'-':>11}")
            continue
        mins = np.nanmin(np.stack(list(holm[m].values())))
        line.append(f"{'FAIL' if mins <= args.alpha else 'pass':>5} {mins:5.2g}")
    print(f"{'Holm min p / verdict':<15} " + " ".join(f"{c:>11}" for c in line))
    print(f"cells: max |z| over {args.block}x{args.block} blocks + image total, 3 channels; * = Holm rejects at "
          f"alpha {args.alpha} (per method over scenes x channels x blocks); n = {args.sequences} sequences x "
          f"{args.frames} frames (reuse) / {args.passes} passes (pt vs Mitsuba)")
    cw = {m: [float(np.nanmedian(np.load(args.out / "units" / (_key(args, m, s) + ".npz"))["center_weight"]))
              for s in z[m]] for m in ("decoupled", "stcv", "restcv", "const_ratio") if m in z and z[m]}
    if cw:   # the CV centre weight k at the measured frame: its fixed point (1.6 for 3 neighbours) = steady state
        print("centre weight k at the last frame (median over sequences, per scene): " +
              "; ".join(f"{m} {', '.join(f'{v:.3f}' for v in vs)}" for m, vs in cw.items()))
    for f in fails:
        print("FAIL", f)
    return ok_all


def _summary(args, seed) -> dict:
    path = args.out / "units" / f"summary_{seed}_{args.size}_{args.frames}.json"
    if path.exists():
        return json.loads(path.read_text())
    return {}


def main(argv=None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "units").mkdir(exist_ok=True)
    seeds = list(range(args.seed0, args.seed0 + args.scenes))
    if not args.report:
        from torch_restcv.io import atomic_write

        for s in seeds:   # the scene files and their summaries, once, in this process
            rs = _scene(args, s)
            info = dict(rs.summary, seed=s)
            atomic_write(args.out / "units" / f"summary_{s}_{args.size}_{args.frames}.json",
                         lambda p: p.write_text(json.dumps(info, indent=1)))
        # Scene by scene (an interrupted sweep leaves whole rows), the cheap units of a scene first.
        order = ["refs"] + [m for m in REUSE_METHODS if m in args.methods]
        jobs = [(args, what, s) for s in seeds for what in order]
        t0 = time.perf_counter()
        if args.jobs > 1:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(args.jobs) as pool:
                for i, (name, sec) in enumerate(pool.imap(run_unit, jobs)):
                    print(f"[{i + 1}/{len(jobs)}] {name} {sec:.1f} s (elapsed {time.perf_counter() - t0:.0f} s)", flush=True)
        else:
            for i, job in enumerate(jobs):
                name, sec = run_unit(job)
                print(f"[{i + 1}/{len(jobs)}] {name} {sec:.1f} s (elapsed {time.perf_counter() - t0:.0f} s)", flush=True)
    return 0 if report(args, seeds) else 1


if __name__ == "__main__":
    sys.exit(main())
