"""Mitsuba's binary ``.vol`` grid files (``gridvolume``'s ``filename``), read and written with numpy.

Layout (little endian, the format Mitsuba 0.6 introduced and Mitsuba 3's ``VolumeGrid`` reads):

======== ==========================================================================
bytes    content
======== ==========================================================================
0-2      ASCII ``VOL``
3        version, uint8 (only 3)
4-7      encoding, int32 (only 1: float32 values)
8-19     resolution x, y, z, int32 each
20-23    channels, int32 (1, 3 or 6)
24-47    bounding box, 6 float32: xmin ymin zmin xmax ymax zmax
48-      x*y*z*channels float32, C order ``data[z, y, x, channel]`` (x fastest after the channel)
======== ==========================================================================

The box is only used with ``use_grid_bbox``; by default a grid spans the unit cube of its
``to_world``, as in Mitsuba.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SceneError

__all__ = ["VolumeGridData", "read_vol", "write_vol"]

_HEADER = 48


@dataclass
class VolumeGridData:
    """A grid as stored: ``data`` (Z, Y, X, C) float32 and its file ``bbox`` (2, 3) (min row, max row)."""

    data: np.ndarray
    bbox: np.ndarray

    @property
    def resolution(self) -> tuple[int, int, int]:
        """(x, y, z) cells, Mitsuba's ``VolumeGrid.size()`` order."""
        z, y, x = self.data.shape[:3]
        return x, y, z


def read_vol(path: str | Path, where: str = "") -> VolumeGridData:
    """Read a ``.vol`` file; a SceneError names ``where`` and the file on anything malformed."""
    path = Path(path)
    pre = f"{where}: " if where else ""
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SceneError(f"{pre}volume file '{path}' cannot be read ({e.strerror})") from None
    if len(raw) < _HEADER:
        raise SceneError(f"{pre}volume file '{path}' is truncated ({len(raw)} bytes, the header alone has {_HEADER})")
    if raw[:3] != b"VOL":
        raise SceneError(f"{pre}'{path}' is not a Mitsuba volume file (it does not start with 'VOL')")
    if raw[3] != 3:
        raise SceneError(f"{pre}volume file '{path}': version {raw[3]} is not supported (only version 3)")
    encoding, nx, ny, nz, channels = (int(v) for v in np.frombuffer(raw, "<i4", 5, 4))
    if encoding != 1:
        raise SceneError(f"{pre}volume file '{path}': encoding {encoding} is not supported (only 1: float32)")
    if min(nx, ny, nz) <= 0:
        raise SceneError(f"{pre}volume file '{path}': resolution must be positive, got {nx} x {ny} x {nz}")
    if channels not in (1, 3, 6):
        raise SceneError(f"{pre}volume file '{path}': {channels} channels (Mitsuba supports 1, 3 or 6)")
    bbox = np.frombuffer(raw, "<f4", 6, 24).astype(np.float64).reshape(2, 3)
    count = nx * ny * nz * channels
    if len(raw) != _HEADER + 4 * count:
        raise SceneError(f"{pre}volume file '{path}': expected {_HEADER + 4 * count} bytes for {nx} x {ny} x {nz} x "
                         f"{channels} float32 values, the file has {len(raw)}")
    data = np.frombuffer(raw, "<f4", count, _HEADER).astype(np.float32).reshape(nz, ny, nx, channels)
    if not np.isfinite(data).all():
        raise SceneError(f"{pre}volume file '{path}' contains NaN / Inf values")
    return VolumeGridData(data=data, bbox=bbox)


def write_vol(path: str | Path, data: np.ndarray, bbox=((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))) -> Path:
    """Write ``data`` (Z, Y, X) or (Z, Y, X, C) as a version-3 float32 ``.vol`` file."""
    a = np.asarray(data, dtype="<f4")
    if a.ndim == 3:
        a = a[..., None]
    if a.ndim != 4 or a.shape[-1] not in (1, 3, 6):
        raise ValueError(f"write_vol: data must be (Z, Y, X[, C]) with C in 1, 3, 6, got shape {a.shape}")
    nz, ny, nx, c = a.shape
    head = b"VOL" + bytes([3]) + np.array([1, nx, ny, nz, c], "<i4").tobytes() \
        + np.asarray(bbox, "<f4").reshape(6).tobytes()
    path = Path(path)
    path.write_bytes(head + np.ascontiguousarray(a).tobytes())
    return path
