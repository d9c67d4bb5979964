"""Image files as linear float32 (H, W, 3) arrays, by Mitsuba 3's ``bitmap`` rules.

* 8- and 16-bit images (PNG, JPEG, TGA, BMP, ...) are sRGB-encoded; unless ``raw`` is true they are
  decoded to linear with the exact piecewise sRGB curve (:func:`torch_restcv.io.color.srgb_to_linear`).
* Floating-point images (OpenEXR, PFM (:mod:`.pfm`), float TIFF) are linear and kept as they are.
* Grey images become 3 equal channels; an alpha channel is dropped (no cut-outs).
* Row 0 is the *top* row of the file, which Mitsuba maps to ``v = 0``.

The one reader of texture and environment images (scene/textures.py, sampling/environment.py), kept
in io/ so that both import it from below.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import SceneError
from .color import srgb_to_linear as _srgb_to_linear

__all__ = ["read_image", "srgb_to_linear"]


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB decode (IEC 61966-2-1) in float64, as Mitsuba's ``srgb_to_linear`` (see :mod:`torch_restcv.io.color`)."""
    return _srgb_to_linear(np.asarray(x, dtype=np.float64))


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR  # optional dependency, only needed for .exr textures

    with OpenEXR.File(str(path)) as f:  # pixels must be read while the file is open
        channels = {name: np.array(ch.pixels) for name, ch in f.channels().items()}
    for group in ("RGB", "RGBA"):
        if group in channels:
            return channels[group][..., :3].astype(np.float32)
    if {"R", "G", "B"} <= set(channels):
        return np.stack([channels[c] for c in "RGB"], axis=-1).astype(np.float32)
    if "Y" in channels:
        return channels["Y"][..., None].astype(np.float32)
    raise SceneError(f"{path}: EXR texture has no R/G/B or Y channels (found {sorted(channels)})")


def read_image(path: str | Path, raw: bool = False) -> np.ndarray:
    """Read an image file as a linear float32 (H, W, 3) array (see module docstring for the rules).

    Raises:
        SceneError: the file is missing or unreadable, or holds NaN/Inf values.
    """
    return _read_image(path, raw)[0]


def _read_image(path: str | Path, raw: bool) -> tuple[np.ndarray, int]:
    """:func:`read_image` and the file's colour channel count (1 or 3)."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"bitmap texture file '{path}' does not exist")
    if path.suffix.lower() == ".exr":
        try:
            data = _read_exr(path)
        except SceneError:
            raise
        except Exception as e:  # noqa: BLE001 - any reader failure is a bad input file
            raise SceneError(f"{path}: could not read EXR texture: {e}") from e
    elif path.suffix.lower() == ".pfm":   # PIL opens only greyscale PFM ('Pf'): our own reader
        from .errors import ImageIOError
        from .pfm import read_pfm

        try:
            data = read_pfm(path)   # float samples: linear, kept as they are (raw does not apply)
        except ImageIOError as e:
            raise SceneError(f"could not read PFM image: {e}") from None
    else:
        from PIL import Image

        try:
            with Image.open(path) as im:
                im.load()
                mode = im.mode
                if mode in ("F", "I;16", "I;16B", "I;16L", "I"):
                    arr = np.asarray(im).astype(np.float64)
                    if mode == "F":
                        data = arr.astype(np.float32)[..., None]
                        raw = True  # floating-point images are linear already
                    else:
                        data = (arr / 65535.0)[..., None]
                elif mode in ("L", "LA", "RGB", "RGBA", "P", "PA", "CMYK", "YCbCr", "1"):
                    target = "L" if mode in ("L", "LA", "1") else "RGB"
                    data = np.asarray(im.convert(target), dtype=np.float64) / 255.0
                    if data.ndim == 2:
                        data = data[..., None]
                else:
                    data = np.asarray(im.convert("RGB"), dtype=np.float64) / 255.0
        except SceneError:
            raise
        except Exception as e:  # noqa: BLE001
            raise SceneError(f"{path}: could not read image: {e}") from e
        if not raw:
            data = srgb_to_linear(data)
        data = np.asarray(data, dtype=np.float32)
    if data.ndim == 2:
        data = data[..., None]
    channels = 1 if data.shape[-1] == 1 else 3
    if data.shape[-1] == 1:
        data = np.repeat(data, 3, axis=-1)
    data = np.ascontiguousarray(data[..., :3], dtype=np.float32)
    if not np.isfinite(data).all():
        bad = int((~np.isfinite(data)).any(axis=-1).sum())
        raise SceneError(f"{path}: texture contains {bad} pixels with NaN/Inf values")
    return data, channels
