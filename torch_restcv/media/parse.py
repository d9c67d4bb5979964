"""Mitsuba medium / phase / volume dicts -> :class:`~.medium.Medium` objects (the loader's media part).

Parameters and defaults are Mitsuba 3's:

* ``homogeneous`` and ``heterogeneous``: ``albedo`` (default 0.75) and ``sigma_t`` (default 1), each a
  number, an ``rgb`` / ``spectrum`` or a volume; ``scale`` (1); ``sample_emitters`` (true);
  ``has_spectral_extinction`` (accepted: a sampling hint of Mitsuba that does not change the
  image); one phase function object under any name (default ``isotropic``). A homogeneous medium
  takes constants only (a ``gridvolume`` there is an error).
* ``constvolume``: ``value`` (number / rgb / spectrum, default 1), ``to_world``.
* ``gridvolume``: ``filename`` (a ``.vol`` file, :mod:`.grid`), ``to_world``, ``filter_type``
  (``trilinear`` | ``nearest``), ``wrap_mode`` (``clamp`` only), ``use_grid_bbox``, ``raw`` and
  ``accel`` (no effect in RGB); 1- and 3-channel grids.
* ``isotropic``; ``hg`` with ``g`` in (-1, 1) (default 0.8).

Objects are told apart as Mitsuba does: a phase function by its type, the volumes by their names
(``albedo``, ``sigma_t``). Anything else is a SceneError naming the file, element and field.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import SceneError
from ..scene.spectra import (SPECTRAL_ONLY_PLUGINS, SPECTRUM_PLUGINS, rgb_triple, spectrum_plugin_to_rgb,
                             spectrum_value_to_rgb)
from .grid import read_vol
from .medium import Medium
from .volume import ConstVolume, GridVolume

__all__ = ["MEDIUM_PLUGINS", "PHASE_PLUGINS", "VOLUME_PLUGINS", "parse_medium"]

MEDIUM_PLUGINS = ("homogeneous", "heterogeneous")
PHASE_PLUGINS = ("isotropic", "hg")
VOLUME_PLUGINS = ("constvolume", "gridvolume")
_UNSUPPORTED_PHASES = ("rayleigh", "blendphase", "tabphase", "sggx")
_MEDIUM_SCALARS = {"scale", "sample_emitters", "has_spectral_extinction"}

Deref = Callable[[Any, str], tuple]


def _number(v: Any, where: str, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise SceneError(f"{where}: '{what}' must be a number, got {v!r}")
    x = float(v)
    if not np.isfinite(x):
        raise SceneError(f"{where}: '{what}' must be finite, got {v!r}")
    return x


def _rgb(v: Any, where: str, what: str) -> np.ndarray:
    """(3,) float32 of a number, a 3-sequence or an rgb / spectrum dict (unbounded, as Mitsuba's
    ``constvolume`` reads its value); must be finite and >= 0."""
    if isinstance(v, dict):
        t = v.get("type")
        try:
            if t == "rgb":
                v = v.get("value")
            elif t == "spectrum":
                v = spectrum_value_to_rgb(v.get("value"), bounded=False)
            elif t in SPECTRUM_PLUGINS or t in SPECTRAL_ONLY_PLUGINS:
                v = spectrum_plugin_to_rgb(v)
            else:
                raise SceneError(f"{where}: '{what}': expected a number, rgb, spectrum or volume, got type {t!r}")
        except ValueError as e:
            if isinstance(e, SceneError):
                raise
            raise SceneError(f"{where}: '{what}': {e}") from None
    return rgb_triple(v, where, f"'{what}'")


def _matrix(v: Any, where: str) -> np.ndarray:
    if hasattr(v, "matrix"):
        v = v.matrix
    try:
        m = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape != (4, 4) or not np.isfinite(m).all() or abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise SceneError(f"{where}: 'to_world' must be a finite invertible 4x4 matrix")
    return m


def _volume(v: Any, where: str, what: str, deref: Deref, locs: dict, allow_grid: bool):
    """A ConstVolume / GridVolume from a medium parameter ``what``."""
    v, _ = deref(v, where)
    if not (isinstance(v, dict) and v.get("type") in VOLUME_PLUGINS):
        return ConstVolume(_rgb(v, where, what))
    loc = locs.get(id(v), f"{where}: '{what}'")
    t = v["type"]
    if t == "constvolume":
        extra = set(v) - {"type", "id", "value", "to_world"}
        if extra:
            raise SceneError(f"{loc}: unknown parameter(s) {sorted(extra)} for a constvolume (value, to_world)")
        value, _ = deref(v.get("value", 1.0), loc)
        m = _matrix(v["to_world"], loc) if "to_world" in v else None
        return ConstVolume(_rgb(value, loc, "value"), m)
    if not allow_grid:
        raise SceneError(f"{loc}: a homogeneous medium's '{what}' must be constant (a gridvolume needs "
                         "type=\"heterogeneous\")")
    extra = set(v) - {"type", "id", "filename", "to_world", "filter_type", "wrap_mode", "use_grid_bbox", "raw", "accel"}
    if extra:
        raise SceneError(f"{loc}: unknown or unsupported parameter(s) {sorted(extra)} for a gridvolume "
                         "(filename, to_world, filter_type, wrap_mode, use_grid_bbox, raw, accel)")
    if "filename" not in v:
        raise SceneError(f"{loc}: a gridvolume needs a 'filename' (a Mitsuba .vol file)")
    path = Path(str(v["filename"])).expanduser()
    path = path if path.is_absolute() else Path.cwd() / path
    if not path.is_file():
        raise SceneError(f"{loc}: filename: volume file '{v['filename']}' does not exist")
    grid = read_vol(path, f"{loc}: filename")
    if grid.data.shape[-1] not in (1, 3):
        raise SceneError(f"{loc}: filename: '{path.name}' has {grid.data.shape[-1]} channels; a medium's "
                         f"'{what}' needs 1 or 3")
    filt = str(v.get("filter_type", "trilinear"))
    if filt not in ("trilinear", "nearest"):
        raise SceneError(f"{loc}: filter_type must be 'trilinear' or 'nearest', got {filt!r}")
    wrap = str(v.get("wrap_mode", "clamp"))
    if wrap != "clamp":
        raise SceneError(f"{loc}: wrap_mode {wrap!r} is not supported (only 'clamp', Mitsuba's default)")
    m = _matrix(v["to_world"], loc) if "to_world" in v else np.eye(4)
    if v.get("use_grid_bbox", False):
        # Mitsuba: to_local = bbox_transform * to_local, the file's box mapped onto the unit cube
        lo, hi = grid.bbox
        ext = hi - lo
        if (ext <= 0).any():
            raise SceneError(f"{loc}: use_grid_bbox: the file's bounding box {grid.bbox.tolist()} is empty")
        box = np.eye(4)
        box[:3, :3] = np.diag(ext)
        box[:3, 3] = lo
        m = m @ box
    return GridVolume(grid.data, m, filt)


def _phase(obj: dict, where: str) -> tuple[str, float]:
    t = obj.get("type")
    if t in _UNSUPPORTED_PHASES:
        raise SceneError(f"{where}: phase function {t!r} is not supported (isotropic, hg)")
    if t == "isotropic":
        extra = set(obj) - {"type", "id"}
        if extra:
            raise SceneError(f"{where}: unknown parameter(s) {sorted(extra)} for the isotropic phase function")
        return "isotropic", 0.0
    extra = set(obj) - {"type", "id", "g"}
    if extra:
        raise SceneError(f"{where}: unknown parameter(s) {sorted(extra)} for the hg phase function (g)")
    g = _number(obj.get("g", 0.8), where, "g")
    if not -1.0 < g < 1.0:
        raise SceneError(f"{where}: 'g' must lie in (-1, 1), got {g}")
    return "hg", g


def parse_medium(obj: dict, name: str, where: str, deref: Deref, locs: dict) -> Medium:
    """A :class:`Medium` from a (dereferenced) ``homogeneous`` / ``heterogeneous`` dict."""
    t = obj.get("type")
    if t not in MEDIUM_PLUGINS:
        raise SceneError(f"{where}: expected a medium ({', '.join(MEDIUM_PLUGINS)}), got type {t!r}")
    phase, g, seen_phase = "isotropic", 0.0, None
    vols: dict[str, Any] = {}
    for k, v in obj.items():
        if k in ("type", "id"):
            continue
        target, _ = deref(v, where) if isinstance(v, dict) else (v, None)
        tt = target.get("type") if isinstance(target, dict) else None
        if tt in PHASE_PLUGINS or tt in _UNSUPPORTED_PHASES:
            if seen_phase is not None:
                raise SceneError(f"{where}: only one phase function per medium ('{seen_phase}' and '{k}')")
            seen_phase = k
            phase, g = _phase(target, locs.get(id(target), f"{where}: '{k}'"))
        elif k in ("albedo", "sigma_t"):
            vols[k] = v
        elif k in _MEDIUM_SCALARS:
            continue
        else:
            raise SceneError(f"{where}: unknown or unsupported parameter '{k}' for a {t} medium (albedo, sigma_t, "
                             "scale, sample_emitters, has_spectral_extinction and one phase function)")
    grid_ok = t == "heterogeneous"
    albedo = _volume(vols.get("albedo", 0.75), where, "albedo", deref, locs, grid_ok)
    sigma_t = _volume(vols.get("sigma_t", 1.0), where, "sigma_t", deref, locs, grid_ok)
    scale = _number(deref(obj.get("scale", 1.0), where)[0], where, "scale")
    if scale < 0:
        raise SceneError(f"{where}: 'scale' must be >= 0, got {scale}")
    if sigma_t.kind == "gridvolume" and (sigma_t.data < 0).any():
        raise SceneError(f"{where}: 'sigma_t': the grid has negative values (minimum {float(sigma_t.data.min()):g})")
    flags = {}
    for k in ("sample_emitters", "has_spectral_extinction"):
        b = deref(obj.get(k, True), where)[0]
        if not isinstance(b, (bool, np.bool_)):
            raise SceneError(f"{where}: '{k}' must be a boolean, got {b!r}")
        flags[k] = bool(b)
    return Medium(name=name, kind=t, sigma_t=sigma_t, albedo=albedo, scale=scale, phase=phase, g=g,
                  sample_emitters=flags["sample_emitters"])
