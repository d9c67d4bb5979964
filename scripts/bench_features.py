#!/usr/bin/env python3
"""Benchmark (not a test): what each skipped stage saves, side by side in one process.

For every stage that ``scene.features`` lets a scene skip, the same scene is rendered twice, with
the specialised pipeline and with only that stage forced back on (``dataclasses.replace`` of the
Renderer's :class:`~torch_restcv.scene.features.Pipeline`), plus once with everything forced on
(``RenderConfig.specialize = False``). The renderers are warmed up, then timed interleaved
(A, B, A, B, ...), and the table gives the median ms/frame of each and the speedup. Images are
checked to be equal (the max relative difference is printed).

    python scripts/bench_features.py                                 # built-in diffuse Cornell box, 64x64
    python scripts/bench_features.py --res 128 --methods pt restcv --repeats 7
    python scripts/bench_features.py --frame-times --scenes cornell-box veach-ajar --res 128
    python scripts/bench_features.py --frame-times --baseline /tmp/base/torch_restcv   # before/after

``--frame-times`` instead prints ms/frame of pt / restir_pt / restcv on shared scenes (specialised
vs forced on); with ``--baseline DIR`` (the ``torch_restcv`` folder of another checkout, e.g.
``git archive <commit> torch_restcv | tar -x -C /tmp/base``) that version runs in the same process,
interleaved, as the "before" column. Use the same ``--threads`` for every comparison; other
processes on the machine add noise, hence the interleaving and medians.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import statistics
import sys
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from torch_restcv.scene.features import specialize_context  # noqa: E402

SCENES = {"cornell-box": "cornell-box/scene.xml", "veach-ajar": "veach-ajar/scene.xml",
          "veach-mis": "veach-mis/scene_tess.xml", "bathroom": "bathroom/scene.xml"}


def _box(res: int, env: bool = False, texture: bool = False):
    import numpy as np

    d = trc.scenes.cornell_box_dict("diffuse", width=res, height=res)
    if env:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": [0.2, 0.3, 0.4]}}
        del d["ceiling"]
    if texture:
        d["floor"]["bsdf"] = {"type": "diffuse", "reflectance": {
            "type": "bitmap", "data": np.random.default_rng(0).uniform(0.1, 0.9, (64, 64, 3))}}
    return trc.load_scene(d)


def _renderer(scene, cfg: dict, force: str | None = None, specialize: bool = True, mod=trc):
    kw = dict(cfg)
    if mod is trc:
        kw["specialize"] = specialize
    r = mod.Renderer(scene, mod.RenderConfig(**kw))
    if force is not None:   # only this stage back on
        pipe = dataclasses.replace(r.pipeline, **{force: True})
        specialize_context(r.ctx, r.features, pipe)
        r.pipeline = pipe
    return r


def _race(renderers: dict, warmup: int, repeats: int) -> dict:
    """Median ms/frame of each renderer, timed interleaved; last colours kept for the equality check."""
    for r in renderers.values():
        for _ in range(warmup):
            r.render_frame()
    times = {k: [] for k in renderers}
    last = {}
    for _ in range(repeats):
        for k, r in renderers.items():
            f = r.render_frame()
            times[k].append(f.stats["time.total"])
            last[k] = f
    return {k: (statistics.median(v) * 1e3, last[k]) for k, v in times.items()}


def _rel_diff(a, b) -> float:
    return float((a.color - b.color).abs().max()) / max(float(b.color.abs().max()), 1e-12)


# Stage -> (description of the scene without it, scene factory, extra config)
def _cases(res: int):
    return [
        ("bsdf_dispatch", "diffuse box (one material kind)", lambda: _box(res), {}),
        ("delta", "diffuse box (no delta lobes)", lambda: _box(res), {}),
        ("textures", "diffuse box (no bitmaps)", lambda: _box(res), {}),
        ("light_cdf", "diffuse box (one quad light)", lambda: _box(res), {}),
        ("environment", "diffuse box (no environment)", lambda: _box(res), {}),
        ("reprojection", "diffuse box, static camera", lambda: _box(res), {}),
        ("random_replay", "diffuse box, near_field_distance 0", lambda: _box(res),
         {"pt_reuse": {"near_field_distance": 0.0}}),
        ("path_reuse", "diffuse box, max_depth 2", lambda: _box(res), {"max_depth": 2}),
    ]


def bench_stages(args) -> None:
    print(f"\n## Per-stage savings: {args.res}x{args.res}, torch threads {torch.get_num_threads()}, "
          f"Embree threads {args.threads}, median of {args.repeats} interleaved frames\n")
    print("| stage | scene without it | method | skipped (ms) | forced on (ms) | speedup | max rel. diff |")
    print("|---|---|---|---|---|---|---|")
    for stage, desc, make, extra in _cases(args.res):
        scene = make()
        for method in args.methods:
            cfg = {"method": method, "width": args.res, "height": args.res, "seed": 0, "threads": args.threads,
                   "max_depth": 8, "aovs": [], **extra}
            spec = _renderer(scene, cfg)
            if stage not in spec.pipeline.skipped():
                print(f"| {stage} | {desc} | {method} | - | - | (not skipped for {method}) | - |")
                continue
            res = _race({"skip": spec, "force": _renderer(scene, cfg, force=stage)}, args.warmup, args.repeats)
            (a, fa), (b, fb) = res["skip"], res["force"]
            print(f"| {stage} | {desc} | {method} | {a:.1f} | {b:.1f} | {b / a:.2f}x | {_rel_diff(fa, fb):.1e} |",
                  flush=True)
    # Everything at once, and the AOVs (a Renderer decision: cfg.aovs).
    scene = _box(args.res)
    for method in args.methods:
        cfg = {"method": method, "width": args.res, "height": args.res, "seed": 0, "threads": args.threads,
               "max_depth": 8, "aovs": []}
        res = _race({"skip": _renderer(scene, cfg), "force": _renderer(scene, cfg, specialize=False),
                     "aovs": _renderer(scene, {**cfg, "aovs": ["albedo", "normal", "depth", "motion"]})},
                    args.warmup, args.repeats)
        (a, fa), (b, fb), (c, _) = res["skip"], res["force"], res["aovs"]
        print(f"| all (specialize=False) | diffuse box | {method} | {a:.1f} | {b:.1f} | {b / a:.2f}x | "
              f"{_rel_diff(fa, fb):.1e} |")
        print(f"| aovs | diffuse box, aovs=[] vs all four | {method} | {a:.1f} | {c:.1f} | {c / a:.2f}x | - |", flush=True)


def _import_baseline(path: str):
    p = Path(path).resolve()
    spec = importlib.util.spec_from_file_location("trc_baseline", p / "__init__.py",
                                                  submodule_search_locations=[str(p)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["trc_baseline"] = mod
    spec.loader.exec_module(mod)
    return mod


def bench_frames(args) -> None:
    base = _import_baseline(args.baseline) if args.baseline else None
    print(f"\n## ms/frame at {args.res}x{args.res}, max_depth 8, torch threads {torch.get_num_threads()}, Embree "
          f"threads {args.threads}, median of {args.repeats} interleaved frames"
          + (f"; before = {args.baseline}" if base else "") + "\n")
    cols = (["before"] if base else []) + ["forced on", "specialised"]
    print("| scene | method | " + " | ".join(f"{c} (ms)" for c in cols) + " | Embree share | speedup |")
    print("|---|---|" + "---|" * len(cols) + "---|---|")
    for name in args.scenes:
        path = Path(args.scenes_dir) / SCENES[name]
        if not path.exists():
            print(f"| {name} | skipped: {path} not found |")
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = trc.load_scene(str(path))
            scene_b = base.load_scene(str(path)) if base else None
        for method in args.methods:
            cfg = {"method": method, "width": args.res, "height": args.res, "seed": 0, "threads": args.threads,
                   "max_depth": 8, "aovs": []}
            if method != "pt" and base is not None:
                # Same algorithm as the baseline: direct light inside the path reservoir.
                cfg["pt_reuse"] = {"direct": "reservoir"}
            rs = {}
            if base:
                bcfg = {k: v for k, v in cfg.items() if k != "pt_reuse"}
                rs["before"] = _renderer(scene_b, bcfg, mod=base)
            rs["forced on"] = _renderer(scene, cfg, specialize=False)
            rs["specialised"] = _renderer(scene, cfg)
            res = _race(rs, args.warmup, args.repeats)
            f = res["specialised"][1]
            share = f.stats["embree_seconds"] / f.stats["time.total"]
            ref = res[cols[0]][0]
            print(f"| {name} | {method} | " + " | ".join(f"{res[c][0]:.1f}" for c in cols)
                  + f" | {100 * share:.0f}% | {ref / res['specialised'][0]:.2f}x |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--methods", nargs="+", default=["pt", "restir_pt", "restcv"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="Embree threads (RenderConfig.threads) and torch threads")
    ap.add_argument("--frame-times", action="store_true", help="ms/frame on shared scenes instead of per-stage savings")
    ap.add_argument("--scenes", nargs="+", default=["cornell-box", "veach-ajar"], choices=sorted(SCENES))
    ap.add_argument("--scenes-dir", default=str(REPO.parent / "shared" / "scenes"))
    ap.add_argument("--baseline", default=None, help="torch_restcv folder of another version, timed as 'before'")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.frame_times:
        bench_frames(args)
    else:
        bench_stages(args)


if __name__ == "__main__":
    main()
