"""Exact sRGB transfer functions (IEC 61966-2-1 piecewise curve, not the 2.2 gamma approximation).

Both accept a floating tensor of any shape, device and dtype (or a numpy array, returned as numpy)
and work elementwise. Values below the linear-segment threshold (negatives included) use the linear
segment, so both functions are finite everywhere; the power branch only ever sees input at or
above the knee, so gradients stay finite too.

Example::

    >>> import torch
    >>> linear_to_srgb(torch.tensor([0.0, 0.5, 1.0]))
    tensor([0.0000, 0.7354, 1.0000])
"""
from __future__ import annotations

import numpy as np
import torch

from .errors import ImageIOError

__all__ = ["srgb_to_linear", "linear_to_srgb"]

# IEC 61966-2-1 constants.
_A = 0.055
_GAMMA = 2.4
_SLOPE = 12.92
_SRGB_KNEE = 0.04045  # encoded value where the curve switches from linear to power
_LIN_KNEE = 0.0031308  # the same knee in linear values


def _as_float_tensor(x, fn: str) -> tuple[torch.Tensor, bool]:
    is_numpy = isinstance(x, np.ndarray)
    t = torch.from_numpy(x) if is_numpy else x
    if not isinstance(t, torch.Tensor):
        raise ImageIOError(f"{fn}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
    if not t.is_floating_point():
        raise ImageIOError(f"{fn}: expected a floating dtype, got {t.dtype} (divide 8-bit data by 255 first)")
    return t, is_numpy


def srgb_to_linear(x):
    """Decode sRGB-encoded values to linear.

    ``c <= 0.04045: c / 12.92``, else ``((c + 0.055) / 1.055) ** 2.4``.

    Shape:
        Input ``(*)``, output ``(*)``, same device and dtype.
    """
    t, is_numpy = _as_float_tensor(x, "srgb_to_linear")
    power = ((t.clamp_min(_SRGB_KNEE) + _A) / (1.0 + _A)) ** _GAMMA
    out = torch.where(t <= _SRGB_KNEE, t / _SLOPE, power)
    return out.numpy() if is_numpy else out


def linear_to_srgb(x):
    """Encode linear values with the sRGB OETF.

    ``l <= 0.0031308: 12.92 l``, else ``1.055 l ** (1 / 2.4) - 0.055``.

    Shape:
        Input ``(*)``, output ``(*)``, same device and dtype.
    """
    t, is_numpy = _as_float_tensor(x, "linear_to_srgb")
    power = (1.0 + _A) * t.clamp_min(_LIN_KNEE) ** (1.0 / _GAMMA) - _A
    out = torch.where(t <= _LIN_KNEE, t * _SLOPE, power)
    return out.numpy() if is_numpy else out
