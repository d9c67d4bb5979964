"""Wavelength:value spectra -> linear sRGB, as Mitsuba 3's RGB variants convert them when loading a scene.

Mitsuba (``spectrum_list_to_srgb`` in ``src/core/spectrum.cpp``, called by its scene parser) pre-integrates
a spectrum :math:`s(\\lambda)` given as (wavelength, value) pairs against the CIE 1931 matching functions:

.. math::  XYZ = \\frac{\\Delta}{N} \\sum_{i=0}^{N-1} \\bar{xyz}(\\lambda_i)\\, s(\\lambda_i)\\, w(\\lambda_i)\\; /\\; \\int \\bar{y},
           \\qquad \\lambda_i = 360 + \\frac{i}{N-1} (830 - 360),\\ N = 1000,\\ \\Delta = 470\\,\\text{nm}

with :math:`s` linearly interpolated between the given pairs and zero outside them, the matching
functions linearly interpolated in their 5 nm table, and :math:`w = 1` for emitters or the D65
illuminant (normalised to unit luminance) for everything else: a reflectance is seen under the sRGB
white point, so a flat spectrum 1 becomes (1, 1, 1). ``XYZ`` then goes through the XYZ -> linear sRGB
matrix; reflectances ("bounded") are clamped to [0, 1], other values (emitters, IORs) only below at 0.
"""
from __future__ import annotations

import numpy as np

from . import _cie

__all__ = ["spectrum_to_rgb", "spectrum_value_to_rgb", "spectrum_plugin_to_rgb", "SPECTRUM_PLUGINS",
           "SPECTRAL_ONLY_PLUGINS", "XYZ_TO_SRGB", "UNIFORM_EMITTER_RGB", "rgb_triple"]

#: XYZ -> linear sRGB (D65 white), the matrix Mitsuba's ``xyz_to_srgb`` uses.
XYZ_TO_SRGB = np.array([[3.240479, -1.537150, -0.498535],
                        [-0.969256, 1.875991, 0.041556],
                        [0.055648, -0.204043, 1.057311]])

_STEPS = 1000
_TABLE_WL = np.arange(_cie.WAVELENGTH_MIN, _cie.WAVELENGTH_MAX + 0.5 * _cie.WAVELENGTH_STEP, _cie.WAVELENGTH_STEP)
_XYZ_BAR = np.stack([np.asarray(_cie.X_BAR), np.asarray(_cie.Y_BAR), np.asarray(_cie.Z_BAR)], axis=1)  # (95, 3)
_D65 = np.asarray(_cie.D65, dtype=np.float64)


def _integration_grid() -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The N wavelengths, the matching functions (N, 3) and unit-luminance D65 (N,) there, and the
    factor ``width / integral(y-bar)`` of the Riemann sum."""
    wl = _cie.WAVELENGTH_MIN + np.arange(_STEPS) / (_STEPS - 1) * (_cie.WAVELENGTH_MAX - _cie.WAVELENGTH_MIN)
    xyz = np.stack([np.interp(wl, _TABLE_WL, _XYZ_BAR[:, c]) for c in range(3)], axis=1)
    d65 = np.interp(wl, _TABLE_WL, _D65) * _cie.D65_NORMALIZATION
    width = (_cie.WAVELENGTH_MAX - _cie.WAVELENGTH_MIN) / _STEPS
    return wl, xyz, d65, width * _cie.Y_NORMALIZATION


_GRID = _integration_grid()


def spectrum_to_rgb(wavelengths, values, emitter: bool = False, bounded: bool | None = None) -> np.ndarray:
    """Linear sRGB of a piecewise-linear spectrum (see module docstring).

    Args:
        wavelengths: (K,) nm, K >= 2, strictly increasing.
        values: (K,) spectrum values at ``wavelengths``.
        emitter: an emitted radiance (no D65 weighting, unbounded) rather than a reflectance.
        bounded: clamp to [0, 1] (default: ``not emitter``); otherwise only negatives are clamped.

    Returns:
        (3,) float64 linear sRGB.

    Raises:
        ValueError: fewer than 2 pairs, non-increasing wavelengths or non-finite numbers.
    """
    w = np.asarray(wavelengths, dtype=np.float64).reshape(-1)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if w.size < 2 or w.size != v.size:
        raise ValueError(f"a spectrum needs at least 2 wavelength:value pairs of equal count, got {w.size} and {v.size}")
    if not (np.isfinite(w).all() and np.isfinite(v).all()):
        raise ValueError("spectrum wavelengths and values must be finite")
    if not (np.diff(w) > 0).all():
        raise ValueError(f"spectrum wavelengths must be strictly increasing, got {w.tolist()}")
    grid, xyz_bar, d65, scale = _GRID
    inside = (grid >= w[0]) & (grid <= w[-1])
    s = np.where(inside, np.interp(grid, w, v), 0.0)
    weight = s if emitter else s * d65
    xyz = (xyz_bar * weight[:, None]).sum(axis=0) * scale
    rgb = XYZ_TO_SRGB @ xyz
    if bounded if bounded is not None else not emitter:
        return np.clip(rgb, 0.0, 1.0)
    return np.maximum(rgb, 0.0)


#: linear sRGB of a uniform spectrum 1 without D65 weighting: what Mitsuba's RGB variants give an emitter
#: whose radiance is ``{"type": "spectrum", "value": x}`` (x times this; a plain float stays grey).
UNIFORM_EMITTER_RGB = XYZ_TO_SRGB.sum(axis=1)


def spectrum_value_to_rgb(value, emitter: bool = False, bounded: bool | None = None) -> list[float]:
    """The ``value`` of a Mitsuba ``{"type": "spectrum"}`` dict as linear sRGB.

    Args:
        value: a number (uniform spectrum) or (K, 2) ``[[wavelength, value], ...]`` pairs.
        emitter, bounded: as :func:`spectrum_to_rgb`.

    Returns:
        3 floats: a uniform spectrum is grey for reflectances and ``value * UNIFORM_EMITTER_RGB`` for
        emitters (Mitsuba's parser); pairs are integrated by :func:`spectrum_to_rgb`.

    Raises:
        ValueError: anything else.
    """
    if isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool):
        v = float(value)
        return (v * UNIFORM_EMITTER_RGB).tolist() if emitter else [v, v, v]
    try:
        pairs = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"expected a number or [[wavelength, value], ...] pairs, got {value!r}") from None
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"expected a number or [[wavelength, value], ...] pairs, got shape {pairs.shape}")
    return spectrum_to_rgb(pairs[:, 0], pairs[:, 1], emitter=emitter, bounded=bounded).tolist()


#: Mitsuba 3 spectrum plugins its RGB variants evaluate (a constant colour each).
SPECTRUM_PLUGINS = frozenset({"uniform", "d65", "srgb"})
#: spectrum plugins Mitsuba 3 evaluates only in its spectral variants (its RGB variants refuse them at render time).
SPECTRAL_ONLY_PLUGINS = frozenset({"blackbody", "regular", "irregular"})


def spectrum_plugin_to_rgb(d: dict) -> list[float]:
    """Linear sRGB of a Mitsuba 3 spectrum plugin dict as its RGB variants evaluate it.

    ``uniform`` (``value``, default 1): grey ``value`` (for emitters too: unlike a ``<spectrum value>``
    property, the plugin carries no illuminant colour); ``d65`` (``color``, default white, times
    ``scale``): the colour itself, D65 being the RGB variants' white point; ``srgb`` (``color``,
    ``unbounded``): the colour, which Mitsuba requires in [0, 1] unless ``unbounded`` is true. Raises
    ValueError for spectral-only plugins (``blackbody``, ``regular``, ``irregular``), unknown
    parameters, non-finite or negative values and a bounded ``srgb`` colour above 1.
    """
    t = d.get("type")
    if t in SPECTRAL_ONLY_PLUGINS:
        raise ValueError(f"the {t!r} spectrum exists only in Mitsuba's spectral variants (its RGB variants "
                         "cannot render it either): give an rgb or wavelength:value pairs instead")
    allowed = {"uniform": {"value"}, "d65": {"color", "scale"}, "srgb": {"color", "unbounded"}}.get(t)
    if allowed is None:
        raise ValueError(f"unknown spectrum plugin {t!r}")
    extra = set(d) - allowed - {"type", "id"}
    if extra:
        raise ValueError(f"{t!r} spectrum: unknown parameter(s) {sorted(extra)} (expected {sorted(allowed)})")

    def three(v, what):
        if isinstance(v, dict) and v.get("type") == "rgb":
            v = v.get("value")
        a = np.asarray(v, dtype=np.float64).reshape(-1)
        if a.size == 1:
            a = np.repeat(a, 3)
        if a.size != 3 or not np.isfinite(a).all() or (a < 0).any():
            raise ValueError(f"{t!r} spectrum: {what} must be one or three finite numbers >= 0, got {v!r}")
        return a

    if t == "uniform":
        return three(d.get("value", 1.0), "value").tolist()
    rgb = three(d.get("color", 1.0), "color")
    if t == "d65":
        rgb = rgb * float(three(d.get("scale", 1.0), "scale")[0])
    elif not bool(d.get("unbounded", False)) and (rgb > 1.0).any():
        raise ValueError(f"'srgb' spectrum: color {rgb.tolist()} must lie in [0, 1] (as in Mitsuba; "
                         "set unbounded = true for larger values)")
    return rgb.tolist()


def rgb_triple(value, where: str, what: str) -> np.ndarray:
    """(3,) float32 of a number (grey) or a 3-sequence, finite and >= 0; SceneError naming ``where`` and
    ``what`` otherwise. The last step of every colour parameter's parsing (after rgb / spectrum dicts
    became numbers)."""
    from ..errors import SceneError

    try:
        v = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: {what} must be a number or 3 numbers, got {value!r}") from None
    if v.size == 1:
        v = np.repeat(v, 3)
    if v.size != 3:
        raise SceneError(f"{where}: {what} must be a number or 3 numbers, got {v.size}")
    if not np.isfinite(v).all() or (v < 0).any():
        raise SceneError(f"{where}: {what} must be finite and >= 0, got {v.tolist()}")
    return v.astype(np.float32)
