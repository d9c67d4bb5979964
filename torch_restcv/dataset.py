"""Training-data generation: ``torch-restcv dataset CONFIG`` / :func:`run_dataset`.

A dataset job renders scenes x camera paths x seeds x methods. Every frame becomes one multi-layer
EXR with the noisy colour of each method, a reference, and the auxiliary buffers::

    color.R/G/B              the first method's colour (what viewers and FLIP show)
    <method>.R/G/B           each method's colour (layer name: the method's ``name``)
    reference.R/G/B          the reference (independent seed)
    albedo.R/G/B, normal.X/Y/Z, depth.Z, motion.X/Y   primary-hit buffers (the first method's)
    variance.R/G/B           variance of the reference's mean (``reference.variance: true``)

A diffuse / specular split is *not* written: the renderer does not separate its lobes.

Config (YAML, validated without torch by :mod:`torch_restcv.dataset_config`; relative scene paths
resolve against the config file's folder)::

    scenes: [builtin:cornell_box, {scene: ../scenes/glossy_room.xml, name: room}]
    render: {width: 64, height: 64, max_depth: 8}          # RenderConfig fields shared by all methods
    methods: [pt, {method: restir_pt, name: restir}, {method: pt, spp: 4, name: pt4}]
    seeds: [0, 1]
    camera: {mode: trajectory, count: 2, frames: 8}       # scene | random | trajectory | orbit
    reference: {kind: spp, spp: 256}                      # spp | accumulate | mitsuba | none
    output: {dir: out/dataset, oidn_files: true}          # format: exr | noisebase
    ray: {num_cpus: 1}                                    # per task, with --ray-address

Camera paths are reproducible (seeded by ``camera.seed``, the scene and the path index) and reuse
:mod:`torch_restcv.scene.animation`: ``random`` is one static random view per path, ``trajectory``
a straight keyframed move between two random views, ``orbit`` an arc around the scene camera's
target. Random views perturb the scene camera (``strategy: perturb``) or look from a point in the
scene's bounding box at another (``strategy: bbox``); a view (every frame of a path) is rejected
when fewer than ``min_coverage`` of its probe rays hit the scene.

Resumable and safe. All files are written atomically, and each frame's record (``frame_NNNN.json``
next to its EXR) is written last: a frame is complete iff its record exists, names the frame's
config hash and all its files exist. A rerun skips complete frames and redoes the others; a kill
loses at most the frames in flight. Temporal methods (everything but ``pt``) carry state across
frames, so a sequence resumed at frame k re-renders frames 0..k-1 *without writing them* and then
produces exactly the frames of an uninterrupted run; ``pt`` re-renders only frame k-1 (its camera
gives frame k's motion vectors). ``manifest.jsonl`` (one record per frame, sorted) and
``summary.json`` are rebuilt from the records at the end of every run.

``output.format: noisebase`` writes, instead of EXRs, one Zarr store per sequence and method in the
noisebase package's training-sample layout (:mod:`torch_restcv.noisebase_store`), with several
samples per pixel where a method renders several (``pt`` with ``spp`` > 1, a method's
``replicas``). ``reference.kind: mitsuba`` renders references with Mitsuba 3
(:class:`torch_restcv.bench.mitsuba.MitsubaReference`). Records and the summary carry frames per
hour per method and the share of frame time spent on the reference.

Distributed: ``ray_address`` (``auto``, ``local`` or ``HOST:PORT``) runs one Ray task per (scene,
path) unit, with ``ray.num_gpus`` GPUs per task (default 1 when the render device is CUDA). Tasks
write their frames themselves, so on a multi-node cluster ``output.dir`` must be a shared file system.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .config import RenderConfig, parse_config
from .dataset_config import (CameraSpec, DatasetConfig, MethodEntry, OutputSpec, RaySpec, ReferenceSpec,  # noqa: F401
                             SceneEntry, _scene_label, load_dataset_config)
from .errors import ConfigError
from .methods import METHOD_TABLE

__all__ = ["DatasetConfig", "CameraSpec", "ReferenceSpec", "load_dataset_config", "camera_paths", "random_view",
           "run_dataset", "run_unit", "expected_frames", "TEMPORAL_FREE_METHODS"]

TEMPORAL_FREE_METHODS = tuple(m.name for m in METHOD_TABLE if not m.temporal)
"""Methods whose frame f depends on nothing rendered before it (except the previous camera, for motion)."""


def _job_for(cfg: DatasetConfig, entry: SceneEntry, render: RenderConfig):
    from .jobs import JobConfig

    return JobConfig(scene=entry.scene, scene_params=entry.scene_params, render=render, base_dir=cfg.base_dir)


# ---- Camera paths ------------------------------------------------------------------------------
def _bbox(scene) -> tuple[np.ndarray, np.ndarray]:
    v = scene.vertices.reshape(-1, 3).double().cpu().numpy()
    return v.min(0), v.max(0)


def _coverage(intersector, camera, res: int) -> tuple[float, float]:
    """(fraction of probe rays that hit, median hit distance) of a ``res``-wide probe image of ``camera``."""
    from .scene.camera import film_position, generate_rays

    aspect = camera.width / camera.height
    w, h = (res, max(1, round(res / aspect))) if aspect >= 1 else (max(1, round(res * aspect)), res)
    pix = torch.arange(w * h)
    xy = film_position(pix, w, h, 0.5)
    o, d = generate_rays(camera.with_resolution(w, h), xy, w, h)
    hit = intersector.intersect(o, d)
    t = hit.t[hit.valid]
    return float(hit.valid.float().mean()), float(t.median()) if t.numel() else 0.0


def _camera_frame(scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Scene camera origin, target (along its axis, at the distance of the bounding-box centre), up, diagonal."""
    lo, hi = _bbox(scene)
    m = scene.camera.to_world.double().cpu().numpy()
    o, fwd, up = m[:3, 3], m[:3, 2] / np.linalg.norm(m[:3, 2]), m[:3, 1] / np.linalg.norm(m[:3, 1])
    dist = max(float(np.dot(0.5 * (lo + hi) - o, fwd)), 1e-3 * float(np.linalg.norm(hi - lo)))
    return o, o + fwd * dist, up, float(np.linalg.norm(hi - lo))


def random_view(scene, spec: CameraSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One random (origin, target, up) drawn with ``rng`` by ``spec.strategy`` (not yet coverage-tested)."""
    o, t, up, diag = _camera_frame(scene)
    if spec.strategy == "perturb":
        return o + rng.normal(size=3) * spec.jitter * diag, t + rng.normal(size=3) * spec.target_jitter * diag, up
    lo, hi = _bbox(scene)
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return (c + (rng.uniform(-1, 1, 3) * half * spec.origin_scale), c + rng.uniform(-1, 1, 3) * half * spec.target_scale, up)


def camera_paths(scene, spec: CameraSpec, scene_index: int, width: int, height: int, paths: list[int] | None = None):
    """Camera paths of a scene: a list of :class:`~torch_restcv.scene.animation.Animation` (or None: the scene camera).

    Reproducible: path p draws from ``numpy.random.default_rng([spec.seed, scene_index, p])``, so a
    path does not depend on how many others there are or on which worker renders it. ``paths``
    selects path indices (default: all ``spec.count``).

    Raises:
        ConfigError: no view with enough coverage in ``spec.max_tries`` draws.
    """
    from .accel import EmbreeIntersector
    from .scene.animation import Animation, CameraKeyframe, CameraPath, OrbitPath
    from .scene.transforms import look_at

    paths = list(range(spec.count)) if paths is None else list(paths)
    if spec.mode == "scene":
        return [None] * len(paths)
    inter = EmbreeIntersector(scene.vertices.float().cpu(), threads=1)
    base = scene.camera.with_resolution(width, height)
    last = spec.frames - 1
    near = spec.min_distance * _camera_frame(scene)[3]

    def covered(anim) -> bool:
        frames = [0] if spec.mode == "random" else range(spec.frames)
        for f in frames:
            cov, dist = _coverage(inter, anim.camera_at(f, base), spec.probe)
            if cov < spec.min_coverage or dist < near:
                return False
        return True

    def draw_view(rng) -> np.ndarray:
        for _ in range(spec.max_tries):
            o, t, up = random_view(scene, spec, rng)
            try:
                m = look_at(o, t, up)
            except ValueError:
                continue
            if covered(Animation(camera=CameraPath(matrices=[m.tolist()]))):
                return o, t, up
        raise ConfigError(f"camera: no view of {scene.source} with coverage >= {spec.min_coverage} (median hit distance "
                          f">= {spec.min_distance} x diagonal) in {spec.max_tries} "
                          f"draws (strategy {spec.strategy}); lower camera.min_coverage or change the strategy")

    out = []
    for p in paths:
        rng = np.random.default_rng([spec.seed, scene_index, p])
        for _ in range(spec.max_tries):
            if spec.mode == "random":
                o, t, up = draw_view(rng)
                anim = Animation(camera=CameraPath(matrices=[look_at(o, t, up).tolist()]))
            elif spec.mode == "trajectory":
                a, b = draw_view(rng), draw_view(rng)
                keys = [CameraKeyframe(frame=0, origin=tuple(a[0]), target=tuple(a[1]), up=tuple(a[2]))]
                if last > 0:
                    keys.append(CameraKeyframe(frame=last, origin=tuple(b[0]), target=tuple(b[1]), up=tuple(a[2])))
                anim = Animation(camera=CameraPath(keyframes=keys))
            else:  # orbit around the scene camera's target, starting near the scene camera
                o, t, up, _ = _camera_frame(scene)
                v = o - t
                h = float(np.dot(v, up))
                r = float(np.linalg.norm(v - h * up))
                probe = OrbitPath(center=tuple(t), radius=1.0, degrees_per_frame=90.0, up=tuple(up))
                path = CameraPath(orbit=probe)
                e2 = path.matrix_at(0, base)[0][:3, 3] - t   # the orbit's own axes (angle 0 and 90 degrees)
                e1 = path.matrix_at(1, base)[0][:3, 3] - t
                a0 = math.degrees(math.atan2(float(np.dot(v, e1)), float(np.dot(v, e2))))
                sign = 1.0 if rng.uniform() < 0.5 else -1.0
                anim = Animation(camera=CameraPath(orbit=OrbitPath(
                    center=tuple(t), radius=max(r, 1e-6), height=h, up=tuple(up), degrees_per_frame=sign * spec.degrees_per_frame,
                    start_degrees=a0 + rng.uniform(-spec.arc, spec.arc))))
            if spec.mode == "random" or covered(anim):
                break
        else:
            raise ConfigError(f"camera: no {spec.mode} path of {scene.source} keeps coverage >= {spec.min_coverage} "
                              f"on all {spec.frames} frames in {spec.max_tries} draws")
        out.append(anim)
    return out


# ---- Units: (scene, path) ------------------------------------------------------------------------
def _sha(data) -> str:
    return hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _unit_definition(cfg: DatasetConfig, scene_index: int, path_index: int) -> dict:
    """Everything that defines a unit's pixels (not where they go): hashed into each frame's config hash."""
    entry = cfg.scene_entries()[scene_index]
    scene = entry.scene if entry.scene.startswith("builtin:") or not cfg.base_dir else str((Path(cfg.base_dir) / entry.scene).resolve())
    return {"scene": scene, "scene_params": entry.scene_params,
            "methods": [(n, rc.model_dump(mode="json")) for n, rc in cfg.method_configs()],
            "camera": cfg.camera.model_dump(mode="json"), "reference": cfg.reference.model_dump(mode="json"),
            "half": cfg.output.half, "oidn_files": cfg.output.oidn_files, "scene_index": scene_index, "path": path_index,
            **({"format": "noisebase", "noisebase_color": cfg.output.noisebase_color, "seeds": cfg.seeds}
               if cfg.output.format == "noisebase" else {})}


def _frame_paths(cfg: DatasetConfig, scene_index: int, path_index: int, seed: int, frame: int) -> tuple[Path, Path]:
    label = _scene_label(cfg.scene_entries()[scene_index])
    d = Path(cfg.output.dir) / label / f"path_{path_index:03d}" / f"seed_{seed}"
    return d / f"frame_{frame:04d}.exr", d / f"frame_{frame:04d}.json"


def _config_hash(unit_hash: str, seed: int, frame: int) -> str:
    return _sha([unit_hash, seed, frame])


_STORE_HASHES: dict[tuple[str, int], dict] = {}


def _store_hashes(stem: str) -> dict:
    """Frame hashes of a Noisebase store (cached by the zip's / the attributes file's mtime)."""
    from .noisebase_store import NoisebaseSequence

    seq = NoisebaseSequence(Path(stem), 0, 0, 0, 0)
    probe = seq.zip if seq.zip.is_file() else seq.dir / ".zattrs"
    try:
        key = (str(probe), probe.stat().st_mtime_ns)
    except OSError:
        return {}
    if key not in _STORE_HASHES:
        _STORE_HASHES[key] = seq.hashes()
    return _STORE_HASHES[key]


def _complete(record_path: Path, config_hash: str) -> bool:
    try:
        rec = json.loads(record_path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if rec.get("config_hash") != config_hash or not all(Path(f).is_file() for f in rec.get("files", [])):
        return False
    # Noisebase format: the frame is in each method's sequence store (packed or not) under this hash
    return all(_store_hashes(stem).get(str(rec.get("frame"))) == config_hash for stem in rec.get("stores", []))


def _store_stem(cfg: DatasetConfig, method: str, scene_index: int, path_index: int, seed: int) -> Path:
    """``<output.dir>/noisebase/<method>/seq_NNNN`` (NNNN: the sequence's index in plan order)."""
    from .noisebase_store import sequence_index

    idx = sequence_index(cfg.camera.count, len(cfg.seeds), scene_index, path_index, cfg.seeds.index(seed))
    return Path(cfg.output.dir) / "noisebase" / method / f"seq_{idx:04d}"


def sample_config(rc: RenderConfig) -> tuple[RenderConfig, int]:
    """(RenderConfig, samples per pixel S) a method renders with in the Noisebase format.

    ``pt`` with ``spp`` n (and ``replicas`` R) renders n x R one-sample replicas, each one sample of
    the samples axis; the other methods render their ``replicas`` (each an independent estimate).
    """
    if rc.method == "pt" and rc.spp > 1:
        rc = rc.model_copy(update={"replicas": rc.spp * rc.replicas, "spp": 1})
    need = [a for a in ("albedo", "normal", "depth", "motion") if a not in rc.aovs]
    if need:   # the store's buffers
        rc = rc.model_copy(update={"aovs": [*rc.aovs, *need]})
    return rc, int(rc.replicas)


def expected_frames(cfg: DatasetConfig) -> list[tuple[int, int, int, int, Path, Path, str]]:
    """Every frame of the job: (scene, path, seed, frame, exr path, record path, config hash)."""
    out = []
    for si in range(len(cfg.scenes)):
        for p in range(cfg.camera.count):
            uh = _sha(_unit_definition(cfg, si, p))
            for s in cfg.seeds:
                for f in range(cfg.camera.frames):
                    exr, rec = _frame_paths(cfg, si, p, s, f)
                    out.append((si, p, s, f, exr, rec, _config_hash(uh, s, f)))
    return out


def _reference(scene, camera, cfg: DatasetConfig, render: RenderConfig, mitsuba=None):
    """(colour (H, W, 3), variance of the mean (H, W, 3) or None, seconds) of the reference at ``camera``.

    ``mitsuba``: the unit's :class:`~torch_restcv.bench.mitsuba.MitsubaReference` (``kind: mitsuba``).
    """
    from .render import Renderer, render_reference

    t0 = time.perf_counter()
    spec = cfg.reference
    if spec.kind == "mitsuba":
        mean, var = mitsuba.render(camera, spp=spec.spp, passes=min(spec.passes, spec.spp), seed=spec.seed)
        return (torch.from_numpy(mean), torch.from_numpy(var), time.perf_counter() - t0)
    sc = dataclasses.replace(scene, camera=camera)
    rc = render.model_copy(update={"method": "pt", "seed": spec.seed, "aovs": []})
    if spec.kind == "spp":
        f = render_reference(sc, rc, spp=spec.spp, passes=min(spec.passes, spec.spp))
        return f.color, f.variance, time.perf_counter() - t0
    # accumulate: running mean / sum of squares of a 1-spp pt sequence at this camera
    r = Renderer(sc, rc.model_copy(update={"spp": 1}))
    s1 = s2 = None
    for _ in range(spec.spp):
        c = r.render_frame().color.double()
        s1, s2 = (c, c * c) if s1 is None else (s1 + c, s2 + c * c)
    n = spec.spp
    mean = s1 / n
    var = ((s2 / n - mean * mean).clamp_min(0) * n / max(n - 1, 1) / n) if n > 1 else torch.full_like(mean, float("nan"))
    return mean.float(), var.float(), time.perf_counter() - t0


def run_unit(cfg: DatasetConfig, scene_index: int, path_index: int, on_frame: Callable[[dict], None] | None = None) -> dict:
    """Render the missing frames of one (scene, path) unit, all seeds and methods. Returns counts.

    Every written frame's record is passed to ``on_frame`` (progress bars).
    """
    from .jobs import git_revision, load_job_scene
    from .render import Renderer

    t_unit = time.perf_counter()
    entry = cfg.scene_entries()[scene_index]
    methods = cfg.method_configs()
    unit_hash = _sha(_unit_definition(cfg, scene_index, path_index))
    frames = cfg.camera.frames
    todo: dict[int, list[int]] = {}
    for s in cfg.seeds:
        missing = [f for f in range(frames) if not _complete(_frame_paths(cfg, scene_index, path_index, s, f)[1],
                                                               _config_hash(unit_hash, s, f))]
        if missing:
            todo[s] = missing
    if not todo:
        return {"rendered": 0, "skipped": len(cfg.seeds) * frames, "seconds": time.perf_counter() - t_unit}
    render0 = methods[0][1]
    scene = load_job_scene(_job_for(cfg, entry, render0))
    width, height = int(render0.width or scene.camera.width), int(render0.height or scene.camera.height)
    anim = camera_paths(scene, cfg.camera, scene_index, width, height, paths=[path_index])[0]
    if cfg.camera.mode == "random":
        # A static view is the scene's camera, not an animation: the Renderer then keeps one Camera
        # object and the motion vectors are exactly zero (not projection round-off).
        scene = dataclasses.replace(scene, camera=anim.camera_at(0, scene.camera))
        anim = None
    static_cam = anim is None or cfg.camera.mode == "random" or frames == 1
    temporal = any(rc.method not in TEMPORAL_FREE_METHODS for _, rc in methods)
    label = _scene_label(entry)
    nb = cfg.output.format == "noisebase"
    if nb:
        from .noisebase_store import NoisebaseSequence
    mitsuba = None
    if cfg.reference.kind == "mitsuba":
        from .bench.mitsuba import MitsubaReference

        mitsuba = MitsubaReference.for_entry(entry, cfg.base_dir, width, height,
                                             _max_depth(render0, scene), variant=cfg.reference.mitsuba_variant)
    refs: dict[int, tuple] = {}
    git = git_revision()
    rendered = 0
    for group, missing in seed_groups(todo, together=cfg.seeds_together and not nb):
        run_cfgs = [(name, sample_config(rc) if nb else (rc, 1)) for name, rc in methods]
        if len(group) == 1:
            renderers = [(name, Renderer(scene, rc.model_copy(update={"seed": group[0]}), animation=anim))
                         for name, (rc, _) in run_cfgs]
        else:   # the group's seeds as replicas of one renderer: each replica is its seed's render, bit for bit
            renderers = [(name, Renderer(scene, rc.model_copy(update={"seed": group[0], "replicas": len(group),
                                                                      "replica_seeds": list(group)}), animation=anim))
                         for name, (rc, _) in run_cfgs]
        stores = {}
        if nb:
            seed = group[0]
            stores = {name: NoisebaseSequence(_store_stem(cfg, name, scene_index, path_index, seed), frames, height, width,
                                              spp, cfg.output.noisebase_color).open()
                      for name, (_, spp) in run_cfgs}
        want = set(missing)
        # Frames before the first missing one are re-rendered (not written) for the temporal state
        # (temporal methods) or for the previous camera of the motion vectors (pt only).
        start = 0 if temporal else max(0, min(missing) - 1)
        for f in range(start, max(missing) + 1):
            if not temporal and f not in want and f + 1 not in want:
                continue
            t0 = time.perf_counter()
            batch = [(name, r.render_frame(f)) for name, r in renderers]
            if f not in want:
                continue
            batch_s = time.perf_counter() - t0
            for r_index, seed in enumerate(group):
                t0 = time.perf_counter() - batch_s / len(group)   # this seed's share of the batch
                outs = batch if len(group) == 1 else [(name, _seed_view(fr, r_index, len(group))) for name, fr in batch]
                rendered += _write_frame(cfg, scene, scene_index, path_index, entry, unit_hash, label, seed, f, outs,
                                         renderers, refs, static_cam, render0, mitsuba, nb, stores, width, height, git,
                                         t0, on_frame)
        for st in stores.values():
            st.pack_if_complete()
    skipped = len(cfg.seeds) * frames - rendered
    return {"rendered": rendered, "skipped": skipped, "seconds": time.perf_counter() - t_unit}


def seed_groups(todo: dict[int, list[int]], together: bool) -> list[tuple[tuple[int, ...], list[int]]]:
    """The seeds to render in one renderer each: seeds whose missing frames agree form one group (in
    the job's seed order) when ``together``, else every seed alone. ``todo``: seed -> missing frames."""
    if not together:
        return [((s,), m) for s, m in todo.items()]
    groups: dict[tuple[int, ...], list[int]] = {}
    for s, m in todo.items():
        groups.setdefault(tuple(m), []).append(s)
    return [(tuple(seeds), list(m)) for m, seeds in groups.items()]


def _seed_view(fr, r: int, n: int):
    """Replica ``r`` of a batch frame as that seed's frame; its timings are the batch's over ``n``."""
    one = fr.replica(r)
    stats = dict(one.stats)
    stats["time.total"] = float(fr.stats["time.total"]) / n
    stats["batched_seeds"] = n
    return dataclasses.replace(one, stats=stats)


def _write_frame(cfg, scene, scene_index, path_index, entry, unit_hash, label, seed, f, outs, renderers, refs,
                 static_cam, render0, mitsuba, nb, stores, width, height, git, t0, on_frame) -> int:
    """Write frame ``f`` of ``seed`` (its EXR or Noisebase chunks, then its record, last). Returns 1."""
    from .io import atomic_write, write_exr
    from .metrics import mse, relmse

    cam = renderers[0][1].camera
    rkey = 0 if static_cam else f
    ref_s = 0.0   # seconds spent on this frame's reference (0 when shared with an earlier frame)
    if cfg.reference.kind != "none" and rkey not in refs:
        refs[rkey] = _reference(scene, cam, cfg, render0, mitsuba)
        ref_s = refs[rkey][2]
    ref, var, _ = refs.get(rkey, (None, None, 0.0))
    exr, rec_path = _frame_paths(cfg, scene_index, path_index, seed, f)
    chash = _config_hash(unit_hash, seed, f)
    t_write = time.perf_counter()
    files, store_stems = [], []
    # The camera's Noisebase arrays (matrices for the record too; no projection matrix for orthographic)
    cam_data = _noisebase_camera(cam, width, height) if cam.type != "orthographic" else None
    if nb:
        # ---- Noisebase: one chunk per array in each method's sequence store ------------
        layers = sorted(stores[outs[0][0]]._arrays())
        for mi_, (name, fr) in enumerate(outs):
            data = _noisebase_frame(fr, cam, width, height, ref, var, cfg.output.noisebase_color,
                                    np.random.default_rng([seed, f, mi_, 0x4E42]))
            stores[name].write_frame(f, {**data, **cam_data}, chash)
            store_stems.append(str(_store_stem(cfg, name, scene_index, path_index, seed)))
    else:
        # ---- The frame's EXR: methods, reference, buffers --------------------------------
        first = outs[0][1]
        layers = {"color": first.color, **{name: fr.color for name, fr in outs}}
        if ref is not None:
            layers["reference"] = ref
        layers.update(first.aovs)
        if var is not None and cfg.reference.variance:
            layers["variance"] = var
        meta = {"torch_restcv.config_hash": chash, "torch_restcv.frame": f, "torch_restcv.seed": seed,
                "torch_restcv.methods": [n for n, _ in outs]}
        files = [write_exr(exr, layers, half=cfg.output.half, metadata=meta)]
        if cfg.output.oidn_files:
            files += _write_oidn(cfg, label, path_index, seed, f, outs, ref)
        layers = sorted(layers)
    write_s = time.perf_counter() - t_write
    frame_s = time.perf_counter() - t0
    times = {n: float(fr.stats["time.total"]) for n, fr in outs}
    record = {
        "id": f"{label}/path_{path_index:03d}/seed_{seed}/frame_{f:04d}", "scene": label, "scene_index": scene_index,
        "path": path_index, "seed": seed, "frame": f, "config_hash": chash, "unit_hash": unit_hash,
        "seeds": {"render": seed, "reference": cfg.reference.seed if ref is not None else None,
                  "camera": [cfg.camera.seed, scene_index, path_index]},
        "width": width, "height": height, "methods": [n for n, _ in outs],
        "spp": {n: int(fr.stats.get("spp", 1)) for n, fr in outs},
        "samples": {n: int(fr.replicas) for n, fr in outs},
        "camera": cam.to_world.double().cpu().tolist(), "fov": cam.fov, "fov_axis": cam.fov_axis,
        "camera_matrices": {k: v.tolist() for k, v in cam_data.items()
                            if k in ("view_proj_mat", "proj_mat")} if cam_data is not None else None,
        "format": cfg.output.format, "reference_kind": cfg.reference.kind,
        "timings": {**times, "reference": ref_s, "write": write_s, "frame": frame_s},
        "throughput": _frame_throughput(times, ref_s, frame_s),
        "nonfinite": {n: int(sum(fr.stats["nonfinite"].values())) for n, fr in outs},
        "error": ({n: {"relmse": relmse(_mean_samples(fr.color), ref), "mse": mse(_mean_samples(fr.color), ref)}
                   for n, fr in outs} if ref is not None else None),
        "layers": layers, "files": [str(p) for p in files], "git": git,
    }
    if nb:
        record["stores"] = store_stems
    text = json.dumps(record, sort_keys=True)
    atomic_write(rec_path, lambda tmp: Path(tmp).write_text(text))   # last: marks the frame complete
    if on_frame is not None:
        on_frame(record)
    return 1


def _max_depth(rc: RenderConfig, scene) -> int:
    """The max_depth a Renderer uses for ``rc`` on ``scene`` (config, else the scene's, else 8)."""
    md = rc.max_depth if rc.max_depth is not None else (scene.max_depth if scene.max_depth is not None else 8)
    return int(md)


def _mean_samples(color: torch.Tensor) -> torch.Tensor:
    """A frame's colour as one image: the mean over replicas (the Noisebase samples) when it has them."""
    return color.mean(0) if color.dim() == 4 else color


def _noisebase_camera(cam, width: int, height: int) -> dict[str, np.ndarray]:
    from .noisebase_store import camera_arrays

    return camera_arrays(cam, width, height)


def _noisebase_frame(fr, cam, width: int, height: int, ref, var, color_format: str, rng) -> dict[str, np.ndarray]:
    """One frame's per-pixel Noisebase arrays (channels first, samples last) from a rendered frame.

    Positions come from the pixel-centre primary rays and the ``depth`` buffer (distance from the
    near plane); misses are put at :data:`~torch_restcv.noisebase_store.FAR` along the ray. The
    dataset animates cameras only, so the world-space motion of every surface point is 0.
    """
    from .noisebase_store import FAR, compress_rgbe
    from .scene.camera import film_position, generate_rays

    S = fr.replicas
    per = lambda x: (x if x.dim() == 4 else x.unsqueeze(0)).permute(3, 1, 2, 0).contiguous().cpu().numpy()  # noqa: E731
    color = per(fr.color.float())
    out = {}
    if color_format == "rgbe":
        out["color"], out["exposure"] = compress_rgbe(color, rng)
    else:
        out["color"] = color
    pix = torch.arange(width * height)
    o, d = generate_rays(cam, film_position(pix, width, height, 0.5), width, height)
    depth = fr.aovs["depth"]
    depth = (depth if depth.dim() == 4 else depth.unsqueeze(0)).reshape(S, -1, 1).cpu().double()
    o, d = o.double().unsqueeze(0), d.double().unsqueeze(0)
    p = torch.where(depth > 0, o + d * depth, o + d * FAR)
    out["position"] = per(p.reshape(S, height, width, 3).float())
    out["motion"] = np.zeros_like(out["position"])
    out["normal"] = per(fr.aovs["normal"])
    out["diffuse"] = per(fr.aovs["albedo"])
    first = lambda x: (x[0] if x.dim() == 4 else x).permute(2, 0, 1).contiguous().cpu().numpy()  # noqa: E731
    out["depth"] = first(fr.aovs["depth"])
    out["screen_motion"] = first(fr.aovs["motion"])
    if ref is not None:
        out["reference"] = ref.permute(2, 0, 1).cpu().numpy()
    if var is not None:
        out["reference_variance"] = var.permute(2, 0, 1).cpu().numpy()
    return out


def _frame_throughput(times: dict[str, float], ref_s: float, frame_s: float) -> dict:
    """Frames per hour of each method alone, of the whole frame (methods + reference + writes), reference share."""
    return {"frames_per_hour": {n: 3600.0 / max(t, 1e-9) for n, t in times.items()},
            "frame_frames_per_hour": 3600.0 / max(frame_s, 1e-9),
            "reference_share": ref_s / max(frame_s, 1e-9)}


def throughput_summary(records: list[dict]) -> dict:
    """Job throughput from frame records: frames per hour per method (alone and with the reference
    and writes of its frames' share), of whole frames, and the share of frame time spent on references."""
    if not records:
        return {}
    n = len(records)
    ref = sum(r["timings"].get("reference", 0.0) for r in records)
    tot = sum(r["timings"].get("frame", 0.0) for r in records)
    methods = records[0]["methods"]
    per = {m: sum(r["timings"].get(m, 0.0) for r in records) for m in methods}
    write = sum(r["timings"].get("write", 0.0) for r in records)
    return {"frames": n, "reference_seconds": ref, "frame_seconds": tot, "reference_share": ref / max(tot, 1e-9),
            "frames_per_hour": 3600.0 * n / max(tot, 1e-9),
            "method_frames_per_hour": {m: 3600.0 * n / max(t, 1e-9) for m, t in per.items()},
            "method_frames_per_hour_with_reference": {m: 3600.0 * n / max(t + ref + write, 1e-9) for m, t in per.items()}}


def _write_noisebase_index(cfg: DatasetConfig) -> list[Path]:
    """``noisebase/<method>/noisebase.json``: the ``src`` options of Noisebase's TrainingSampleLoader_v1
    for the method's stores, and which (scene, path, seed) each sequence index is."""
    from .io import atomic_write
    from .noisebase_store import sequence_index

    out = []
    width = height = None
    for name, rc in cfg.method_configs():
        rows = []
        for si, entry in enumerate(cfg.scene_entries()):
            for p in range(cfg.camera.count):
                for k, seed in enumerate(cfg.seeds):
                    idx = sequence_index(cfg.camera.count, len(cfg.seeds), si, p, k)
                    stem = _store_stem(cfg, name, si, p, seed)
                    rows.append({"index": idx, "scene": _scene_label(entry), "path": p, "seed": seed,
                                 "file": f"{stem.name}.zip", "complete": Path(str(stem) + ".zip").is_file()})
        rec = next((json.loads(r.read_text()) for *_, r, h in expected_frames(cfg) if _complete(r, h)), None)
        if rec is not None:
            width, height = rec["width"], rec["height"]
        src = {"files": "seq_{index:04d}.zip", "sequences": len(rows), "frames_per_sequence": cfg.camera.frames,
               "crop": min(width, height) if width else None, "samples": sample_config(rc)[1],
               "rendering_height": height, "rendering_width": width}
        body = json.dumps({"src": src, "data_path": str(Path(cfg.output.dir) / "noisebase" / name),
                           "color": cfg.output.noisebase_color, "sequences": rows}, indent=1)
        path = Path(cfg.output.dir) / "noisebase" / name / "noisebase.json"
        out.append(atomic_write(path, lambda tmp: Path(tmp).write_text(body)))
    return out


def _write_oidn(cfg, label, path_index, seed, frame, outs, ref) -> list[Path]:
    """OIDN training-set files (``<name>_<spp>spp.hdr.exr`` / ``.alb.exr`` / ``.nrm.exr``, ``<name>_ref.hdr.exr``) per method."""
    from .io import write_exr

    stem = f"{label}_p{path_index:03d}_s{seed}_f{frame:04d}"
    files = []
    for name, fr in outs:
        d = Path(cfg.output.dir) / "oidn" / name
        spp = int(fr.stats.get("spp", 1))
        files.append(write_exr(d / f"{stem}_{spp:04d}spp.hdr.exr", {"color": fr.color}, half=cfg.output.half))
        if "albedo" in fr.aovs:
            files.append(write_exr(d / f"{stem}_{spp:04d}spp.alb.exr", {"color": fr.aovs["albedo"]}, half=cfg.output.half))
        if "normal" in fr.aovs:
            files.append(write_exr(d / f"{stem}_{spp:04d}spp.nrm.exr", {"color": fr.aovs["normal"]}, half=cfg.output.half))
        if ref is not None:
            files.append(write_exr(d / f"{stem}_ref.hdr.exr", {"color": ref}, half=cfg.output.half))
    return files


def _ray_unit(cfg_data: dict, scene_index: int, path_index: int, threads: int) -> dict:
    """Ray task body: one unit, from the plain config dict (re-validated in the worker)."""
    torch.set_num_threads(max(1, threads))
    cfg = parse_config(cfg_data, source="<dataset>", model=DatasetConfig)
    return run_unit(cfg, scene_index, path_index)


def _run_on_ray(cfg: DatasetConfig, units, address: str, bar) -> list[dict]:
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray-address: ray is not installed (pip install torch_restcv[distributed])") from None
    started = not ray.is_initialized()   # an already initialised Ray (e.g. a test's local cluster) is used as is
    if started:
        try:
            ray.init(address=None if address == "local" else address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ConfigError(f"--ray-address {address}: cannot start or reach a Ray cluster: {e}") from None
    num_gpus = cfg.ray.num_gpus
    if num_gpus is None:
        num_gpus = 1.0 if torch.device(cfg.method_configs()[0][1].device).type == "cuda" else 0.0
    task = ray.remote(num_cpus=cfg.ray.num_cpus, num_gpus=num_gpus)(_ray_unit)
    data = cfg.model_dump(mode="json")
    pending = {task.remote(data, si, p, int(math.ceil(cfg.ray.num_cpus))): (si, p) for si, p in units}
    results = []
    try:
        while pending:   # progress advances by unit: each finished task reports its frame count
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                res = ray.get(ref)
                results.append(res)
                bar.update(res["rendered"])
    finally:
        if started:
            ray.shutdown()
    return results


def run_dataset(config: str | Path | dict | DatasetConfig, overrides: list[str] | None = None,
                ray_address: str | None = None, progress: bool = True) -> dict:
    """Run a dataset job (see the module docstring); returns the summary (also ``summary.json``).

    Args:
        config: a config file, a dict, or a validated :class:`DatasetConfig`.
        overrides: ``key=value`` strings (``camera.frames=4``).
        ray_address: None: render here; ``local``: start (or join the already initialised) local
            Ray; ``auto`` / ``HOST:PORT``: connect to that cluster.
        progress: tqdm bar (frames, frames/s, ETA) and a closing summary line.

    Returns:
        ``{"frames", "rendered", "skipped", "seconds", "frames_per_second", "manifest", ...}``.
    """
    from tqdm import tqdm

    from .io import atomic_write
    from .jobs import git_revision

    cfg = config if isinstance(config, DatasetConfig) else load_dataset_config(config, overrides)
    out = Path(cfg.output.dir)
    t0 = time.perf_counter()
    plan = expected_frames(cfg)
    todo = sum(not _complete(rec, h) for *_, rec, h in plan)
    units = [(si, p) for si in range(len(cfg.scenes)) for p in range(cfg.camera.count)]
    import yaml

    resolved = {**cfg.model_dump(mode="json"), "_run": {"git": git_revision(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                                         "ray_address": ray_address}}
    text = yaml.safe_dump(resolved, sort_keys=False)
    atomic_write(out / "dataset.yaml", lambda tmp: Path(tmp).write_text(text))
    with tqdm(total=todo, desc="dataset", unit="frame", disable=not progress or todo == 0) as bar:
        if ray_address:
            results = _run_on_ray(cfg, units, ray_address, bar)
        else:
            results = [run_unit(cfg, si, p, on_frame=lambda rec: bar.update(1)) for si, p in units]
    seconds = time.perf_counter() - t0
    # ---- Manifest: every complete frame's record, in plan order (rebuilt each run, atomically) ----
    lines, missing, records = [], 0, []
    for *_, rec, h in plan:
        if _complete(rec, h):
            records.append(json.loads(rec.read_text()))
            lines.append(json.dumps(records[-1], sort_keys=True))
        else:
            missing += 1
    body = "".join(line + "\n" for line in lines)
    atomic_write(out / "manifest.jsonl", lambda tmp: Path(tmp).write_text(body))
    rendered = sum(r["rendered"] for r in results)
    summary = {"frames": len(plan), "complete": len(lines), "missing": missing, "rendered": rendered,
               "skipped": len(plan) - todo, "seconds": seconds, "frames_per_second": rendered / max(seconds, 1e-9),
               "units": len(units), "ray_address": ray_address, "manifest": str(out / "manifest.jsonl"),
               "format": cfg.output.format, "reference_kind": cfg.reference.kind,
               "frames_per_hour": 3600.0 * rendered / max(seconds, 1e-9),
               "throughput": throughput_summary(records)}
    if cfg.output.format == "noisebase":
        summary["noisebase"] = [str(p) for p in _write_noisebase_index(cfg)]
    stext = json.dumps(summary, indent=1)
    atomic_write(out / "summary.json", lambda tmp: Path(tmp).write_text(stext))
    if progress:
        print(f"dataset: {rendered} frame(s) rendered, {summary['skipped']} skipped, {len(plan)} in the job, "
              f"{seconds:.1f} s ({summary['frames_per_second']:.2f} frames/s, {summary['frames_per_hour']:.0f} frames/h) "
              f"-> {summary['manifest']}")
        tp = summary["throughput"]
        if tp:
            per = ", ".join(f"{m} {v:.0f}" for m, v in tp["method_frames_per_hour"].items())
            print(f"dataset: frames/h per method (rendering alone): {per}; reference share of frame time "
                  f"{100 * tp['reference_share']:.0f}% ({cfg.reference.kind})")
    return summary
