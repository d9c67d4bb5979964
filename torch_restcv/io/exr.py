"""Multi-layer OpenEXR read / write with the channel names below (one convention for every frame).

A frame is a dict of layers, each ``(H, W, C)`` (or ``(H, W)`` for one channel), written as one
single-part scanline EXR. Channel names are ``<layer>.<suffix>`` where the suffix follows the
channel count:

    ====  ===========================  ==========================================
    C     suffixes                     examples
    ====  ===========================  ==========================================
    1     ``Z`` for ``depth``, else    ``depth.Z``, ``alpha.Y``
          ``Y``
    2     ``X Y``                      ``motion.X motion.Y``
    3     ``R G B``, ``X Y Z`` for     ``color.R/G/B``, ``albedo.R/G/B``,
          ``normal``                   ``normal.X/Y/Z``, ``variance.R/G/B``
    4     ``R G B A``                  ``color.R/G/B/A``
    ====  ===========================  ==========================================

The layer named by ``default_layer`` (``"color"`` unless told otherwise) is *also* written as plain
``R G B`` channels: viewers and FLIP's own loader show the un-prefixed channels, so the main image
is what they display. :func:`read_exr` recognises that copy (the header attribute
``torch_restcv.default_layer`` names it) and does not return it twice.

Pixels are float32 unless ``half=True``; compression is ZIP by default (FLIP's loader misreads
PIZ). Writes are atomic (see :mod:`torch_restcv.io.atomic`).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from .atomic import atomic_path
from .errors import ImageIOError

__all__ = ["write_exr", "write_rgb_exr", "read_exr", "read_exr_metadata", "channel_names"]

DEFAULT_LAYER_ATTR = "torch_restcv.default_layer"
"""Header attribute naming the layer that the plain R, G, B channels duplicate."""

# Attributes OpenEXR owns; user metadata may not override them.
_RESERVED_ATTRS = {
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
    "screenWindowCenter", "screenWindowWidth", "type", "tiles", "name", "version", "chunkCount",
    DEFAULT_LAYER_ATTR,
}
# Order of channel suffixes within a layer when reading back; others follow alphabetically.
_SUFFIX_ORDER = {s: i for i, s in enumerate(("R", "G", "B", "A", "X", "Y", "Z"))}


def channel_names(layer: str, num_channels: int) -> list[str]:
    """Channel suffixes of a layer with ``num_channels`` channels (see the module table)."""
    if num_channels == 1:
        return ["Z"] if layer == "depth" else ["Y"]
    if num_channels == 2:
        return ["X", "Y"]
    if num_channels == 3:
        return ["X", "Y", "Z"] if layer == "normal" else ["R", "G", "B"]
    if num_channels == 4:
        return ["R", "G", "B", "A"]
    raise ImageIOError(f"layer {layer!r}: expected 1 to 4 channels, got {num_channels}")


def _compression(name) -> object:
    import OpenEXR

    if isinstance(name, OpenEXR.Compression):
        return name
    attr = f"{str(name).upper()}_COMPRESSION"
    if not isinstance(name, str) or not hasattr(OpenEXR, attr) or attr == "NUM_COMPRESSION_METHODS":
        known = [k[: -len("_COMPRESSION")].lower() for k in OpenEXR.Compression.__members__
                 if k != "NUM_COMPRESSION_METHODS"]
        raise ImageIOError(f"write_exr: compression must be one of {known}, got {name!r}")
    return getattr(OpenEXR, attr)


def _to_hwc(name: str, img, path: Path) -> np.ndarray:
    if isinstance(img, torch.Tensor):
        img = img.detach().to("cpu", torch.float32).numpy()
    elif not isinstance(img, np.ndarray):
        raise ImageIOError(f"{path}: layer {name!r}: expected a torch.Tensor or numpy.ndarray, "
                           f"got {type(img).__name__}")
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        raise ImageIOError(f"{path}: layer {name!r}: expected shape (H, W) or (H, W, C), got {tuple(img.shape)}")
    if not (np.issubdtype(img.dtype, np.floating) or np.issubdtype(img.dtype, np.integer)
            or img.dtype == np.bool_):
        raise ImageIOError(f"{path}: layer {name!r}: expected a numeric dtype, got {img.dtype}")
    return img


def _metadata_value(key: str, value):
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, str):
        return value
    try:  # lists, dicts: stored as a JSON string
        return json.dumps(value)
    except TypeError as e:
        raise ImageIOError(f"write_exr: metadata[{key!r}]: expected str, int, float or JSON-serialisable, "
                           f"got {type(value).__name__}") from e


def write_exr(
    path: str | os.PathLike,
    layers: Mapping[str, torch.Tensor | np.ndarray],
    compression: str = "zip",
    half: bool = False,
    default_layer: str | None = "color",
    metadata: Mapping[str, object] | None = None,
) -> Path:
    """Write ``layers`` to one multi-layer EXR file, atomically.

    Args:
        path: destination ``.exr``; parent directories are created.
        layers: layer name -> image ``(H, W, C)`` or ``(H, W)``, C in 1..4, same H, W for all.
            Tensors may live on any device (they are copied to the CPU); any real dtype.
        compression: ``"zip"`` (default), ``"none"``, ``"zips"``, ``"rle"``, ``"piz"``, ... or an
            ``OpenEXR.Compression`` value.
        half: store 16-bit half floats instead of float32 (values beyond 65504 become inf).
        default_layer: this layer is additionally written as plain ``R G B`` (or ``Y`` ...) channels
            so that viewers and FLIP show it; ``None`` disables the copy. Ignored if absent.
        metadata: extra header attributes (str, int, float; other values stored as JSON strings).

    Returns:
        ``Path(path)``.

    Raises:
        ImageIOError: malformed layers, unknown compression, reserved metadata key, or write failure.
    """
    import OpenEXR

    path = Path(path)
    if not layers:
        raise ImageIOError(f"{path}: write_exr needs at least one layer, got none")
    arrays = {}
    for name, img in layers.items():
        if not isinstance(name, str) or not name or any(c.isspace() for c in name) or name.endswith("."):
            raise ImageIOError(f"{path}: layer names must be non-empty strings without spaces, got {name!r}")
        arrays[name] = _to_hwc(name, img, path)
    shapes = {name: a.shape[:2] for name, a in arrays.items()}
    if len(set(shapes.values())) != 1:
        raise ImageIOError(f"{path}: all layers must have the same (H, W), got {shapes}")

    dtype = np.float16 if half else np.float32
    channels: dict[str, np.ndarray] = {}
    for name, a in arrays.items():
        for c, suffix in enumerate(channel_names(name, a.shape[2])):
            channels[f"{name}.{suffix}"] = np.ascontiguousarray(a[:, :, c], dtype=dtype)
    header = {"compression": _compression(compression), "type": OpenEXR.scanlineimage}
    if default_layer is not None and default_layer in arrays:
        a = arrays[default_layer]
        for c, suffix in enumerate(channel_names(default_layer, a.shape[2])):
            channels[suffix] = np.ascontiguousarray(a[:, :, c], dtype=dtype)
        header[DEFAULT_LAYER_ATTR] = default_layer
    for key, value in (metadata or {}).items():
        if key in _RESERVED_ATTRS:
            raise ImageIOError(f"{path}: metadata key {key!r} is reserved by OpenEXR / torch_restcv")
        header[key] = _metadata_value(key, value)

    try:
        with atomic_path(path) as tmp:
            with OpenEXR.File(header, channels) as f:
                f.write(str(tmp))
    except ImageIOError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError / ValueError without the path
        raise ImageIOError(f"{path}: cannot write EXR: {e}") from e
    return path


def write_rgb_exr(path: str | os.PathLike, img) -> Path:
    """Write an (H, W, 3) image as one plain float32 ``RGB`` part, atomically: the layout of light probes
    and texture files, which Mitsuba's bitmap reader takes (it refuses :func:`write_exr`'s named layers)."""
    import OpenEXR

    path = Path(path)
    a = np.ascontiguousarray(_to_hwc("RGB", img, path), dtype=np.float32)
    if a.shape[2] != 3:
        raise ImageIOError(f"{path}: write_rgb_exr needs (H, W, 3), got {a.shape}")
    try:
        with atomic_path(path) as tmp:
            with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGB": a}) as f:
                f.write(str(tmp))
    except Exception as e:  # OpenEXR raises RuntimeError / ValueError without the path
        raise ImageIOError(f"{path}: cannot write EXR: {e}") from e
    return path


def _open(path: Path, header_only: bool):
    import OpenEXR

    if not path.is_file():
        raise ImageIOError(f"{path}: cannot read EXR: no such file")
    try:
        return OpenEXR.File(str(path), separate_channels=True, header_only=header_only)
    except Exception as e:
        raise ImageIOError(f"{path}: cannot read EXR (missing, truncated or not an EXR file): {e}") from e


def read_exr(path: str | os.PathLike, default_name: str = "color") -> dict[str, np.ndarray]:
    """Read an EXR file back into layers.

    Channels ``<layer>.<suffix>`` are grouped by ``<layer>`` (the text before the last dot), ordered
    R, G, B, A, X, Y, Z, then alphabetically. Un-prefixed channels (``R G B``, as written by most
    tools) form the layer ``default_name``, unless they are our own copy of an existing layer (see
    :func:`write_exr`), in which case they are skipped; if ``default_name`` is already taken by
    other channels they are returned under the key ``""``. Only the first part of a multi-part file
    is read.

    Returns:
        layer name -> float32 array ``(H, W, C)`` (C = 1 for single channels, e.g. ``depth``).

    Raises:
        ImageIOError: the file is missing, unreadable, truncated or not an EXR.
    """
    path = Path(path)
    groups: dict[str, list[tuple[str, np.ndarray]]] = {}
    with _open(path, header_only=False) as f:
        try:
            header = dict(f.header())
            for full_name, ch in f.channels().items():
                layer, _, suffix = full_name.rpartition(".")
                groups.setdefault(layer, []).append((suffix, np.array(ch.pixels, dtype=np.float32)))
        except Exception as e:
            raise ImageIOError(f"{path}: cannot read EXR pixels: {e}") from e

    bare = groups.pop("", None)
    out: dict[str, np.ndarray] = {}
    for layer, chans in groups.items():
        chans.sort(key=lambda sc: (_SUFFIX_ORDER.get(sc[0], len(_SUFFIX_ORDER)), sc[0]))
        out[layer] = np.stack([np.asarray(p, dtype=np.float32) for _, p in chans], axis=-1)
    if bare is not None:
        own_copy = header.get(DEFAULT_LAYER_ATTR)
        if not (isinstance(own_copy, str) and own_copy in out):
            bare.sort(key=lambda sc: (_SUFFIX_ORDER.get(sc[0], len(_SUFFIX_ORDER)), sc[0]))
            key = default_name if default_name not in out else ""
            out[key] = np.stack([np.asarray(p, dtype=np.float32) for _, p in bare], axis=-1)
    return out


def read_exr_metadata(path: str | os.PathLike) -> dict[str, object]:
    """The header attributes of an EXR file (OpenEXR's own ones included), without the pixels.

    Raises:
        ImageIOError: the file is missing, unreadable or not an EXR.
    """
    path = Path(path)
    with _open(path, header_only=True) as f:
        return dict(f.header())
