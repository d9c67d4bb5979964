"""Bitmap textures: the decoded dict of Mitsuba 3's ``bitmap`` plugin (image files are read by
:func:`torch_restcv.io.images.read_image`, which this module re-exports).

Mitsuba's rules for reading, reproduced by :mod:`torch_restcv.io.images`:
  * 8- and 16-bit images (PNG, JPEG, TGA, BMP, ...) are sRGB-encoded; unless ``raw`` is true they are
    decoded to linear with the exact piecewise sRGB curve (:func:`srgb_to_linear`).
  * Floating-point images (OpenEXR, PFM (:mod:`torch_restcv.io.pfm`), float TIFF) are linear and kept
    as they are.
  * Grey images become 3 equal channels; an alpha channel is dropped (no cut-outs).
  * Row 0 of ``data`` is the *top* row of the file, which Mitsuba maps to ``v = 0``.

The dict a bitmap texture becomes (what ``torch_restcv.materials`` receives)::

    {"type": "bitmap", "data": float32 (H, W, 3), "filter_type": "bilinear" | "nearest",
     "wrap_mode": "repeat" | "mirror" | "clamp", "raw": bool, "filename": str, "channels": 1 | 3,
     ["to_uv": 4x4 list]}

``channels`` is the colour channel count of the source (1: grey, 3: RGB; alpha not counted): the data
is always expanded to RGB, but some consumers need the original (Mitsuba's ``normalmap`` requires a
3-channel texture).
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SceneError
from ..io.images import _read_image, read_image, srgb_to_linear

__all__ = ["srgb_to_linear", "read_image", "resolve_bitmap"]

_FILTER_TYPES = ("bilinear", "nearest")
_WRAP_MODES = ("repeat", "mirror", "clamp")
_BITMAP_KEYS = {"type", "filename", "data", "filter_type", "wrap_mode", "raw", "to_uv", "id", "format", "channels"}


def resolve_bitmap(tex: dict[str, Any], where: str, cache: dict | None = None) -> dict[str, Any]:
    """Turn a ``{"type": "bitmap", "filename": ...}`` dict into the decoded form (see module docstring).

    A dict that already carries ``data`` (an (H, W), (H, W, 1|3|4) array) is validated and normalised.
    ``cache`` (optional) maps (path, raw) to decoded arrays so a file shared by materials is read once.
    """
    unknown = set(tex) - _BITMAP_KEYS
    if unknown:
        warnings.warn(f"{where}: bitmap texture: ignoring unsupported parameter(s) {sorted(unknown)}", stacklevel=3)
    filter_type = str(tex.get("filter_type", "bilinear"))
    wrap_mode = str(tex.get("wrap_mode", "repeat"))
    if filter_type not in _FILTER_TYPES:
        raise SceneError(f"{where}: bitmap filter_type must be one of {_FILTER_TYPES}, got {filter_type!r}")
    if wrap_mode not in _WRAP_MODES:
        raise SceneError(f"{where}: bitmap wrap_mode must be one of {_WRAP_MODES}, got {wrap_mode!r}")
    raw = bool(tex.get("raw", False))
    out: dict[str, Any] = {"type": "bitmap", "filter_type": filter_type, "wrap_mode": wrap_mode, "raw": raw}
    if "data" in tex:
        data = np.asarray(tex["data"], dtype=np.float32)
        if data.ndim == 2:
            data = data[..., None]
        if data.ndim != 3 or data.shape[-1] not in (1, 3, 4) or data.shape[0] == 0 or data.shape[1] == 0:
            raise SceneError(f"{where}: bitmap data must have shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), "
                             f"got {tuple(np.shape(tex['data']))}")
        channels = 1 if data.shape[-1] == 1 else 3
        if tex.get("channels") in (1, 3):   # an already resolved dict: keep the source's count
            channels = int(tex["channels"])
        if data.shape[-1] == 1:
            data = np.repeat(data, 3, axis=-1)
        data = np.ascontiguousarray(data[..., :3])
        if not np.isfinite(data).all():
            raise SceneError(f"{where}: bitmap data contains NaN/Inf values")
        out["filename"] = str(tex.get("filename", "<array>"))
    else:
        if "filename" not in tex:
            raise SceneError(f"{where}: bitmap texture needs a 'filename' (or 'data')")
        path = Path(str(tex["filename"])).expanduser()
        if not path.is_absolute():
            path = Path.cwd() / path
        key = (str(path), raw)
        if cache is not None and key in cache:
            data, channels = cache[key]
        else:
            try:
                data, channels = _read_image(path, raw=raw)
            except SceneError as e:
                raise SceneError(f"{where}: {e}") from None
            if cache is not None:
                cache[key] = (data, channels)
        out["filename"] = str(path)
    out["data"], out["channels"] = data, channels
    if "to_uv" in tex:
        m = np.asarray(tex["to_uv"], dtype=np.float64)
        if m.shape == (3, 3):
            m4 = np.eye(4)
            m4[:2, :2], m4[:2, 3] = m[:2, :2], m[:2, 2]
            m = m4
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise SceneError(f"{where}: bitmap to_uv must be a finite 4x4 (or 3x3) matrix")
        out["to_uv"] = m.tolist()
    return out
