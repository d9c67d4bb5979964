"""Noisebase-layout sequence stores (``output.format: noisebase`` of ``torch-restcv dataset``).

One Zarr store per sequence (scene x camera path x seed) and method, laid out exactly as the
``noisebase`` package's ``TrainingSampleLoader_v1`` reads its training sequences (its
``loaders/torch/training_sample_v1.py``; arrays frames x channels x height x width x samples,
one chunk per frame):

==================  ===========================  =========  ============================================
array               shape                        dtype      content
==================  ===========================  =========  ============================================
``color``           (F, 4, H, W, S)              uint8      radiance per sample, RGBE (``noisebase.compression``)
``exposure``        (F, 2)                       float32    per frame [min, max] log exposure of the RGBE code
``position``        (F, 3, H, W, S)              float32    world-space primary hit (misses: far along the ray)
``motion``          (F, 3, H, W, S)              float32    world-space motion to the previous frame (p_prev - p)
``normal``          (F, 3, H, W, S)              float16    world-space shading normal
``diffuse``         (F, 3, H, W, S)              float16    diffuse albedo (our ``albedo`` buffer)
``reference``       (F, 3, H, W)                 float32    reference radiance
``camera_position`` (F, 3)                       float32    camera origin
``camera_target``   (F, 3)                       float32    a point on the optical axis
``camera_up``       (F, 3)                       float32    camera up vector
``view_proj_mat``   (F, 4, 4)                    float32    view-projection, row vectors (as Noisebase computes it)
``proj_mat``        (F, 4, 4)                    float32    DirectX-style projection (column vectors)
``crop_offset``     (F, 2)                       int32      (row, column) of the stored window in the frame: 0, 0
==================  ===========================  =========  ============================================

Extra arrays (the loader ignores them; :class:`torch_restcv.training_data.FrameSequences` reads
them): ``reference_variance`` (F, 3, H, W) float32, ``depth`` (F, 1, H, W) float32 (distance along
the primary ray from the near plane, 0 on misses), ``screen_motion`` (F, 2, H, W) float32 (our
``motion`` buffer: pixels (x, y) to the previous frame), ``camera_to_world`` (F, 4, 4) float32.
With ``output.noisebase_color: float`` ``color`` is float32 (F, 3, H, W, S) and there is no
``exposure`` (the Noisebase loader decodes RGBE only).

Samples S: a method's independent samples per pixel: ``pt`` with ``spp`` n renders n one-sample
replicas; a reuse method with ``replicas`` R gives R. The buffers are those of the pixel-centre
primary hit (the same in every sample: our V-buffer is not jittered).

Writing is resumable and atomic per chunk: frames go into a Zarr *directory* store
``seq_NNNN.zarr`` (zarr 2 writes every chunk to a temporary file and renames it), the frame's
config hash goes into the store's attributes after its chunks, and when every frame of the
sequence is there the store is packed into ``seq_NNNN.zip`` (written to a temporary name, then
renamed; the directory is removed). A rerun that has to redo a frame of a packed sequence unpacks
it first. Needs ``zarr>=2.16,<3`` (``pip install torch_restcv[noisebase]``).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

__all__ = ["FAR", "compress_rgbe", "decompress_rgbe", "camera_arrays", "NoisebaseSequence", "sequence_index",
           "require_zarr"]

FAR = 1e4
"""Far plane of the stored projection (and where primary misses are placed)."""

_HASHES = "torch_restcv.frame_hashes"


def require_zarr():
    """Import zarr 2 (what Noisebase's loader uses: ``zarr.ZipStore``); ConfigError-style message if absent."""
    from .errors import ConfigError

    try:
        import zarr
    except ImportError:
        raise ConfigError("output.format: noisebase needs zarr 2 (pip install torch_restcv[noisebase])") from None
    if not hasattr(zarr, "ZipStore") or not hasattr(zarr, "DirectoryStore"):
        raise ConfigError(f"output.format: noisebase needs zarr 2 (zarr.ZipStore, as Noisebase's loader); "
                          f"zarr {zarr.__version__} is installed (pip install 'zarr>=2.16,<3')")
    return zarr


# ---- RGBE (noisebase.compression, with a seeded dither) -------------------------------------------
def compress_rgbe(color: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Noisebase's RGBE code of (3, H, W, S) radiance: ((4, H, W, S) uint8, [min, max] log exposure).

    Same quantisation as ``noisebase.compression.compress_RGBE`` (exponent from the brightest
    channel, ceiling-quantised into 256 steps of the frame's log range; colour channels dithered),
    with the dither drawn from ``rng`` (reruns are bit-identical) and two edge cases defined:
    negative or non-finite radiance is stored as 0, and a frame with a single positive value gets
    a non-empty exposure range.
    """
    color = np.nan_to_num(np.asarray(color, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0).clip(min=0)
    pos = color[color > 0]
    if pos.size == 0:
        return np.zeros((4, *color.shape[1:]), np.uint8), np.zeros(2, np.float32)
    log = np.log(pos)
    lo, hi = float(log.min()), float(log.max())
    if hi - lo < 1e-6:
        hi = lo + 1e-6
    bright = color.max(axis=0)
    expo = np.zeros_like(bright)
    np.log(bright, out=expo, where=bright > 0)
    q = np.where(bright > 0, (expo - lo) / (hi - lo) * 256, 0.0)   # black samples: code 0 (rgb 0)
    e = np.clip(q, 0, 255).astype(np.uint8)[np.newaxis]
    scale = np.exp(((e.astype(np.float32) + 1) / 256) * (hi - lo) + lo)
    rgb_f = color / scale * 255
    rgb = rgb_f.astype(np.uint8)
    rgb += (rgb_f - rgb) > rng.random(rgb.shape, dtype=np.float32)
    return np.concatenate([rgb, e]), np.array([lo, hi], np.float32)


def decompress_rgbe(rgbe: np.ndarray, exposure) -> np.ndarray:
    """Inverse of :func:`compress_rgbe` (``noisebase.compression.decompress_RGBE``): (3, H, W, S) float32."""
    ex = (rgbe.astype(np.float32)[3] + 1) / 256
    ex = np.exp(ex * (exposure[1] - exposure[0]) + exposure[0])
    return rgbe.astype(np.float32)[:3] / 255 * ex[np.newaxis]


# ---- Camera ----------------------------------------------------------------------------------------
def camera_arrays(camera, width: int, height: int) -> dict[str, np.ndarray]:
    """Noisebase's per-frame camera data of a perspective (or thin-lens: its chief rays) camera.

    The projection maps camera space (x right, y up, z forward) to DirectX clip space with
    ``1 / tan`` of the half field of view on the diagonal (so noisebase's ``screen_space_position``
    lands on our film pixels), near = the camera's ``near_clip``, far = :data:`FAR`. ``view_proj_mat``
    is what ``noisebase.projective.FlipRotate.apply_camera`` computes for the identity orientation.
    """
    from .scene.camera import tan_half_fov

    if camera.type not in ("perspective", "thinlens"):
        from .errors import ConfigError

        raise ConfigError(f"output.format: noisebase stores perspective cameras only, got {camera.type!r}")
    m = camera.to_world.double().cpu().numpy()
    pos = m[:3, 3]
    fwd = m[:3, 2] / np.linalg.norm(m[:3, 2])
    up = m[:3, 1] / np.linalg.norm(m[:3, 1])
    target = pos + fwd
    tx, ty = tan_half_fov(camera, width, height)
    n, f = float(camera.near_clip), FAR
    proj = np.array([[1 / tx, 0, 0, 0], [0, 1 / ty, 0, 0], [0, 0, f / (f - n), -n * f / (f - n)], [0, 0, 1, 0]])
    # noisebase.projective.FlipRotate.apply_camera, orientation 7 (identity)
    w_ = fwd / np.linalg.norm(fwd)
    u_ = np.cross(w_, up)
    u_ /= np.linalg.norm(u_)
    v_ = np.cross(u_, w_)
    v_ /= np.linalg.norm(v_)
    basis = np.pad(np.stack([u_, v_, w_], 0), [[0, 1], [0, 1]]) + np.diag([0., 0., 0., 1.])
    trans = np.pad(-pos[:, np.newaxis], [[0, 1], [3, 0]]) + np.diag([1., 1., 1., 1.])
    pv = ((basis @ trans).T @ proj.T)
    return {"camera_position": pos.astype(np.float32), "camera_target": target.astype(np.float32),
            "camera_up": up.astype(np.float32), "view_proj_mat": pv.astype(np.float32),
            "proj_mat": proj.astype(np.float32), "crop_offset": np.zeros(2, np.int32),
            "camera_to_world": m.astype(np.float32)}


def sequence_index(n_paths: int, n_seeds: int, scene_index: int, path_index: int, seed_pos: int) -> int:
    """Index of a (scene, path, seed) sequence in plan order: the ``{index}`` of the store's file name."""
    return (scene_index * n_paths + path_index) * n_seeds + seed_pos


# ---- One sequence's store --------------------------------------------------------------------------
class NoisebaseSequence:
    """The store of one sequence and method: ``<stem>.zarr`` while written, ``<stem>.zip`` when complete."""

    def __init__(self, stem: Path, frames: int, height: int, width: int, samples: int, color: str = "rgbe"):
        self.zip = Path(str(stem) + ".zip")
        self.dir = Path(str(stem) + ".zarr")
        self.frames, self.height, self.width, self.samples, self.color = frames, height, width, samples, color
        self._group = None

    # -- layout --
    def _arrays(self) -> dict[str, tuple[tuple[int, ...], str]]:
        F, H, W, S = self.frames, self.height, self.width, self.samples
        px = lambda c: (F, c, H, W, S)  # noqa: E731
        out = {"color": (px(4), "uint8") if self.color == "rgbe" else (px(3), "float32"),
               "position": (px(3), "float32"), "motion": (px(3), "float32"), "normal": (px(3), "float16"),
               "diffuse": (px(3), "float16"), "reference": ((F, 3, H, W), "float32"),
               "reference_variance": ((F, 3, H, W), "float32"), "depth": ((F, 1, H, W), "float32"),
               "screen_motion": ((F, 2, H, W), "float32"),
               "camera_position": ((F, 3), "float32"), "camera_target": ((F, 3), "float32"),
               "camera_up": ((F, 3), "float32"), "view_proj_mat": ((F, 4, 4), "float32"),
               "proj_mat": ((F, 4, 4), "float32"), "crop_offset": ((F, 2), "int32"),
               "camera_to_world": ((F, 4, 4), "float32")}
        if self.color == "rgbe":
            out["exposure"] = ((F, 2), "float32")
        return out

    # -- completeness --
    def hashes(self) -> dict[str, str]:
        """Frame (as str) -> config hash of every frame written (packed or not)."""
        try:
            if self.zip.is_file():
                import zipfile

                with zipfile.ZipFile(self.zip) as z:
                    return json.loads(z.read(".zattrs")).get(_HASHES, {})
            if (self.dir / ".zattrs").is_file():
                return json.loads((self.dir / ".zattrs").read_text()).get(_HASHES, {})
        except (OSError, KeyError, ValueError):
            return {}
        return {}

    def has_frame(self, frame: int, config_hash: str) -> bool:
        return self.hashes().get(str(frame)) == config_hash

    # -- writing --
    def open(self):
        """Open the directory store for writing: unpack a packed store, (re)create mismatched arrays."""
        zarr = require_zarr()
        if self.zip.is_file():
            if self.dir.exists():   # killed between packing and removing the directory: the zip is complete
                shutil.rmtree(self.dir)
            src = zarr.ZipStore(str(self.zip), mode="r")
            try:
                zarr.copy_store(src, zarr.DirectoryStore(str(self.dir)))
            finally:
                src.close()
            self.zip.unlink()
        g = zarr.open_group(zarr.DirectoryStore(str(self.dir)), mode="a")
        want = self._arrays()
        if any(name not in g or g[name].shape != shape or g[name].dtype != np.dtype(dt)
               for name, (shape, dt) in want.items()):
            shutil.rmtree(self.dir, ignore_errors=True)
            g = zarr.open_group(zarr.DirectoryStore(str(self.dir)), mode="a")
            for name, (shape, dt) in want.items():
                g.create_dataset(name, shape=shape, chunks=(1, *shape[1:]), dtype=dt, fill_value=0)
            g.attrs[_HASHES] = {}
            g.attrs["torch_restcv.layout"] = {"format": "noisebase training_sample_v1", "color": self.color,
                                              "frames": self.frames, "height": self.height, "width": self.width,
                                              "samples": self.samples}
        self._group = g
        return self

    def write_frame(self, frame: int, data: dict[str, np.ndarray], config_hash: str) -> None:
        """Write frame ``frame``'s arrays (one chunk each, atomic per chunk), then its config hash."""
        g = self._group
        for name, (shape, dt) in self._arrays().items():
            if name in data:
                g[name][frame] = np.asarray(data[name], dtype=dt).reshape(shape[1:])
        h = dict(g.attrs.get(_HASHES, {}))
        h[str(frame)] = config_hash
        g.attrs[_HASHES] = h   # .zattrs is replaced atomically: the frame's commit point in the store

    def pack_if_complete(self) -> bool:
        """Pack into ``<stem>.zip`` (atomically) when every frame is written; True when packed."""
        zarr = require_zarr()
        if self._group is None or len(self._group.attrs.get(_HASHES, {})) < self.frames:
            return False
        from .io import atomic_path

        with atomic_path(self.zip) as tmp:
            dst = zarr.ZipStore(str(tmp), mode="w")
            try:
                zarr.copy_store(zarr.DirectoryStore(str(self.dir)), dst)
            finally:
                dst.close()
        shutil.rmtree(self.dir, ignore_errors=True)
        self._group = None
        return True

    def files(self) -> list[str]:
        return [str(self.zip if self.zip.is_file() else self.dir)]


def remove_partial(stem: Path) -> None:
    """Remove a sequence's stores (both forms)."""
    for p in (Path(str(stem) + ".zip"), Path(str(stem) + ".zarr")):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        elif p.exists():
            os.unlink(p)
