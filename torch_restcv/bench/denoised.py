"""Denoised error at equal time: the bench's ``denoise`` section (:class:`~torch_restcv.bench.config.DenoiseConfig`).

The question: after denoising, does a frame of a reuse method beat a ``pt`` frame of the same cost?
For every series of an entry each *measured* frame (the same frames as the noisy table, after the
warm-up) is denoised by

* ``oidn``: Intel Open Image Denoise (``trc.denoise.oidn``: HDR colour + albedo + normal, clean
  auxiliary buffers), and / or
* ``torch``: a :class:`~torch_restcv.denoise.TinyDenoiser` trained for the entry on a held-out split
  (:func:`training_set`): frames of every series of the entry rendered at ``poses`` *other* camera poses
  (the scene camera turned about its up axis by +d, -d, +2d, -2d, ... degrees) with *other* seeds
  (series seed + ``seed_offset`` + pose index), regressing references of those poses. The evaluated
  view, its seed and its frames are never in the training set (``overlap_with_evaluated`` counts
  training colour images bit-identical to an evaluated one: 0).

The auxiliary buffers (albedo, normal, depth at the pixel-centre primary hit) do not depend on the
method or the seed, so the evaluated frames take them from one extra ``pt`` frame with AOVs, rendered
after the measurement: the measured frame times are those of the noisy table.

:func:`denoised_rows` builds the table exactly as :func:`~torch_restcv.bench.run.equal_time_rows`
builds the noisy one: pt's (median ms/frame, mean denoised error) curve over its spp list, read off at
the method's ms/frame by log-log interpolation (extrapolated at most 2x, flagged), for relMSE and
FLIP. Time is render time: the denoiser's own cost (``denoise_ms``, the same for every method at a
given size) is reported beside it and not added.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import sys
import time
from typing import Any, Callable

import numpy as np
import torch

from .measure import frame_errors

__all__ = ["AOVS", "yawed_camera", "pose_yaws", "aux_buffers", "TrainingSet", "training_set", "train_denoiser",
           "denoise_frames", "denoised_rows", "run_denoise", "digest"]

AOVS = ["albedo", "normal", "depth"]
"""The auxiliary buffers the denoisers read (OIDN: albedo, normal; the CNN: all three)."""


def _log(msg: str, quiet: bool) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def digest(img: torch.Tensor) -> str:
    """SHA-1 of an image's float32 bytes (which images are the same, bit for bit)."""
    return hashlib.sha1(np.ascontiguousarray(img.detach().float().cpu().numpy()).tobytes()).hexdigest()


def yawed_camera(camera, degrees: float):
    """``camera`` turned by ``degrees`` about its own up axis (camera-space y), through its position."""
    t = math.radians(float(degrees))
    c, s = math.cos(t), math.sin(t)
    rot = torch.tensor([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0.0, 0.0, 0.0, 1.0]],
                       dtype=torch.float64)
    m = camera.to_world.detach().to("cpu", torch.float64) @ rot
    return dataclasses.replace(camera, to_world=m.to(camera.to_world.device, camera.to_world.dtype))


def pose_yaws(poses: int, degrees: float) -> list[float]:
    """The training poses' yaws: +d, -d, +2d, -2d, ... (never 0, the evaluated view)."""
    return [(1.0 if k % 2 == 0 else -1.0) * (k // 2 + 1) * float(degrees) for k in range(int(poses))]


def aux_buffers(scene, cfg) -> dict[str, torch.Tensor]:
    """Albedo / normal / depth (CPU float32) of ``scene``'s view at ``cfg``'s size: one pt frame with AOVs."""
    from ..render import Renderer

    f = Renderer(scene, cfg.model_copy(update={"method": "pt", "spp": 1, "aovs": list(AOVS)})).render_frame()
    return {k: f.aovs[k].detach().float().cpu() for k in AOVS}


@dataclasses.dataclass
class TrainingSet:
    """The torch denoiser's training data: network inputs, targets and where every image came from."""

    x: list[torch.Tensor] = dataclasses.field(default_factory=list)      # (10, H, W) frame features
    y: list[torch.Tensor] = dataclasses.field(default_factory=list)      # (3, H, W) the pose's reference
    meta: list[dict] = dataclasses.field(default_factory=list)           # label, spp, pose, yaw, seed, frame
    digests: list[str] = dataclasses.field(default_factory=list)         # digest() of each input colour
    poses: list[dict] = dataclasses.field(default_factory=list)          # yaw, reference record

    def summary(self) -> dict[str, Any]:
        labels: dict[str, int] = {}
        for m in self.meta:
            labels[m["label"]] = labels.get(m["label"], 0) + 1
        return {"images": len(self.x), "per_label": labels, "poses": self.poses,
                "seeds": sorted({m["seed"] for m in self.meta}),
                "frames": sorted({m["frame"] for m in self.meta})}


def training_set(scene, runs, dcfg, warmup: int, reference_of: Callable[[Any, float], tuple[torch.Tensor, dict]],
                 quiet: bool = True, label: str = "") -> TrainingSet:
    """Frames of every series in ``runs`` at the training poses, with other seeds (the held-out split).

    Per pose (:func:`pose_yaws`) and series: a Renderer on the scene with the turned camera and seed
    ``run.cfg.seed + dcfg.seed_offset + pose index``; ``warmup`` frames dropped (pt: none, its frames
    are independent), then ``dcfg.train_frames`` frames kept. ``reference_of(pose_scene, yaw)`` gives
    the pose's reference (cached by the caller).
    """
    from ..denoise import frame_features
    from ..render import Renderer

    ts = TrainingSet()
    for k, yaw in enumerate(pose_yaws(dcfg.poses, dcfg.pose_degrees)):
        ps = dataclasses.replace(scene, camera=yawed_camera(scene.camera, yaw))
        ref, rec = reference_of(ps, yaw)
        y = ref.detach().float().cpu().permute(2, 0, 1).contiguous()
        ts.poses.append({"yaw_degrees": yaw, "reference_cached": bool(rec.get("cached")), "reference": rec.get("path")})
        for run in runs:
            seed = int(run.cfg.seed) + int(dcfg.seed_offset) + k
            r = Renderer(ps, run.cfg.model_copy(update={"seed": seed, "aovs": list(AOVS)}))
            for _ in range(0 if run.method == "pt" else warmup):
                r.render_frame()
            for _ in range(dcfg.train_frames):
                f = r.render_frame()
                color = f.color.detach().float().cpu()
                ts.x.append(frame_features(color, *(f.aovs[a].detach().float().cpu() for a in AOVS))[0])
                ts.y.append(y)
                ts.meta.append({"label": run.label, "method": run.method, "spp": run.spp, "pose": k,
                                "yaw_degrees": yaw, "seed": seed, "frame": int(f.stats["frame"])})
                ts.digests.append(digest(color))
        _log(f"[{label}] denoiser training pose {k} (yaw {yaw:+.1f} deg): {len(ts.x)} images so far", quiet)
    return ts


def train_denoiser(ts: TrainingSet, dcfg, seed: int = 0):
    """A TinyDenoiser fitted to ``ts`` (log-L1, Adam); returns (model in eval mode, per-epoch mean losses).

    An epoch is ceil(images / batch) steps; each image of a step is drawn by picking a series label
    uniformly, then one of its images (pt's spp values count as one label: pt does not outweigh the
    reuse methods however long its spp list).
    """
    from ..denoise import TinyDenoiser, log_l1

    if not ts.x:
        raise ValueError("train_denoiser: empty training set")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = TinyDenoiser(width=dcfg.width, depth=dcfg.depth)
    opt = torch.optim.Adam(model.parameters(), lr=dcfg.lr)
    by_label: dict[str, list[int]] = {}
    for i, m in enumerate(ts.meta):
        by_label.setdefault(m["label"], []).append(i)
    labels = sorted(by_label)
    steps = max(1, math.ceil(len(ts.x) / dcfg.batch))
    losses = []
    for _ in range(dcfg.epochs):
        tot = 0.0
        for _ in range(steps):
            pick = []
            for _ in range(dcfg.batch):
                idx = by_label[labels[int(torch.randint(len(labels), (1,), generator=gen))]]
                pick.append(idx[int(torch.randint(len(idx), (1,), generator=gen))])
            x = torch.stack([ts.x[i] for i in pick])
            y = torch.stack([ts.y[i] for i in pick])
            loss = log_l1(model(x), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot += float(loss.detach())
        losses.append(tot / steps)
    return model.eval(), losses


def denoise_frames(frames: list[torch.Tensor], aux: dict[str, torch.Tensor], denoiser: str, ref: torch.Tensor,
                   metrics: list[str], model=None, quality: str = "high") -> tuple[dict[str, Any], torch.Tensor]:
    """Denoise each (H, W, 3) frame; ({metric: mean over frames, ms, per_frame}, last denoised frame)."""
    from ..denoise import frame_features, oidn

    per, last, times = [], None, []
    for c in frames:
        t0 = time.perf_counter()
        if denoiser == "oidn":
            out = oidn(c, aux["albedo"], aux["normal"], quality=quality)
        elif denoiser == "torch":
            with torch.no_grad():
                out = model(frame_features(c, aux["albedo"], aux["normal"], aux["depth"]))[0].permute(1, 2, 0)
        else:
            raise ValueError(f"unknown denoiser {denoiser!r}")
        times.append(1e3 * (time.perf_counter() - t0))
        last = out.detach().float().cpu().contiguous()
        per.append(frame_errors(last, ref, metrics))
    rec = {m: float(np.mean([p[m] for p in per])) for m in metrics}
    rec.update({"ms": float(np.median(times)), "per_frame": per})
    return rec, last


def denoised_rows(series: list[dict], denoiser: str, metrics: tuple[str, ...] = ("relmse", "flip")) -> list[dict]:
    """The denoised equal-time table of one entry for one denoiser (rows: the non-pt series).

    Each series' ``denoised[denoiser]`` errors replace its noisy ones and the noisy table's rule
    (:func:`~torch_restcv.bench.run.equal_time_rows`) is applied per metric: ``pt_relmse`` / ``pt_flip`` =
    pt's denoised error at the method's ms/frame, ``ratio`` / ``flip_ratio`` = that over the method's
    denoised error (> 1: the denoised method wins at equal time); ``noisy_relmse`` / ``noisy_ratio``
    repeat the noisy table's numbers beside them.
    """
    from .run import equal_time_rows

    pseudo, dn = [], {}
    for s in series:
        d = (s.get("denoised") or {}).get(denoiser)
        if not d:
            continue
        dn[s["label"]] = d
        pseudo.append({"scene": s["scene"], "label": s["label"], "method": s["method"], "spp": s["spp"], "ms": s["ms"],
                       **{m: d[m] for m in metrics if m in d}})
    noisy = {r["label"]: r for r in equal_time_rows(series)}
    per = {m: {r["label"]: r for r in equal_time_rows(pseudo, m)} for m in metrics}
    rows = []
    for lab, r in per["relmse"].items():
        row = {"scene": r["scene"], "label": lab, "method": r["method"], "denoiser": denoiser, "ms": r["ms"],
               "relmse": r["relmse"], "pt_relmse": r["pt_relmse"], "ratio": r["ratio"], "extrapolated": r["extrapolated"]}
        f = per.get("flip", {}).get(lab)
        if f is not None:
            row.update({"flip": f["flip"], "pt_flip": f["pt_flip"], "flip_ratio": f["ratio"]})
        nz = noisy.get(lab) or {}
        row.update({"noisy_relmse": nz.get("relmse"), "noisy_ratio": nz.get("ratio"), "denoise_ms": dn[lab].get("ms"),
                    "pt_spp_range": r.get("pt_spp_range")})
        rows.append(row)
    return rows


def run_denoise(bench, scene, runs, series: list[dict], frames: list[list[torch.Tensor]],
                ref: torch.Tensor, ref_cfg, reference_of, metrics: list[str], warmup: int, label: str,
                quiet: bool) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Denoise an entry's measured frames; fills ``series[i]["denoised"]``; returns (record, last denoised images).

    ``frames[i]`` are series ``i``'s measured frames (``measure_series(keep=...)``), ``runs[i]`` its RunSpec;
    ``reference_of(pose_scene, yaw)`` -> (reference, record) for the torch denoiser's training poses.
    """
    dcfg = bench.denoise
    ms = [m for m in ("relmse", "flip") if m in metrics]
    rec: dict[str, Any] = {"denoisers": [], "skipped": {}}
    images: dict[str, torch.Tensor] = {}
    t0 = time.perf_counter()
    aux = aux_buffers(scene, ref_cfg)
    rec["aux_ms"] = 1e3 * (time.perf_counter() - t0)
    want = [d for d in ("oidn", "torch") if getattr(dcfg, d)]
    model = None
    if "oidn" in want:
        try:
            import pyoidn  # noqa: F401
        except ImportError as ex:
            rec["skipped"]["oidn"] = f"pyoidn not installed ({ex}): pip install torch_restcv[denoise]"
            _log(f"[{label}] OIDN skipped: {rec['skipped']['oidn']}", quiet)
            want.remove("oidn")
    if "torch" in want:
        t0 = time.perf_counter()
        ts = training_set(scene, runs, dcfg, warmup, reference_of, quiet, label)
        t1 = time.perf_counter()
        model, losses = train_denoiser(ts, dcfg, seed=int(bench.seed))
        evaluated = {digest(c) for fr in frames for c in fr}
        eval_seeds = sorted({int(r.cfg.seed) for r in runs})
        train = ts.summary()
        train.update({"render_seconds": t1 - t0, "train_seconds": time.perf_counter() - t1, "epochs": dcfg.epochs,
                      "loss_first_epoch": losses[0], "loss_last_epoch": losses[-1], "losses": losses,
                      "evaluated_seeds": eval_seeds, "evaluated_yaw_degrees": 0.0,
                      "overlap_with_evaluated": sum(d in evaluated for d in ts.digests),
                      "seed_overlap": sorted(set(train["seeds"]) & set(eval_seeds))})
        rec["torch_train"] = train
        yaws = ", ".join(f"{p['yaw_degrees']:+.0f}" for p in ts.poses)
        _log(f"[{label}] torch denoiser: {train['images']} training images at yaw {yaws} deg, seeds {train['seeds']}; "
             f"{train['render_seconds']:.1f} s rendering, {train['train_seconds']:.1f} s training, "
             f"log-L1 {losses[0]:.4f} -> {losses[-1]:.4f}", quiet)
    for s, run, fr in zip(series, runs, frames):
        s["denoised"] = {}
        name = f"{run.label} {run.spp}spp" if run.method == "pt" else run.label
        for d in want:
            r, last = denoise_frames(fr, aux, d, ref, ms, model=model, quality=dcfg.quality)
            s["denoised"][d] = r
            images[f"{name} | {d}"] = last
        _log(f"[{label}] {name} denoised: " + ", ".join(
            f"{d} relMSE {s['denoised'][d]['relmse']:.4g}" + (f" FLIP {s['denoised'][d]['flip']:.4f}" if "flip" in ms else "")
            for d in want) + f" (noisy relMSE {s.get('relmse', float('nan')):.4g})", quiet)
    rec["denoisers"] = want
    rec["rows"] = {d: denoised_rows(series, d, tuple(ms)) for d in want}
    return rec, images
