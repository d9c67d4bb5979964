"""Job configs for the CLI: which scene, how to render it, how many frames, where outputs go.

A job file is YAML::

    scene: builtin:cornell_box          # a path (relative to this file), or builtin:<name>[:variant]
    scene_params: {}                    # XML <default> substitutions, e.g. {resx: 64}
    render: {method: pt, width: 256, height: 256, spp: 16}   # RenderConfig fields
    frames: 1
    output: {dir: ../out/cornell_box, exr: true, png: true}
    animation:                          # optional: camera path + keyframed shapes (scene/animation.py)
      camera: {orbit: {center: [0, 0, 0], radius: 4, height: 0.5, degrees_per_frame: 0.5}}
      objects: {tall_box: {keyframes: [{frame: 0}, {frame: 30, translate: [0.2, 0, 0]}]}}

``--set key.sub=value`` overrides any field (the value is parsed as YAML: ``--set render.spp=64``).
"""
from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .config import RenderConfig, parse_config
from .errors import ConfigError

__all__ = ["OutputConfig", "JobConfig", "load_job", "apply_overrides", "load_job_scene", "git_revision", "scene_name",
           "run_job", "save_resolved_config"]


class OutputConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    dir: str = Field("out", description="Output folder (relative paths: relative to the current directory).")
    name: str = Field("{scene}_{method}_{frame:04d}", description="File stem template; fields: scene, method, frame, spp.")
    exr: bool = Field(True, description="Write a multi-layer EXR (colour + AOVs) per frame.")
    png: bool = Field(True, description="Write a tone-mapped sRGB PNG preview per frame.")
    exposure: float = Field(0.0, description="Exposure (stops) of the PNG preview.")


class JobConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scene: str = Field(..., description="Scene file (xml, obj, ply, gltf, glb, yaml) or builtin:cornell_box[:variant].")
    scene_params: dict[str, Any] = Field(default_factory=dict, description="Substitutions for the scene's <default> parameters.")
    render: RenderConfig = Field(default_factory=RenderConfig, description="Render settings.")
    frames: int = Field(1, gt=0, description="Frames of the sequence to render.")
    reference_spp: int = Field(4096, gt=0, description="Samples per pixel for `torch-restcv reference`.")
    reference: Optional[str] = Field(None, description="Reference EXR (relative to base_dir) to report the error of the last frame against.")
    output: OutputConfig = Field(default_factory=OutputConfig, description="Where and what to write.")
    # An Animation (scene/animation.py), validated by `_check_animation`: the model lives beside the
    # scene code, which imports torch, and a job file without animation must validate without torch.
    animation: Optional[Any] = Field(None, description="Camera path and keyframed shapes (scene/animation.py: Animation).")
    base_dir: Optional[str] = Field(None, description="Folder relative scene paths resolve against (default: the config file's).")

    @field_validator("animation")
    @classmethod
    def _check_animation(cls, v: Any) -> Any:
        if v is None:
            return None
        from .scene.animation import Animation

        try:
            return v if isinstance(v, Animation) else Animation.model_validate(v)
        except ValidationError as e:
            # format_validation_error reports the inner fields (animation.camera.orbit.radius: ...)
            err = ConfigError(str(e))
            err.validation_error = e
            raise err from None


def apply_overrides(data: dict, overrides: list[str], source: str = "--set") -> dict:
    """Apply ``key.sub=value`` strings (values parsed as YAML) to a plain config dict; a path may also
    index lists: ``entries.0.frames=1``, or ``entries.*.frames=1`` for every item."""
    # A rebuilt tree, not copy.deepcopy: YAML aliases (``methods: *methods``) load as one shared
    # object, and an override of one entry must not reach the others.
    out = _unshare(data)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"{source}: expected key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(f"{source}: {key}: cannot parse value {raw!r}: {e}") from None
        _set(out, key.strip().split("."), value, key.strip(), source)
    return out


def _set(cur: Any, keys: list[str], value: Any, dotted: str, source: str) -> None:
    k, rest = keys[0], keys[1:]
    if isinstance(cur, list):
        if k == "*":
            idx = range(len(cur))
        elif k.lstrip("-").isdigit() and -len(cur) <= int(k) < len(cur):
            idx = [int(k)]
        else:
            raise ConfigError(f"{source}: {dotted}: '{k}' is not an index of a list of {len(cur)} (or '*')")
        for i in idx:
            if rest:
                _set(cur[i], rest, _unshare(value), dotted, source)
            else:
                cur[i] = _unshare(value)
        return
    if not isinstance(cur, dict):
        raise ConfigError(f"{source}: {dotted}: '{k}' is inside a value that is not a section")
    if not rest:
        cur[k] = value
        return
    if cur.get(k) is None:
        cur[k] = {}
    _set(cur[k], rest, value, dotted, source)


def _unshare(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _unshare(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_unshare(v) for v in x]
    return x


def read_yaml_mapping(path: str | Path) -> dict:
    """The top-level mapping of a YAML config file; ConfigError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_job(path: str | Path, overrides: list[str] | None = None) -> JobConfig:
    """Read, override and validate a job file. Errors name the file and the field."""
    path = Path(path)
    data = read_yaml_mapping(path)
    data = apply_overrides(data, overrides or [], source=f"{path}: --set")
    data.setdefault("base_dir", str(path.resolve().parent))
    # The render section is validated on its own so that its errors read ``file: render.field: ...``.
    render = data.get("render", {})
    if not isinstance(render, dict):
        raise ConfigError(f"{path}: render: expected a mapping of RenderConfig fields, got {render!r}")
    data["render"] = parse_config(render, source=str(path), model=RenderConfig, prefix="render.")
    return parse_config(data, source=str(path), model=JobConfig)


def load_job_scene(job: JobConfig, device: str | None = None):
    """Load the job's scene (``builtin:`` names or a path relative to ``base_dir``)."""
    from .scene import cornell_box, load_scene

    dev = device or job.render.device
    if job.scene.startswith("builtin:"):
        parts = job.scene.split(":")
        if parts[1] != "cornell_box":
            raise ConfigError(f"scene: unknown built-in scene {parts[1]!r} (available: cornell_box)")
        variant = parts[2] if len(parts) > 2 else "diffuse"
        kw = {k: v for k, v in job.scene_params.items() if k in ("width", "height", "max_depth")}
        try:
            return cornell_box(variant, device=dev, **kw)
        except ValueError as e:
            raise ConfigError(f"scene: {e}") from None
    return load_scene(str(_resolve(job, job.scene)), device=dev, **job.scene_params)


def git_revision() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _resolve(job: JobConfig, rel: str) -> Path:
    p = Path(rel)
    if not p.is_absolute() and job.base_dir:
        cand = Path(job.base_dir) / p
        p = cand if cand.exists() or not p.exists() else p
    return p


def scene_name(job: JobConfig) -> str:
    """Short scene name for output templates: the built-in's name, else the scene file's folder."""
    s = job.scene
    if s.startswith("builtin:"):
        return s.split(":", 1)[1].replace(":", "_")
    p = Path(s)
    return p.parent.name or p.stem


def save_resolved_config(job: JobConfig, out_dir: Path, extra: dict, name: str = "config.yaml") -> None:
    """Write the resolved job (plain YAML) with the git revision and ``extra`` next to its outputs."""
    import time

    from .io import atomic_write

    data = job.model_dump(mode="json")
    data["_run"] = {"git": git_revision(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra}
    text = yaml.safe_dump(data, sort_keys=False)
    atomic_write(out_dir / name, lambda tmp: Path(tmp).write_text(text))


def write_frame_outputs(job: JobConfig, frame, stem: str, out_dir: Path) -> list[Path]:
    """EXR (all layers) and PNG preview of ``frame`` as ``out_dir/stem.{exr,png}``, written atomically.

    With ``render.replicas`` R > 1, replica k goes to ``stem_r{k}.{exr,png}``."""
    from .io import write_exr, write_png

    if frame.replicas > 1:
        return [p for k in range(frame.replicas) for p in write_frame_outputs(job, frame.replica(k), f"{stem}_r{k}", out_dir)]
    written = []
    if job.output.exr:
        written.append(write_exr(out_dir / f"{stem}.exr", frame.layers()))
    if job.output.png:
        written.append(write_png(out_dir / f"{stem}.png", frame.color, exposure=job.output.exposure))
    return written


def run_job(job: JobConfig, out_dir: Path | None = None, template: str | None = None, on_frame=None,
            fields: dict | None = None) -> dict:
    """Render every frame of ``job``; returns a summary dict (frames, seconds, files, non-finite counts, error).

    Args:
        out_dir: output folder (default ``job.output.dir``).
        template: file stem template (default ``job.output.name``); fields ``scene``, ``method``,
            ``frame``, ``spp``, ``seed`` and those of ``fields``. May contain ``/`` (sub-folders).
        on_frame: called with each :class:`Frame` after it is written (progress bars).
    """
    import time

    from .render import Renderer

    t0 = time.perf_counter()
    out_dir = Path(out_dir or job.output.dir)
    template = template or job.output.name
    scene = load_job_scene(job)
    if job.animation is not None:
        job.animation.check(scene, source="animation")
    renderer = Renderer(scene, job.render, animation=job.animation)
    name = scene_name(job)
    files: list[str] = []
    nonfinite: dict[str, int] = {}
    frame = None
    for _ in range(job.frames):
        frame = renderer.render_frame()
        stem = template.format(scene=name, method=job.render.method, frame=frame.stats["frame"], spp=job.render.spp,
                               seed=job.render.seed, **(fields or {}))
        files += [str(p) for p in write_frame_outputs(job, frame, stem, out_dir)]
        for k, v in frame.stats["nonfinite"].items():
            nonfinite[k] = nonfinite.get(k, 0) + int(v)
        if on_frame is not None:
            on_frame(frame)
    summary = {"scene": name, "method": job.render.method, "frames": job.frames, "width": renderer.width,
               "height": renderer.height, "spp": job.render.spp, "seconds": time.perf_counter() - t0,
               "ms_per_frame": 1e3 * frame.stats["time.total"], "rays": frame.stats["rays"],
               "embree_share": frame.stats["embree_seconds"] / max(frame.stats["time.total"], 1e-12),
               "nonfinite": sum(nonfinite.values()), "files": files}
    if job.reference:
        from .io import read_exr
        from .metrics import mse, relmse

        ref = read_exr(_resolve(job, job.reference))["color"]
        if ref.shape != tuple(frame.color.shape):
            raise ConfigError(f"reference: {job.reference} is {ref.shape[1]}x{ref.shape[0]}, the render is "
                              f"{renderer.width}x{renderer.height}")
        summary["relmse"] = relmse(frame.color, ref)
        summary["mse"] = mse(frame.color, ref)
    return summary
