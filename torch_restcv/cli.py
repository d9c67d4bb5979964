"""Command line: ``torch-restcv render|reference|info`` (also ``python -m torch_restcv``)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .errors import ConfigError, SceneError

__all__ = ["main"]


def _scene_name(job) -> str:
    s = job.scene
    return s.split(":", 1)[1].replace(":", "_") if s.startswith("builtin:") else Path(s).parent.name or Path(s).stem


def _write_outputs(job, frame, stem: str, out_dir: Path) -> list[Path]:
    from .io import write_exr, write_png

    written = []
    if job.output.exr:
        p = out_dir / f"{stem}.exr"
        write_exr(p, frame.layers())
        written.append(p)
    if job.output.png:
        p = out_dir / f"{stem}.png"
        write_png(p, frame.color, exposure=job.output.exposure)
        written.append(p)
    return written


def _save_resolved_config(job, out_dir: Path, extra: dict) -> None:
    import yaml

    from .io import atomic_write
    from .jobs import git_revision

    data = job.model_dump(mode="json")
    data["_run"] = {"git": git_revision(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
    text = yaml.safe_dump(data, sort_keys=False)
    atomic_write(out_dir / "config.yaml", lambda tmp: Path(tmp).write_text(text))


def cmd_render(args) -> int:
    from tqdm import tqdm

    from .jobs import load_job, load_job_scene
    from .render import Renderer

    job = load_job(args.config, args.set)
    scene = load_job_scene(job)
    renderer = Renderer(scene, job.render)
    out_dir = Path(job.output.dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _save_resolved_config(job, out_dir, {"command": "render"})
    name = _scene_name(job)
    bar = tqdm(range(job.frames), desc=f"render {name} ({job.render.method})", unit="frame", disable=args.quiet or job.frames == 1)
    for _ in bar:
        frame = renderer.render_frame()
        stem = job.output.name.format(scene=name, method=job.render.method, frame=frame.stats["frame"], spp=job.render.spp)
        files = _write_outputs(job, frame, stem, out_dir)
        bar.set_postfix(ms=f"{frame.stats['time.total'] * 1e3:.0f}")
    if not args.quiet:
        s = frame.stats
        print(f"{name}: {renderer.width}x{renderer.height}, {job.render.method}, spp {job.render.spp}, "
              f"{s['time.total'] * 1e3:.1f} ms/frame, {s['rays'] / max(s['time.total'], 1e-9) / 1e6:.2f} Mrays/s, "
              f"Embree {100 * s['embree_seconds'] / max(s['time.total'], 1e-9):.0f}% -> {', '.join(map(str, files))}")
    return 0


def cmd_reference(args) -> int:
    from .jobs import load_job, load_job_scene
    from .render import render_reference

    job = load_job(args.config, args.set)
    scene = load_job_scene(job)
    spp = args.spp or job.reference_spp
    frame = render_reference(scene, job.render, spp=spp, progress=not args.quiet)
    out_dir = Path(job.output.dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _save_resolved_config(job, out_dir, {"command": "reference", "spp": frame.stats["spp"]})
    name = _scene_name(job)
    files = _write_outputs(job, frame, f"{name}_reference_{frame.stats['spp']}spp", out_dir)
    if not args.quiet:
        print(f"{name}: reference {frame.stats['spp']} spp in {frame.stats['time.total']:.1f} s -> {', '.join(map(str, files))}")
    return 0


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
        "camera": {"width": scene.camera.width, "height": scene.camera.height, "fov": scene.camera.fov, "fov_axis": scene.camera.fov_axis},
        "max_depth": scene.max_depth,
    }
    print(json.dumps(info, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torch-restcv", description="ReSTIR / ReSTCV renderer in PyTorch with Embree ray queries.")
    sub = p.add_subparsers(dest="command", required=True)

    def job_cmd(name, fn, help_):
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("config", help="job YAML file (see configs/)")
        sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field, e.g. render.spp=64")
        sp.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
        sp.set_defaults(fn=fn)
        return sp

    job_cmd("render", cmd_render, "Render the frames of a job to EXR + PNG.")
    sp = job_cmd("reference", cmd_reference, "Render a converged path-traced reference of a job's scene.")
    sp.add_argument("--spp", type=int, default=None, help="samples per pixel (default: the job's reference_spp)")
    sp = sub.add_parser("info", help="Print what a scene contains and needs.", description="Print what a scene contains and needs.")
    sp.add_argument("scene", help="scene file")
    sp.add_argument("--param", action="append", metavar="NAME=VALUE", help="XML <default> substitution")
    sp.set_defaults(fn=cmd_info)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args) or 0)
    except (ConfigError, SceneError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
