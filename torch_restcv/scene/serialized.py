"""Mitsuba's ``.serialized`` mesh files: a reader (the ``serialized`` shape) and a small writer (tests, tools).

The format, as documented in Mitsuba 3's ``src/shapes/serialized.cpp`` (all little endian):

=========================  ==================================================================================
uint16, uint16             file format id ``0x041C``, version 3 or 4; then a zlib (DEFLATE) stream with
uint32                     flags: 0x0001 vertex normals, 0x0002 texture coordinates, 0x0008 vertex colours,
                           0x0010 face normals, 0x1000 single / 0x2000 double precision
string (version 4 only)    the mesh name, UTF-8, NUL-terminated
uint64, uint64             vertex count V, triangle count F
arrays                     positions (V, 3); normals (V, 3); uvs (V, 2); colours (V, 3) (each only if flagged),
                           float32 or float64; then faces (F, 3) uint32 (uint64 when V > 0xFFFFFFFF)
=========================  ==================================================================================

Several meshes are concatenated, each with its own uncompressed 4-byte header and zlib stream. The file
ends with a table of the meshes' byte offsets (uint64 per mesh in version 4, uint32 in version 3) and a
uint32 mesh count; ``shape_index`` selects the mesh.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from ..errors import SceneError
from ..io.atomic import atomic_write
from .meshes import MeshData

__all__ = ["read_serialized", "write_serialized", "FORMAT_ID"]

FORMAT_ID = 0x041C
_HAS_NORMALS, _HAS_UVS, _HAS_COLORS, _FACE_NORMALS = 0x0001, 0x0002, 0x0008, 0x0010
_SINGLE, _DOUBLE = 0x1000, 0x2000


class _Reader:
    """Sequential little-endian reads from a decompressed buffer, failing with the file named."""

    def __init__(self, data: bytes, path: Path, index: int):
        self.data, self.pos, self.path, self.index = data, 0, path, index

    def take(self, n: int, what: str) -> bytes:
        if self.pos + n > len(self.data):
            raise SceneError(f"{self.path}: serialized mesh {self.index}: truncated data while reading {what} "
                             f"(needs {n} bytes at offset {self.pos}, {len(self.data) - self.pos} left)")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def array(self, dtype: str, count: int, what: str) -> np.ndarray:
        dt = np.dtype(dtype).newbyteorder("<")
        return np.frombuffer(self.take(count * dt.itemsize, what), dtype=dt).astype(dt.newbyteorder("="))


def _mesh_offset(buf: bytes, path: Path, version: int, shape_index: int) -> int:
    """Byte offset of mesh ``shape_index`` from the end-of-file table."""
    if len(buf) < 8:
        raise SceneError(f"{path}: serialized file too short for its end-of-file mesh table")
    (count,) = struct.unpack_from("<I", buf, len(buf) - 4)
    if shape_index >= count:
        raise SceneError(f"{path}: shape_index {shape_index} out of range: the file holds {count} mesh(es) "
                         f"(0..{count - 1})")
    size = 8 if version == 4 else 4
    at = len(buf) - 4 - size * (count - shape_index)
    if at < 0:
        raise SceneError(f"{path}: corrupt end-of-file mesh table ({count} meshes listed)")
    (offset,) = struct.unpack_from("<Q" if size == 8 else "<I", buf, at)
    if offset + 4 > len(buf):
        raise SceneError(f"{path}: mesh {shape_index} offset {offset} lies beyond the end of the file")
    return int(offset)


def read_serialized(path: str | Path, shape_index: int = 0) -> tuple[MeshData, bool]:
    """Read mesh ``shape_index`` of a ``.serialized`` file.

    Returns:
        ``(mesh, face_normals)``: the object-space mesh (positions (V, 3), faces (F, 3), optional normals
        and uvs as stored; vertex colours are skipped) and whether the file asks for face normals.
    Raises:
        SceneError: missing file, bad header or version, index out of range, corrupt or truncated data.
    """
    path = Path(path)
    if isinstance(shape_index, bool) or not isinstance(shape_index, (int, np.integer)) or shape_index < 0:
        raise SceneError(f"{path}: shape_index must be an integer >= 0, got {shape_index!r}")
    try:
        buf = path.read_bytes()
    except OSError as e:
        raise SceneError(f"{path}: cannot read serialized mesh ({e.strerror})") from None
    if len(buf) < 4:
        raise SceneError(f"{path}: not a serialized mesh file (too short)")
    fmt, version = struct.unpack_from("<HH", buf, 0)
    if fmt != FORMAT_ID:
        raise SceneError(f"{path}: not a serialized mesh file (format id 0x{fmt:04X}, expected 0x{FORMAT_ID:04X})")
    if version not in (3, 4):
        raise SceneError(f"{path}: unsupported serialized file version {version} (3 and 4 are supported)")
    start = 0 if shape_index == 0 else _mesh_offset(buf, path, version, int(shape_index))
    if start:
        fmt_i, version_i = struct.unpack_from("<HH", buf, start)
        if fmt_i != FORMAT_ID:
            raise SceneError(f"{path}: mesh {shape_index}: bad header at offset {start}")
        version = version_i
    dec = zlib.decompressobj()
    try:
        data = dec.decompress(buf[start + 4:])
    except zlib.error as e:
        raise SceneError(f"{path}: mesh {shape_index}: corrupt zlib data ({e})") from None
    r = _Reader(data, path, shape_index)
    (flags,) = struct.unpack("<I", r.take(4, "flags"))
    name = f"{path.name}@{shape_index}"
    if version == 4:
        end = data.find(b"\0", r.pos)
        if end < 0:
            raise SceneError(f"{path}: mesh {shape_index}: unterminated mesh name")
        stored = data[r.pos:end].decode("utf-8", errors="replace")
        name = stored or name
        r.pos = end + 1
    n_vert, n_face = struct.unpack("<QQ", r.take(16, "vertex / triangle counts"))
    real = "<f8" if flags & _DOUBLE else "<f4"
    positions = r.array(real, 3 * n_vert, "positions").reshape(-1, 3).astype(np.float64)
    normals = r.array(real, 3 * n_vert, "normals").reshape(-1, 3).astype(np.float64) if flags & _HAS_NORMALS else None
    uvs = r.array(real, 2 * n_vert, "texture coordinates").reshape(-1, 2).astype(np.float64) if flags & _HAS_UVS else None
    if flags & _HAS_COLORS:
        r.array(real, 3 * n_vert, "vertex colours")
    index = "<u8" if n_vert > 0xFFFFFFFF else "<u4"
    faces = r.array(index, 3 * n_face, "faces").reshape(-1, 3).astype(np.int64)
    if faces.size and faces.max() >= n_vert:
        raise SceneError(f"{path}: mesh {shape_index} ('{name}'): face index {int(faces.max())} >= vertex count {n_vert}")
    return MeshData(positions, faces, normals, uvs, name=name), bool(flags & _FACE_NORMALS)


def _encode(mesh: MeshData, version: int, double: bool, face_normals: bool) -> bytes:
    flags = (_DOUBLE if double else _SINGLE) | (_FACE_NORMALS if face_normals else 0)
    real = "<f8" if double else "<f4"
    parts = []
    if mesh.normals is not None:
        flags |= _HAS_NORMALS
    if mesh.uvs is not None:
        flags |= _HAS_UVS
    parts.append(struct.pack("<I", flags))
    if version == 4:
        parts.append(mesh.name.encode("utf-8") + b"\0")
    pos = np.asarray(mesh.positions, dtype=real).reshape(-1, 3)
    faces = np.asarray(mesh.faces).reshape(-1, 3)
    parts.append(struct.pack("<QQ", pos.shape[0], faces.shape[0]))
    parts.append(pos.tobytes())
    if mesh.normals is not None:
        parts.append(np.asarray(mesh.normals, dtype=real).reshape(-1, 3).tobytes())
    if mesh.uvs is not None:
        parts.append(np.asarray(mesh.uvs, dtype=real).reshape(-1, 2).tobytes())
    parts.append(faces.astype("<u8" if pos.shape[0] > 0xFFFFFFFF else "<u4").tobytes())
    return struct.pack("<HH", FORMAT_ID, version) + zlib.compress(b"".join(parts))


def write_serialized(path: str | Path, meshes: list[MeshData], version: int = 4, double: bool = False,
                     face_normals: bool = False) -> None:
    """Write ``meshes`` (positions, faces, optional normals / uvs, name) as one ``.serialized`` file,
    atomically. ``version`` 3 omits the names and uses 32-bit offsets in the end-of-file table."""
    if version not in (3, 4):
        raise ValueError(f"serialized version must be 3 or 4, got {version}")
    blobs = [_encode(m, version, double, face_normals) for m in meshes]
    offsets = np.cumsum([0] + [len(b) for b in blobs[:-1]])
    table = np.asarray(offsets, dtype="<u8" if version == 4 else "<u4").tobytes()
    data = b"".join(blobs) + table + struct.pack("<I", len(blobs))
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))
