"""The dataset job's config (``torch-restcv dataset CONFIG``): YAML validated by pydantic.

The format is described in :mod:`torch_restcv.dataset`, which renders it. This module imports no
torch, so ``torch-restcv dataset`` reports a bad file (unknown key, out-of-range value, ``--set``
typo, missing scene) in a fraction of a second; only the last check, that a Renderer accepts every
method, imports the renderer.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .config import RenderConfig, parse_config
from .errors import ConfigError

__all__ = ["DatasetConfig", "SceneEntry", "MethodEntry", "CameraSpec", "ReferenceSpec", "OutputSpec", "RaySpec",
           "load_dataset_config"]

_RESERVED_LAYERS = ("color", "reference", "albedo", "normal", "depth", "motion", "variance")


class SceneEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scene: str = Field(..., description="Scene file (relative to the config's folder) or builtin:cornell_box[:variant].")
    scene_params: dict[str, Any] = Field(default_factory=dict, description="XML <default> substitutions.")
    name: Optional[str] = Field(None, description="Name in output paths (default: as `torch-restcv render` names it).")


class MethodEntry(BaseModel):
    """One method: a RenderConfig ``method`` plus any RenderConfig overrides; ``name`` is its EXR layer."""

    model_config = ConfigDict(extra="allow")

    method: str = Field(..., description="RenderConfig.method.")
    name: Optional[str] = Field(None, description="Layer / folder name (default: the method).")


class CameraSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mode: Literal["scene", "random", "trajectory", "orbit"] = Field("random", description="scene: the scene camera; random: one static random view per path; trajectory: straight move between two random views; orbit: arc around the scene camera's target.")
    count: int = Field(1, gt=0, le=100000, description="Camera paths per scene.")
    frames: int = Field(1, gt=0, le=100000, description="Frames per path (a continuous sequence: temporal methods reuse across it).")
    seed: int = Field(0, ge=0, description="Seed of the random views (with the scene and path index).")
    strategy: Literal["perturb", "bbox"] = Field("perturb", description="Random views: perturb the scene camera, or look from a point in the bounding box at another.")
    jitter: float = Field(0.08, ge=0, description="perturb: origin jitter, in units of the bounding-box diagonal.")
    target_jitter: float = Field(0.08, ge=0, description="perturb: target jitter, in units of the bounding-box diagonal.")
    origin_scale: float = Field(0.8, gt=0, description="bbox: origins uniform in the bounding box scaled by this about its centre.")
    target_scale: float = Field(0.5, gt=0, description="bbox: targets uniform in the bounding box scaled by this.")
    min_coverage: float = Field(0.6, ge=0, le=1, description="Reject a view when fewer probe rays than this fraction hit the scene.")
    min_distance: float = Field(0.01, ge=0, description="Reject a view whose median probe hit is closer than this (units of the bounding-box diagonal): cameras inside or against geometry.")
    probe: int = Field(16, gt=0, le=256, description="Probe resolution (rays per side) of the coverage test.")
    max_tries: int = Field(200, gt=0, description="Random draws per view before giving up (ConfigError).")
    degrees_per_frame: float = Field(1.0, description="orbit: angular speed (the direction is random per path).")
    arc: float = Field(20.0, ge=0, description="orbit: start angle uniform in [-arc, arc] degrees from the scene camera.")


class ReferenceSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Literal["spp", "accumulate", "mitsuba", "none"] = Field("spp", description="spp: trc.render_reference with `spp` samples; accumulate: mean of `spp` consecutive 1-spp pt frames; mitsuba: Mitsuba 3's `path` on the exported scene (same camera, max_depth; box pixel filter), `spp` samples in `passes` passes; none.")
    spp: int = Field(256, gt=0, description="Samples per pixel of the reference.")
    passes: int = Field(16, ge=2, description="spp: independent passes the samples are split into (the variance comes from their spread).")
    seed: int = Field(7919, ge=0, lt=1 << 31, description="Reference seed (independent of the noisy seeds: references also use other frame keys).")
    variance: bool = Field(True, description="Write the per-pixel variance of the reference mean as variance.R/G/B.")
    mitsuba_variant: Optional[str] = Field(None, description="mitsuba: the Mitsuba variant (default: llvm_ad_rgb where it renders, else scalar_rgb).")


class OutputSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    dir: str = Field("out/dataset", description="Output folder (relative: to the current directory).")
    oidn_files: bool = Field(False, description="Also write OIDN training files per method: <name>_<spp>spp.{hdr,alb,nrm}.exr, <name>_ref.hdr.exr.")
    half: bool = Field(False, description="Store EXR pixels as 16-bit half floats.")
    format: Literal["exr", "noisebase"] = Field("exr", description="exr: one multi-layer EXR per frame; noisebase: one Zarr store per sequence and method in the noisebase package's training-sample layout (noisebase/<method>/seq_NNNN.zip; pip install torch_restcv[noisebase]).")
    noisebase_color: Literal["rgbe", "float"] = Field("rgbe", description="noisebase: per-sample radiance as RGBE uint8 with a per-frame exposure (what Noisebase's loader decodes) or float32.")


class RaySpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    num_cpus: float = Field(1.0, gt=0, description="CPUs per task (also its torch threads).")
    num_gpus: Optional[float] = Field(None, ge=0, description="GPUs per task (default: 1 when render.device is CUDA, else 0).")


class DatasetConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    scenes: list[Union[str, SceneEntry]] = Field(..., min_length=1, description="Scenes.")
    render: dict[str, Any] = Field(default_factory=dict, description="RenderConfig fields shared by every method.")
    methods: list[Union[str, MethodEntry]] = Field(default_factory=lambda: ["pt"], min_length=1, description="Methods (names or mappings with overrides).")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, description="Render seeds.")
    camera: CameraSpec = Field(default_factory=CameraSpec)
    reference: ReferenceSpec = Field(default_factory=ReferenceSpec)
    output: OutputSpec = Field(default_factory=OutputSpec)
    ray: RaySpec = Field(default_factory=RaySpec)
    seeds_together: bool = Field(True, description="EXR format: render the seeds of a (scene, path) unit whose missing frames agree as the replicas of one renderer per method (RenderConfig.replica_seeds): one wavefront instead of one render per seed, the same files (every seed's frames bit for bit its own render's) and records (timings: the batch's time over its seeds). false: one renderer per seed.")
    base_dir: Optional[str] = Field(None, description="Folder relative scene paths resolve against (default: the config file's).")

    @field_validator("render")
    @classmethod
    def _no_replicas(cls, v: dict) -> dict:
        # A dataset's independent realisations are its `seeds` (one file per seed and frame).
        if int(v.get("replicas", 1)) != 1:
            raise ValueError("replicas is not a shared setting: list several `seeds` (EXR files), or give a method "
                             "`replicas` (output.format noisebase: its samples axis)")
        return v

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v):
        if any(s < 0 or s >= 1 << 31 for s in v) or len(set(v)) != len(v):
            raise ValueError(f"expected distinct seeds in [0, 2^31), got {v}")
        return v

    # -- resolved views (after load_dataset_config) --
    def scene_entries(self) -> list[SceneEntry]:
        return [SceneEntry(scene=s) if isinstance(s, str) else s for s in self.scenes]

    def method_configs(self) -> list[tuple[str, RenderConfig]]:
        """(layer name, RenderConfig) per method, the shared ``render`` fields under each entry's overrides."""
        out = []
        for m in self.methods:
            m = MethodEntry(method=m) if isinstance(m, str) else m
            over = {k: v for k, v in m.model_dump().items() if k != "name"}
            out.append((m.name or m.method, RenderConfig(**{**self.render, **over})))
        return out


def _scene_label(entry: SceneEntry) -> str:
    if entry.name:
        return entry.name
    s = entry.scene
    if s.startswith("builtin:"):
        return s.split(":", 1)[1].replace(":", "_")
    p = Path(s)
    return p.parent.name or p.stem


def load_dataset_config(config: str | Path | dict, overrides: list[str] | None = None) -> DatasetConfig:
    """Read, override and validate a dataset config; every check runs here, before any rendering.

    Raises:
        ConfigError: naming the file and the field (``methods[1]: ...``, ``camera.frames: ...``).
    """
    from .jobs import apply_overrides, read_yaml_mapping

    if isinstance(config, dict):
        source, data = "<dataset>", dict(config)
    else:
        source, data = str(config), read_yaml_mapping(config)
        data.setdefault("base_dir", str(Path(config).resolve().parent))
    data = apply_overrides(data, overrides or [], source=f"{source}: --set")
    cfg = parse_config(data, source=source, model=DatasetConfig)
    parse_config(cfg.render, source=source, model=RenderConfig, prefix="render.")
    # ---- Methods: valid RenderConfigs with distinct layer names ----
    names, methods = [], []
    for i, m in enumerate(cfg.methods):
        entry = MethodEntry(method=m) if isinstance(m, str) else m
        over = {k: v for k, v in entry.model_dump().items() if k != "name"}
        rc = parse_config({**cfg.render, **over}, source=source, model=RenderConfig, prefix=f"methods[{i}].")
        methods.append((entry.method, rc))
        name = entry.name or entry.method
        if not name.isidentifier() or name in _RESERVED_LAYERS:
            raise ConfigError(f"{source}: methods[{i}].name: expected an identifier other than {_RESERVED_LAYERS}, got {name!r}")
        names.append(name)
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: methods: layer names must be distinct (give repeated methods a `name`), got {names}")
    for i, (method, rc) in enumerate(methods):
        if rc.replicas != 1 and cfg.output.format != "noisebase":
            raise ConfigError(f"{source}: methods[{i}] ({method}): replicas: only output.format noisebase stores several "
                              f"samples per pixel (its samples axis); with EXR files list several `seeds`")
    if cfg.output.format == "noisebase":
        if cfg.output.oidn_files:
            raise ConfigError(f"{source}: output.oidn_files: OIDN files are written with output.format exr only")
        from .noisebase_store import require_zarr

        require_zarr()
    # ---- Scenes: built-in names and files exist (loading them is the units' work) ----
    labels = []
    for i, entry in enumerate(cfg.scene_entries()):
        if entry.scene.startswith("builtin:"):
            parts = entry.scene.split(":")
            if parts[1] != "cornell_box" or (len(parts) > 2 and parts[2] not in _cornell_variants()):
                raise ConfigError(f"{source}: scenes[{i}]: unknown built-in {entry.scene!r} "
                                  f"(available: builtin:cornell_box[:{'|'.join(_cornell_variants())}])")
        else:
            p = Path(entry.scene)
            if not p.is_absolute() and cfg.base_dir:
                p = Path(cfg.base_dir) / p
            if not p.is_file():
                raise ConfigError(f"{source}: scenes[{i}]: scene file {entry.scene!r} does not exist (looked at {p})")
        labels.append(_scene_label(entry))
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{source}: scenes: output names must be distinct (set `name`), got {labels}")
    # ---- Methods: what only a Renderer checks (on a 4x4 box, no duplicated rules). Last: this imports torch ----
    from .render import Renderer
    from .scene import cornell_box

    probe_scene = cornell_box(width=4, height=4)
    for i, (method, rc) in enumerate(methods):
        try:
            Renderer(probe_scene, rc.model_copy(update={"width": 4, "height": 4, "device": "cpu"}))
        except ConfigError as e:
            raise ConfigError(f"{source}: methods[{i}] ({method}): {e}") from None
    return cfg


def _cornell_variants() -> tuple[str, ...]:
    """The built-in Cornell box variants (torch-free, ``scene_names``)."""
    from .scene_names import CORNELL_VARIANTS

    return CORNELL_VARIANTS
