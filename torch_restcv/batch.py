"""Config-driven batch renders: one YAML file, many jobs.

A batch file is a job file (see :mod:`torch_restcv.jobs`) whose fields are the defaults of every
job, plus any of::

    base: ../other.yaml                # inherit (deep merge) another job or batch file; may chain
    matrix:                            # cartesian product over dotted job fields
      scene: [builtin:cornell_box, ../scenes/glossy_room.xml]
      render.method: [pt, restir_pt]
      render.seed: [0, 1]
    jobs:                              # and/or an explicit list, each merged over the defaults
      - {scene: builtin:cornell_box:glossy, render: {spp: 16}}
    batch:
      template: "{scene}/{method}/{frame:04d}"   # file stems below output.dir
      contact_sheet: true

Every expanded job is identified by the hash of its resolved config. A job writes its frames, its
``config.yaml`` and, last, a ``done.json`` marker (all atomically) into ``output.dir/jobs/<hash>``
unless the template says otherwise; a rerun skips jobs whose marker matches their hash and whose
files all exist, and redoes the rest. A failing job (bad scene, invalid field) is reported with its
error and the others still run, unless ``fail_fast``. ``summary.json`` / ``summary.csv`` list every
job; ``contact_sheet.png`` tiles the first and last frame of each.
"""
from __future__ import annotations

import copy
import csv
import hashlib
import io as _io
import itertools
import json
import time
from pathlib import Path
from typing import Any


from .errors import ConfigError, SceneError
from .jobs import (JobConfig, apply_overrides, parse_config, read_yaml_mapping, run_job, save_resolved_config,
                   scene_name)
from .config import RenderConfig

__all__ = ["render_batch", "expand_batch", "load_batch_data", "is_batch_file", "batch_output_dir", "BatchJob"]

_BATCH_KEYS = ("matrix", "jobs", "batch")


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def load_batch_data(path: str | Path, _seen: tuple = ()) -> dict:
    """Read a batch/job file with its ``base:`` chain merged in (relative paths: the file's folder).

    ``base_dir`` is set to the folder of the file that named the scene, so relative scene paths
    keep working through inheritance.
    """
    path = Path(path).resolve()
    if path in _seen:
        raise ConfigError(f"{path}: 'base' inheritance loops back to itself")
    data = read_yaml_mapping(path)
    if "scene" in data or "reference" in data:
        data.setdefault("base_dir", str(path.parent))
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: expected a path to another config file, got {base!r}")
    parent = load_batch_data(path.parent / base, _seen + (path,))
    return _deep_merge(parent, data)


def is_batch_file(path: str | Path) -> bool:
    try:
        data = load_batch_data(path)
    except ConfigError:
        return False
    return any(k in data for k in _BATCH_KEYS)


class BatchJob:
    """One expanded job: its resolved config (or the error that made it invalid)."""

    def __init__(self, index: int, data: dict, source: str):
        self.index = index
        self.data = data
        self.error: str | None = None
        self.job: JobConfig | None = None
        canonical = json.dumps(data, sort_keys=True, default=str)
        self.hash = hashlib.sha1(canonical.encode()).hexdigest()[:12]
        try:
            render = data.get("render", {})
            if not isinstance(render, dict):
                raise ConfigError(f"{source}: job {index}: render: expected a mapping, got {render!r}")
            d = dict(data)
            d["render"] = parse_config(render, source=f"{source}: job {index}", model=RenderConfig, prefix="render.")
            self.job = parse_config(d, source=f"{source}: job {index}", model=JobConfig)
        except ConfigError as e:
            self.error = str(e)

    def label(self) -> str:
        d, r = self.data, self.data.get("render", {})
        return f"{d.get('scene', '?')} [{r.get('method', 'pt')}] seed {r.get('seed', 0)} #{self.hash[:6]}"


def expand_batch(path: str | Path, overrides: list[str] | None = None) -> tuple[list[BatchJob], dict]:
    """Expand a batch file into jobs (defaults x matrix, plus explicit jobs). Returns (jobs, batch options)."""
    source = str(path)
    data = apply_overrides(load_batch_data(path), overrides or [], source=f"{source}: --set")
    data.setdefault("base_dir", str(Path(path).resolve().parent))  # matrix/job scene paths resolve here
    matrix = data.pop("matrix", None) or {}
    explicit = data.pop("jobs", None)
    options = data.pop("batch", None) or {}
    if not isinstance(matrix, dict) or any(not isinstance(v, list) or not v for v in matrix.values()):
        raise ConfigError(f"{source}: matrix: expected a mapping of field -> non-empty list of values")
    if explicit is not None and not isinstance(explicit, list):
        raise ConfigError(f"{source}: jobs: expected a list of job mappings")
    if not isinstance(options, dict) or set(options) - {"template", "contact_sheet"}:
        raise ConfigError(f"{source}: batch: allowed keys are template, contact_sheet; got {sorted(options) if isinstance(options, dict) else options!r}")
    bases = [{}] if explicit is None else [j if isinstance(j, dict) else {"__bad__": j} for j in explicit]
    keys = list(matrix)
    combos = list(itertools.product(*(matrix[k] for k in keys))) or [()]
    jobs = []
    for entry in bases:
        for combo in combos:
            d = _deep_merge(data, entry)
            d = apply_overrides(d, [f"{k}={json.dumps(v)}" for k, v in zip(keys, combo)], source=f"{source}: matrix")
            jobs.append(BatchJob(len(jobs), d, source))
    return jobs, options


def batch_output_dir(path: str | Path, overrides: list[str] | None = None) -> Path:
    """The batch's output root: ``output.dir`` of its defaults after the ``--set`` overrides (a
    ``matrix`` or ``jobs`` entry cannot move it: summary.json and the job folders share one root)."""
    data = apply_overrides(load_batch_data(path), overrides or [], source=f"{path}: --set")
    out = data.get("output") or {}
    if not isinstance(out, dict):
        raise ConfigError(f"{path}: output: expected a mapping (dir, name, exr, png, exposure), got {out!r}")
    return Path(out.get("dir", "out"))


def _done_marker(out_root: Path, job: BatchJob) -> Path:
    return out_root / "jobs" / job.hash / "done.json"


def _is_complete(out_root: Path, job: BatchJob) -> bool:
    marker = _done_marker(out_root, job)
    if not marker.exists():
        return False
    try:
        info = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return info.get("hash") == job.hash and all(Path(f).exists() for f in info.get("files", []))


def _contact_sheet(entries: list[tuple[str, list[str]]], path: Path, thumb: int = 128) -> None:
    """Tile the first and last PNG of each job with its label."""
    from PIL import Image, ImageDraw

    from .io import atomic_write

    rows = [(label, [f for f in dict.fromkeys((pngs[0], pngs[-1])) if Path(f).exists()]) for label, pngs in entries if pngs]
    if not rows:
        return
    W, H = thumb * 2, thumb + 14
    sheet = Image.new("RGB", (W, H * len(rows)), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    for r, (label, files) in enumerate(rows):
        for c, f in enumerate(files[:2]):
            im = Image.open(f).convert("RGB")
            k = thumb / max(im.size)
            im = im.resize((max(1, round(im.width * k)), max(1, round(im.height * k))),
                           Image.NEAREST if k > 1 else Image.BILINEAR)
            sheet.paste(im, (c * thumb, r * H + 14))
        draw.text((2, r * H + 1), label[:48], fill=(230, 230, 230))
    buf = _io.BytesIO()
    sheet.save(buf, format="PNG")
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(buf.getvalue()))


def render_batch(config: str | Path, overrides: list[str] | None = None, dry_run: bool = False,
                 fail_fast: bool = False, progress: bool = True) -> dict:
    """Run every job of a batch file; returns the summary (also written as summary.json / .csv).

    Args:
        config: path of the batch file.
        overrides: ``key=value`` strings applied to the defaults before expansion.
        dry_run: only list the jobs and their output paths.
        fail_fast: stop at the first failing job (the rest are reported as not run).

    Returns:
        ``{"config", "jobs": [{"index", "hash", "status" (ok|skipped|failed|not_run|planned), "error",
        "seconds", "frames", "nonfinite", "relmse", ...}], "failed": n}``.
    """
    jobs, options = expand_batch(config, overrides)

    from tqdm import tqdm  # (here: an invalid batch file is reported without paying its import)

    from .io import atomic_write

    template = options.get("template")
    out_root = batch_output_dir(config, overrides)
    rows: list[dict[str, Any]] = []

    def job_dir(j: BatchJob) -> Path:
        return out_root / "jobs" / j.hash

    def stem_template(j: BatchJob) -> tuple[Path, str]:
        # A batch template is relative to the batch's output root; else the job's own name in its folder.
        if template:
            return out_root, template
        return job_dir(j), (j.job.output.name if j.job else "frame_{frame:04d}")

    if dry_run:
        print(f"{len(jobs)} job(s) from {config}:")
        for j in jobs:
            root, tmpl = stem_template(j)
            if j.error:
                print(f"  [{j.index}] {j.hash} {j.label()} INVALID: {j.error.splitlines()[0]}")
                continue
            try:
                first = tmpl.format(scene=scene_name(j.job), method=j.job.render.method, frame=0, spp=j.job.render.spp,
                                    seed=j.job.render.seed, job=j.hash, index=j.index)
            except (KeyError, ValueError, IndexError) as e:
                raise ConfigError(f"{config}: batch.template: cannot format {tmpl!r}: {e}") from None
            status = "done" if _is_complete(out_root, j) else "to do"
            print(f"  [{j.index}] {j.hash} {j.label()} x{j.job.frames} frame(s) -> {root / first}.exr ... ({status})")
        return {"config": str(config), "jobs": [{"index": j.index, "hash": j.hash, "status": "planned", "error": j.error} for j in jobs],
                "failed": sum(j.error is not None for j in jobs)}

    total_frames = sum(j.job.frames for j in jobs if j.job is not None)
    bar = tqdm(total=total_frames, desc="batch", unit="frame", disable=not progress)
    stop = False
    sheet: list[tuple[str, list[str]]] = []
    for j in jobs:
        row: dict[str, Any] = {"index": j.index, "hash": j.hash, "label": j.label(), "status": None, "error": None}
        if stop:
            row["status"] = "not_run"
        elif j.error is not None:
            row.update(status="failed", error=j.error)
        elif _is_complete(out_root, j):
            info = json.loads(_done_marker(out_root, j).read_text())
            row.update(status="skipped", **{k: v for k, v in info.get("summary", {}).items() if k != "files"})
            bar.update(j.job.frames)
            sheet.append((j.label(), [f for f in info.get("files", []) if f.endswith(".png")]))
        else:
            root, tmpl = stem_template(j)
            t0 = time.perf_counter()
            try:
                fields = {"job": j.hash, "index": j.index}
                s = run_job(j.job, out_dir=root, template=tmpl, fields=fields, on_frame=lambda f: bar.update(1))
                save_resolved_config(j.job, job_dir(j), {"command": "render_batch", "batch": str(config), "hash": j.hash})
                marker = {"hash": j.hash, "files": s["files"], "summary": {k: v for k, v in s.items() if k != "files"}}
                atomic_write(_done_marker(out_root, j), lambda tmp: Path(tmp).write_text(json.dumps(marker, indent=1)))
                row.update(status="ok", **{k: v for k, v in s.items() if k != "files"})
                sheet.append((j.label(), [f for f in s["files"] if f.endswith(".png")]))
            except (ConfigError, SceneError, ValueError, OSError, RuntimeError) as e:
                row.update(status="failed", error=f"{type(e).__name__}: {e}", seconds=time.perf_counter() - t0)
        if row["status"] == "failed":
            if progress:
                tqdm.write(f"job {j.index} {j.label()} failed: {row['error']}")
            stop = stop or fail_fast
        rows.append(row)
    bar.close()
    summary = {"config": str(config), "jobs": rows, "failed": sum(r["status"] == "failed" for r in rows)}
    atomic_write(out_root / "summary.json", lambda tmp: Path(tmp).write_text(json.dumps(summary, indent=1, default=str)))
    cols = ["index", "hash", "label", "status", "scene", "method", "frames", "width", "height", "spp", "seconds",
            "ms_per_frame", "nonfinite", "relmse", "mse", "error"]
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k) for k in cols})
    atomic_write(out_root / "summary.csv", lambda tmp: Path(tmp).write_text(buf.getvalue()))
    if options.get("contact_sheet", True):
        _contact_sheet(sheet, out_root / "contact_sheet.png")
    if progress:
        ok = sum(r["status"] in ("ok", "skipped") for r in rows)
        print(f"batch: {ok}/{len(rows)} jobs done ({sum(r['status'] == 'skipped' for r in rows)} skipped), "
              f"{summary['failed']} failed -> {out_root / 'summary.json'}")
    return summary
