"""Tone-mapped 8-bit sRGB previews (PNG).

``tonemap`` scales linear radiance by ``2 ** exposure``, maps NaN and +-Inf to 0 (so one bad sample
shows as a black pixel instead of poisoning the preview; count them with ``torch.isfinite`` on
the input if you need the number), applies the tone curve, clamps to [0, 1], encodes with the
exact sRGB OETF (:func:`~torch_restcv.io.color.linear_to_srgb`) and rounds to uint8.

Tone curves (``method``):
    * ``clamp``:    ``x`` (values above 1 clip to white).
    * ``reinhard``: ``x / (1 + x)``, per channel.
    * ``aces``:     Narkowicz's 2015 fit of the ACES filmic curve,
      ``x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)``, per channel, applied to the exposed
      value as is (no extra 0.6 pre-scale).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_path
from .color import linear_to_srgb
from .errors import ImageIOError

__all__ = ["tonemap", "write_png", "TONEMAP_METHODS"]

TONEMAP_METHODS = ("clamp", "aces", "reinhard")


def _aces_narkowicz(x: torch.Tensor) -> torch.Tensor:
    return (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)


def tonemap(img: torch.Tensor | np.ndarray, exposure: float = 0.0, method: str = "clamp") -> np.ndarray:
    """Linear radiance -> sRGB-encoded uint8 preview.

    Args:
        img: linear image ``(H, W, 3)``; ``(H, W)`` and ``(H, W, 1)`` are shown as grey and
            ``(H, W, 4)`` drops alpha. Any device, any real dtype.
        exposure: stops; the image is multiplied by ``2 ** exposure`` first.
        method: ``"clamp"``, ``"aces"`` or ``"reinhard"`` (see the module docstring).

    Returns:
        numpy uint8 array ``(H, W, 3)``.

    Example:
        >>> import torch
        >>> tonemap(torch.tensor([[[0.0, 0.5, 1.0]]]))
        array([[[  0, 188, 255]]], dtype=uint8)
    """
    if method not in TONEMAP_METHODS:
        raise ImageIOError(f"tonemap: method must be one of {TONEMAP_METHODS}, got {method!r}")
    x = torch.from_numpy(np.asarray(img)) if not isinstance(img, torch.Tensor) else img.detach()
    if x.ndim == 2:
        x = x[:, :, None]
    if x.ndim != 3 or x.shape[2] not in (1, 3, 4):
        raise ImageIOError(f"tonemap: expected an image of shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), "
                           f"got {tuple(x.shape)}")
    x = x[:, :, :3].to(torch.float32)
    if x.shape[2] == 1:
        x = x.expand(-1, -1, 3)

    # Expose, then drop non-finite values (NaN, +-Inf -> 0) and negatives.
    x = x * (2.0 ** float(exposure))
    x = torch.where(torch.isfinite(x), x, torch.zeros_like(x)).clamp_min(0.0)
    # Tone curve
    if method == "reinhard":
        x = x / (1.0 + x)
    elif method == "aces":
        x = _aces_narkowicz(x)
    # Encode
    x = linear_to_srgb(x.clamp(0.0, 1.0))
    return torch.round(x * 255.0).to(torch.uint8).cpu().numpy()


def write_png(path: str | os.PathLike, img: torch.Tensor | np.ndarray, exposure: float = 0.0,
              method: str = "clamp") -> Path:
    """Tone map ``img`` (see :func:`tonemap`) and write it as an 8-bit RGB PNG, atomically.

    Returns:
        ``Path(path)``.
    """
    from PIL import Image

    path = Path(path)
    rgb = tonemap(img, exposure=exposure, method=method)
    try:
        with atomic_path(path) as tmp:
            Image.fromarray(rgb, mode="RGB").save(tmp, format="PNG")
    except ImageIOError:
        raise
    except OSError as e:
        raise ImageIOError(f"{path}: cannot write PNG: {e}") from e
    return path
