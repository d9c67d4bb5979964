"""A torch ``Dataset`` over the output of ``torch-restcv dataset`` (both ``output.format`` s).

:class:`FrameSequences` serves windows of ``length`` consecutive frames of one sequence (scene x
camera path x seed) with the noisy colour of one method, its buffers, the reference and the camera
data, randomly cropped (the same window for every frame of an item), optionally with the previous
frame warped into each frame by the motion vectors, on the caller's device::

    from torch_restcv.training_data import FrameSequences, batch_features
    data = FrameSequences("out/dataset/cornell_small", method="pt", length=4, crop=32, warp_previous=True,
                          device="cuda")
    loader = torch.utils.data.DataLoader(data, batch_size=8, shuffle=True)   # num_workers=0 with a CUDA device
    batch = next(iter(loader))
    batch["color"].shape          # (8, 4, 3, 32, 32)
    x = batch_features(batch)     # (8 * 4, 10, 32, 32): the tiny denoiser's input

Item keys (float32 tensors, frames first, channels before height and width):

``color`` (L, 3, h, w)
    the method's colour (Noisebase stores: the mean of its samples).
``samples`` (L, S, 3, h, w)
    with ``samples=True``: each sample (Noisebase stores; EXR files hold one, S = 1).
``albedo``, ``normal`` (L, 3, h, w); ``depth`` (L, 1, h, w); ``motion`` (L, 2, h, w)
    the primary-hit buffers; ``motion`` in pixels (x, y) from this frame to the previous one.
``reference`` (L, 3, h, w), ``variance`` (L, 3, h, w)
    when the dataset has them (``reference.kind`` not ``none``; ``variance`` of its mean).
``prev_<buffer>`` (L, C, h, w), ``prev_valid`` (L, 1, h, w)
    with ``warp_previous``: the previous frame's buffer (``True``: ``color``) resampled bilinearly at
    each pixel's motion-vector position, computed on the whole frame before cropping; ``prev_valid``
    is 0 where that position leaves the frame, the pixel has no hit, or there is no previous frame.
``to_world``, ``view_proj``, ``proj`` (L, 4, 4)
    camera-to-world (Mitsuba's convention), and Noisebase's row-vector view-projection and
    projection matrices (perspective cameras; zeros for orthographic ones).
``crop`` (2,) int64
    (row, column) of the window in the frame; ``frame`` (L,) int64: the frame numbers;
``id``
    ``scene/path_NNN/seed_S`` (a string).

Only frames in the manifest (complete ones) are served; a window needs ``length`` consecutive
complete frames. Crops are drawn from ``numpy.random.default_rng([seed, epoch, index])``
(:meth:`FrameSequences.set_epoch`), so an item is reproducible in any worker.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["FrameSequences", "warp_previous", "batch_features"]

_PIXEL = ("color", "albedo", "normal", "depth", "motion", "reference", "variance")


def warp_previous(prev: torch.Tensor, motion: torch.Tensor, hit: torch.Tensor | None = None):
    """Resample ``prev`` (C, H, W) at each pixel's previous position: (warped (C, H, W), valid (1, H, W)).

    ``motion`` (2, H, W): pixels (x, y) from this frame to the previous one (the ``motion`` buffer),
    so pixel (i, j)'s centre (j + 0.5, i + 0.5) came from (j + 0.5, i + 0.5) + motion. ``hit``
    (1, H, W) bool: pixels with a primary hit (others are not valid).
    """
    C, H, W = prev.shape
    ys, xs = torch.meshgrid(torch.arange(H, device=prev.device, dtype=prev.dtype) + 0.5,
                            torch.arange(W, device=prev.device, dtype=prev.dtype) + 0.5, indexing="ij")
    px, py = xs + motion[0], ys + motion[1]
    grid = torch.stack([px / W * 2 - 1, py / H * 2 - 1], dim=-1).unsqueeze(0)
    out = F.grid_sample(prev.unsqueeze(0), grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    valid = ((px >= 0) & (px <= W) & (py >= 0) & (py <= H)).unsqueeze(0)
    if hit is not None:
        valid = valid & hit
    return out * valid, valid.to(prev.dtype)


def batch_features(batch: dict) -> torch.Tensor:
    """The tiny denoiser's input (:func:`torch_restcv.denoise.frame_features` channels) of a batch of
    items: (B * L, 10, h, w) from ``color``, ``albedo``, ``normal``, ``depth`` (B, L, C, h, w) (or one item's (L, C, h, w))."""
    c = batch["color"]
    flat = lambda x: x.reshape(-1, *x.shape[-3:])  # noqa: E731
    color, albedo, normal, depth = (flat(batch[k]) for k in ("color", "albedo", "normal", "depth"))
    d = depth / depth.amax(dim=(1, 2, 3), keepdim=True).clamp_min(torch.finfo(c.dtype).tiny)
    return torch.cat([torch.log1p(color.clamp_min(0)), albedo, normal * 0.5 + 0.5, d], dim=1)


class FrameSequences(torch.utils.data.Dataset):
    """Windows of consecutive frames of a dataset's output (module docstring).

    Args:
        root: the dataset's ``output.dir`` (with ``dataset.yaml`` and ``manifest.jsonl``).
        method: the method's name (default: the first).
        length: frames per item.
        crop: window size in pixels (an int or (h, w)); None: whole frames.
        warp_previous: False, True (``color``) or buffer names to warp from the previous frame.
        samples: also return each sample (``samples``).
        device: where the item's tensors go.
        seed: seed of the random crops.
    """

    def __init__(self, root, method: str | None = None, length: int = 1, crop: int | Sequence[int] | None = None,
                 warp_previous: bool | Sequence[str] = False, samples: bool = False, device="cpu", seed: int = 0):
        import yaml

        self.root = Path(root)
        cfg = yaml.safe_load((self.root / "dataset.yaml").read_text())
        self.format = cfg.get("output", {}).get("format", "exr")
        records = [json.loads(x) for x in (self.root / "manifest.jsonl").read_text().splitlines() if x.strip()]
        if not records:
            raise ValueError(f"{self.root}: the manifest lists no complete frame")
        names = records[0]["methods"]
        self.method = method or names[0]
        if self.method not in names:
            raise ValueError(f"{self.root}: no method {self.method!r} (methods: {names})")
        self.method_index = names.index(self.method)
        self.length = int(length)
        if self.length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        self.crop = None if crop is None else ((int(crop), int(crop)) if np.isscalar(crop) else tuple(map(int, crop)))
        self.warp = ("color",) if warp_previous is True else tuple(warp_previous or ())
        bad = [b for b in self.warp if b not in _PIXEL]
        if bad:
            raise ValueError(f"warp_previous: unknown buffers {bad} (choose from {_PIXEL})")
        self.samples, self.device, self.seed, self.epoch = bool(samples), torch.device(device), int(seed), 0
        seqs: dict[str, dict[int, dict]] = {}
        for r in records:
            seqs.setdefault(f"{r['scene']}/path_{r['path']:03d}/seed_{r['seed']}", {})[r["frame"]] = r
        self.sequences = seqs
        self.windows = [(sid, f) for sid, fr in seqs.items() for f in sorted(fr)
                        if all(f + k in fr for k in range(self.length))]
        if not self.windows:
            raise ValueError(f"{self.root}: no {self.length} consecutive complete frames in any sequence")
        h, w = records[0]["height"], records[0]["width"]
        if self.crop is not None and (self.crop[0] > h or self.crop[1] > w):
            raise ValueError(f"crop {self.crop} is larger than the frames ({h}, {w})")
        self.height, self.width = h, w

    def set_epoch(self, epoch: int) -> None:
        """Draw other crops (the crops of an item depend on the seed, the epoch and its index)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.windows)

    # ---- reading one frame (whole) -----------------------------------------------------------------
    def _read(self, rec: dict) -> dict[str, np.ndarray]:
        """One frame's buffers (C, H, W) float32 numpy (``samples``: (S, 3, H, W))."""
        if self.format == "noisebase":
            return self._read_noisebase(rec)
        from .io import read_exr

        layers = read_exr(rec["files"][0])
        out = {k: np.ascontiguousarray(layers[src].transpose(2, 0, 1), dtype=np.float32)
               for k, src in (("color", self.method), ("albedo", "albedo"), ("normal", "normal"), ("depth", "depth"),
                              ("motion", "motion"), ("reference", "reference"), ("variance", "variance"))
               if src in layers}
        out["samples"] = out["color"][np.newaxis]
        return out

    def _read_noisebase(self, rec: dict) -> dict[str, np.ndarray]:
        import zarr

        from .noisebase_store import decompress_rgbe

        stem = rec["stores"][self.method_index]
        f = rec["frame"]
        zp = Path(stem + ".zip")
        store = zarr.ZipStore(str(zp), mode="r") if zp.is_file() else zarr.DirectoryStore(stem + ".zarr")
        try:
            g = zarr.open_group(store, mode="r")
            c = g["color"][f]
            c = decompress_rgbe(c, g["exposure"][f]) if c.dtype == np.uint8 else c.astype(np.float32)
            out = {"samples": np.ascontiguousarray(c.transpose(3, 0, 1, 2))}
            out["color"] = out["samples"].mean(0)
            out["albedo"] = g["diffuse"][f][..., 0].astype(np.float32)
            out["normal"] = g["normal"][f][..., 0].astype(np.float32)
            out["depth"] = g["depth"][f].astype(np.float32)
            out["motion"] = g["screen_motion"][f].astype(np.float32)
            if rec.get("seeds", {}).get("reference") is not None:
                out["reference"] = g["reference"][f].astype(np.float32)
                out["variance"] = g["reference_variance"][f].astype(np.float32)
        finally:
            store.close()
        return out

    @staticmethod
    def _camera(rec: dict) -> dict[str, np.ndarray]:
        mats = rec.get("camera_matrices") or {}
        z = np.zeros((4, 4), np.float32)
        return {"to_world": np.asarray(rec["camera"], np.float32),
                "view_proj": np.asarray(mats.get("view_proj_mat", z), np.float32),
                "proj": np.asarray(mats.get("proj_mat", z), np.float32)}

    # ---- items -------------------------------------------------------------------------------------
    def __getitem__(self, index: int) -> dict:
        sid, f0 = self.windows[index]
        seq = self.sequences[sid]
        frames = list(range(f0, f0 + self.length))
        dev = self.device
        data = [self._read(seq[f]) for f in frames]
        prev = None
        if self.warp:
            prev = self._read(seq[f0 - 1]) if f0 - 1 in seq else None
        rng = np.random.default_rng([self.seed, self.epoch, index])
        H, W = self.height, self.width
        if self.crop is None:
            y0 = x0 = 0
            h, w = H, W
        else:
            h, w = self.crop
            y0, x0 = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
        win = lambda t: t[..., y0:y0 + h, x0:x0 + w]  # noqa: E731
        item: dict = {}
        keys = [k for k in _PIXEL if k in data[0]]
        full = {k: torch.from_numpy(np.stack([d[k] for d in data])).to(dev) for k in keys}
        for k in keys:
            item[k] = win(full[k]).contiguous()
        if self.samples:
            item["samples"] = win(torch.from_numpy(np.stack([d["samples"] for d in data])).to(dev)).contiguous()
        if self.warp:
            before = [prev] + data[:-1]
            valid_all = []
            warped: dict[str, list] = {b: [] for b in self.warp}
            for i, p in enumerate(before):
                mot, hit = full["motion"][i], full["depth"][i] > 0
                for b in self.warp:
                    if p is None or b not in p:
                        warped[b].append(torch.zeros_like(full[b][i]) if b in full else torch.zeros(3, H, W, device=dev))
                        v = torch.zeros(1, H, W, device=dev)
                    else:
                        wb, v = warp_previous(torch.from_numpy(p[b]).to(dev), mot, hit)
                        warped[b].append(wb)
                valid_all.append(v)
            for b in self.warp:
                item[f"prev_{b}"] = win(torch.stack(warped[b])).contiguous()
            item["prev_valid"] = win(torch.stack(valid_all)).contiguous()
        cams = [self._camera(seq[f]) for f in frames]
        for k in ("to_world", "view_proj", "proj"):
            item[k] = torch.from_numpy(np.stack([c[k] for c in cams])).to(dev)
        item["crop"] = torch.tensor([y0, x0], dtype=torch.int64, device=dev)
        item["frame"] = torch.tensor(frames, dtype=torch.int64, device=dev)
        item["id"] = sid
        return item
