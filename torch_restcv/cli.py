"""Command line: ``torch-restcv render|reference|dataset|info|bench`` (also ``python -m torch_restcv``).

Every command imports what it needs when it runs: ``--help``, argument errors and invalid job files
answer without importing torch (seconds on a busy machine); rendering imports it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import ConfigError, SceneError

__all__ = ["main"]


def cmd_render(args) -> int:
    from .batch import is_batch_file, render_batch
    from .jobs import load_job, run_job, save_resolved_config

    if is_batch_file(args.config):
        summary = render_batch(args.config, overrides=args.set, dry_run=args.dry_run, fail_fast=args.fail_fast,
                               progress=not (args.quiet or args.no_progress))
        return 1 if any(j["status"] == "failed" for j in summary["jobs"]) else 0
    job = load_job(args.config, args.set)
    if args.dry_run:
        print(f"1 job: {job.scene} ({job.render.method}) -> {job.output.dir}/{job.output.name}")
        return 0
    from tqdm import tqdm

    out_dir = Path(job.output.dir)
    save_resolved_config(job, out_dir, {"command": "render"})
    with tqdm(total=job.frames, desc=f"render ({job.render.method})", unit="frame", disable=args.quiet or args.no_progress or job.frames == 1) as bar:
        s = run_job(job, on_frame=lambda f: (bar.update(1), bar.set_postfix(ms=f"{f.stats['time.total'] * 1e3:.0f}")))
    if not args.quiet:
        print(f"{s['scene']}: {s['width']}x{s['height']}, {s['method']}, spp {s['spp']}, {s['ms_per_frame']:.1f} ms/frame, "
              f"{s['rays'] / max(s['ms_per_frame'] * 1e-3, 1e-9) / 1e6:.2f} Mrays/s, Embree {100 * s['embree_share']:.0f}% "
              f"-> {', '.join(s['files'][-2:])}")
    return 0


def cmd_reference(args) -> int:
    from .jobs import load_job, load_job_scene, save_resolved_config, scene_name, write_frame_outputs

    if args.spp is not None and args.spp < 1:  # before loading anything: 0 is not "the job's default"
        raise ConfigError(f"reference: --spp: expected a positive number of samples per pixel, got {args.spp}")
    job = load_job(args.config, args.set)
    from .render import render_reference  # torch: only once the job is valid

    scene = load_job_scene(job)
    spp = job.reference_spp if args.spp is None else args.spp
    frame = render_reference(scene, job.render, spp=spp, progress=not (args.quiet or args.no_progress))
    out_dir = Path(job.output.dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    save_resolved_config(job, out_dir, {"command": "reference", "spp": frame.stats["spp"]})
    name = scene_name(job)
    files = write_frame_outputs(job, frame, f"{name}_reference_{frame.stats['spp']}spp", out_dir)
    if not args.quiet:
        print(f"{name}: reference {frame.stats['spp']} spp in {frame.stats['time.total']:.1f} s -> {', '.join(map(str, files))}")
    return 0


def cmd_dataset(args) -> int:
    from .dataset_config import load_dataset_config

    cfg = load_dataset_config(args.config, args.set)
    from .dataset import run_dataset  # torch: only once the job is valid

    s = run_dataset(cfg, ray_address=args.ray_address, progress=not (args.quiet or args.no_progress))
    return 1 if s["missing"] else 0


def cmd_info(args) -> int:
    from .scene import load_scene

    params = {}
    for item in args.param or []:
        k, _, v = item.partition("=")
        params[k] = v
    scene = load_scene(args.scene, **params)
    f = scene.features()
    info = {
        "source": scene.source,
        "triangles": f.num_triangles,
        "emissive_triangles": f.num_emissive_triangles,
        "materials": len(scene.materials),
        "material_types": list(f.material_types),
        "textures": f.has_textures,
        "environment": f.has_environment,
        "camera": {"type": scene.camera.type, "width": scene.camera.width, "height": scene.camera.height,
                   "fov": scene.camera.fov, "fov_axis": scene.camera.fov_axis},
        "max_depth": scene.max_depth,
    }
    # What the pipeline will skip for this scene (scene/features.py), per method family.
    from .scene.features import STAGES, Pipeline, SceneFeatures

    feats = SceneFeatures.of(scene, scene.max_depth if scene.max_depth is not None else 8)
    info["features"] = feats.as_dict()
    info["switched_on"] = feats.switched_on()
    info["skipped_stages"] = {m: Pipeline.of(feats, m).skipped() for m in ("pt", "restir_di", "restir_pt", "restcv")}
    info["stages"] = STAGES
    print(json.dumps(info, indent=2))
    return 0


def cmd_bench(args) -> int:
    from .bench import QUICK_CONFIG, load_bench_config

    if args.config is None and not args.quick:
        raise ConfigError("bench: expected a CONFIG file (or --quick for the smoke preset configs/bench/quick.yaml)")
    config = args.config or QUICK_CONFIG
    quick = args.quick and args.config is not None
    load_bench_config(config, args.set, quick=quick)  # report a bad file before importing torch (milliseconds)
    from .bench.run import run_bench

    r = run_bench(config, overrides=args.set, quick=quick, out_dir=args.out,
                  mitsuba=False if args.no_mitsuba else None, quiet=args.quiet,
                  metrics=["relmse", "mse", "flip", "psnr"] + (["ssim"] if args.ssim else []))
    if not args.quiet:
        print(Path(r["files"]["equal_time_md"]).read_text())
        print(f"results: {r['out_dir']} (report.md, results.json, *.csv, plots/, strips/)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torch-restcv", description="ReSTIR / ReSTCV renderer in PyTorch with Embree ray queries.")
    sub = p.add_subparsers(dest="command", required=True)

    def job_cmd(name, fn, help_):
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("config", help="job YAML file (see configs/)")
        sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field, e.g. render.spp=64")
        sp.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
        sp.add_argument("--no-progress", action="store_true", help="no progress bar (on stderr by default); keep the summary")
        sp.set_defaults(fn=fn)
        return sp

    sp = job_cmd("render", cmd_render, "Render the frames of a job, or every job of a batch file, to EXR + PNG.")
    sp.add_argument("--dry-run", action="store_true", help="print the jobs and their output paths, render nothing")
    sp.add_argument("--fail-fast", action="store_true", help="batch: stop at the first failing job")
    sp = job_cmd("reference", cmd_reference, "Render a converged path-traced reference of a job's scene. Slow: 4096 spp "
                 "at 128x128 takes about 7 minutes on 2 quiet CPU cores, up to 40 when they are shared "
                 "(the cost grows with width x height x spp); the progress bar shows the remaining time.")
    sp.add_argument("--spp", type=int, default=None, help="samples per pixel, >= 1 (default: the job's reference_spp)")
    sp = job_cmd("dataset", cmd_dataset, "Generate training data: scenes x camera paths x seeds x methods -> multi-layer EXRs + manifest.jsonl (resumable).")
    sp.add_argument("--ray-address", default=None, metavar="auto|local|HOST:PORT",
                    help="shard the job into Ray tasks, one per (scene, path): local starts a local cluster")
    sp = sub.add_parser("info", help="Print what a scene contains and needs.", description="Print what a scene contains and needs.")
    sp.add_argument("scene", help="scene file")
    sp.add_argument("--param", action="append", metavar="NAME=VALUE", help="XML <default> substitution")
    sp.set_defaults(fn=cmd_info)
    help_ = ("Benchmark scenes x methods x settings: per-stage times, rays, Embree share, memory, error against a cached "
             "reference, equal-time tables, Mitsuba 3 baseline, scaling (configs/bench/).")
    sp = sub.add_parser("bench", help=help_, description=help_)
    sp.add_argument("config", nargs="?", default=None, help="bench YAML (configs/bench/*.yaml); optional with --quick")
    sp.add_argument("--quick", action="store_true", help="smoke size (< 5 min on 2 cores): the config's quick caps, or configs/bench/quick.yaml")
    sp.add_argument("--out", default=None, metavar="DIR", help="results folder (default: out/bench/<config-stem>-<timestamp>/)")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a bench field, e.g. defaults.resolution=32")
    sp.add_argument("--no-mitsuba", action="store_true", help="skip the Mitsuba 3 baseline")
    sp.add_argument("--ssim", action="store_true", help="also compute SSIM")
    sp.add_argument("-q", "--quiet", action="store_true", help="no progress lines or summary")
    sp.set_defaults(fn=cmd_bench)
    return p


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings on the command line as one ``warning: ...`` line: the message already names the
    user's file (and element), so Python's source-line echo (the console script) is noise."""
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    import warnings

    args = build_parser().parse_args(argv)
    shown = warnings.showwarning
    warnings.showwarning = _show_warning
    try:
        return int(args.fn(args) or 0)
    except (ConfigError, SceneError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = shown


if __name__ == "__main__":
    sys.exit(main())
