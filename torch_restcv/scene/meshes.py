"""Triangle meshes: PLY / OBJ readers, tessellated analytic shapes, and world-space triangle soups.

Everything here reproduces Mitsuba 3's mesh semantics (``src/shapes/ply.cpp``, ``obj.cpp``,
``cube.cpp``, ``rectangle.cpp``, ``src/render/mesh.cpp``):

  * PLY: binary (little/big endian) and ASCII; ``x y z``, optional ``nx ny nz`` and ``u v`` (also named
    ``s t`` / ``texture_u texture_v``); faces from ``vertex_indices`` / ``vertex_index``. Polygons with
    more than 3 vertices are triangulated as a fan (Mitsuba itself only accepts triangles).
  * OBJ: ``v``/``vt``/``vn``/``f``; vertices are de-duplicated by their (v, vt, vn) index triple,
    polygons are fans, and ``v`` of texture coordinates is flipped (``flip_tex_coords`` defaults to true).
  * Normals: vertex normals from the file are the shading normals, transformed by the inverse transpose
    of ``to_world`` and normalised. When the file has none, smooth vertex normals are recomputed on the
    world-space positions with Mitsuba's weighting (Thürmer & Wüthrich 1998: each face normal weighted by
    the face's angle at the vertex). ``face_normals=True`` uses the geometric normal everywhere.
  * Texture coordinates: where a mesh has none, the corners get (0, 0), (1, 0), (0, 1), so interpolation
    yields the barycentrics (b1, b2), as Mitsuba reports for ``si.uv``.
  * ``flip_normals`` reverses the winding (the emitting side) and negates the shading normals.
  * Zero-area triangles are dropped (with a count in a warning); a mesh left with none is an error.
"""
from __future__ import annotations

import functools
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SceneError

__all__ = [
    "MeshData", "Triangles", "read_ply", "read_obj", "rectangle_mesh", "cube_mesh", "sphere_mesh",
    "disk_mesh", "cylinder_mesh", "recompute_vertex_normals", "build_triangles", "mesh_file_to_dict",
]

SPHERE_SUBDIVISIONS = 4  #: icosphere level of a tessellated ``sphere`` (5120 triangles), as scene_tess.xml
DISK_SEGMENTS = 256      #: triangles of a tessellated ``disk``
CYLINDER_SEGMENTS = 256  #: quads (two triangles each) around a tessellated ``cylinder``


@dataclass
class MeshData:
    """An indexed mesh in object space.

    Shapes (V vertices, F triangles):
        positions:  (V, 3) float positions.
        faces:      (F, 3) int64 vertex indices.
        normals:    (V, 3) vertex normals, or None (then recomputed, Mitsuba-style).
        uvs:        (V, 2) texture coordinates, or None.
        corner_uvs: (F, 3, 2) per-corner texture coordinates (overrides ``uvs``; for seams), or None.
        attributes: mesh attributes for ``mesh_attribute`` textures, ``{name: array}``: ``vertex_*``
            names hold (V, C), ``face_*`` names (F, C) (one row per triangle), C in {1, 3}.
    Attributes:
        name: file name (or shape kind) for messages.
        n_bad_faces: polygons with fewer than 3 vertices that were skipped while reading.
    """

    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    uvs: np.ndarray | None = None
    corner_uvs: np.ndarray | None = None
    name: str = "mesh"
    n_bad_faces: int = 0
    attributes: dict = field(default_factory=dict)


@dataclass
class Triangles:
    """A world-space triangle soup, one row per triangle (T triangles).

    Shapes:
        vertices: (T, 3, 3) float32; normals: (T, 3, 3) float32 unit shading normals; uvs: (T, 3, 2) float32;
        attributes: ``{name: (T, 3, C) float32}`` per-corner mesh attributes (face ones equal on the corners).
    Attributes:
        n_dropped: zero-area triangles removed.
    """

    vertices: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    n_dropped: int = 0
    attributes: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "long": "i8", "int64": "i8",
    "ulong": "u8", "uint64": "u8", "half": "f2", "float16": "f2",
}


@dataclass
class _PlyProp:
    name: str
    dtype: str                 # scalar type, or the item type of a list
    count_dtype: str | None    # list count type (None: scalar property)


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[_PlyProp]


def _fan(polys: list[list[int]] | np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """Fan-triangulate polygons; returns (F, 3) int64, the number of polygons with < 3 vertices and the
    (F,) source polygon of each triangle."""
    tris, src, bad = [], [], 0
    for j, p in enumerate(polys):
        if len(p) < 3:
            bad += 1
            continue
        for i in range(1, len(p) - 1):
            tris.append((p[0], p[i], p[i + 1]))
            src.append(j)
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3), bad, np.asarray(src, dtype=np.int64)


def _fan_uniform(idx: np.ndarray) -> np.ndarray:
    """Fan-triangulate (F, k) polygons that all have k >= 3 vertices (polygon j gives rows j (k - 2) ...)."""
    k = idx.shape[1]
    if k == 3:
        return idx.astype(np.int64, copy=False)
    parts = [np.stack([idx[:, 0], idx[:, i], idx[:, i + 1]], axis=1) for i in range(1, k - 1)]
    return np.stack(parts, axis=1).reshape(-1, 3).astype(np.int64)


#: Mitsuba's PLY attribute suffix families: ``{prefix}_x, _y, _z`` / ``_r, _g, _b`` / ``_0, _1, _2`` /
#: ``_1, _2, _3`` (a 4th component ``w`` / ``a`` / ``3`` / ``4`` may follow).
_SUFFIXES = ("xyzw", "rgba", "0123", "1234")


def _ply_attributes(values: dict, order: list[str], kind: str, reserved: set, path: Path) -> dict:
    """Mesh attributes of one PLY element, grouped as Mitsuba 3's ``ply`` shape does.

    ``r g b`` (or ``red green blue``) become ``{kind}_color``; consecutive properties
    ``{prefix}_{suffix}`` of one suffix family (:data:`_SUFFIXES`) become ``{kind}_{prefix}`` (the
    ``r g b`` family: ``{kind}_{prefix}_color``); a group must have 1 or 3 components (alpha is not
    kept), other properties are ignored with a warning. Values are kept as stored (integer colours are
    not rescaled, as in Mitsuba 3.9). Returns ``{name: (N, C) float64}``.
    """
    out: dict = {}
    names = [n for n in order if n not in reserved]
    for trio in (("r", "g", "b"), ("red", "green", "blue")):
        if all(c in names for c in trio):
            out[f"{kind}_color"] = np.stack([np.asarray(values[c], dtype=np.float64) for c in trio], axis=1)
            names = [n for n in names if n not in trio + ("a", "alpha")]
            break
    i = 0
    while i < len(names):
        head, _, suf = names[i].rpartition("_")
        fam = next((f for f in _SUFFIXES if head and len(suf) == 1 and suf == f[0]), None)
        if fam is None:
            warnings.warn(f"{path}: PLY {kind} property '{names[i]}' is not a mesh attribute "
                          f"('<prefix>_x|r|0|1 ...'): ignored", stacklevel=4)
            i += 1
            continue
        group = [names[i]]
        while (len(group) < 4 and i + len(group) < len(names)
               and names[i + len(group)] == f"{head}_{fam[len(group)]}"):
            group.append(names[i + len(group)])
        i += len(group)
        if len(group) not in (1, 3):
            warnings.warn(f"{path}: PLY attribute '{kind}_{head}' has {len(group)} components (1 or 3 expected): "
                          "ignored", stacklevel=4)
            continue
        name = f"{kind}_{head}" + ("_color" if fam == "rgba" else "")
        out[name] = np.stack([np.asarray(values[c], dtype=np.float64) for c in group], axis=1)
    return out


def _parse_ply_header(buf: bytes, path: Path) -> tuple[str, list[_PlyElement], int]:
    end = buf.find(b"end_header")
    if not buf.startswith(b"ply") or end < 0:
        raise SceneError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    nl = buf.find(b"\n", end)
    data_start = len(buf) if nl < 0 else nl + 1
    fmt, elements = None, []
    for raw_line in buf[:end].decode("latin-1").splitlines()[1:]:
        tok = raw_line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
                if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                    raise SceneError(f"{path}: unknown PLY format {fmt!r}")
            elif tok[0] == "element":
                elements.append(_PlyElement(tok[1], int(tok[2]), []))
            elif tok[0] == "property":
                if not elements:
                    raise SceneError(f"{path}: PLY 'property' before any 'element'")
                if tok[1] == "list":
                    elements[-1].props.append(_PlyProp(tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
                else:
                    elements[-1].props.append(_PlyProp(tok[2], _PLY_TYPES[tok[1]], None))
            else:
                raise SceneError(f"{path}: unknown PLY header line {raw_line.strip()!r}")
        except (IndexError, KeyError, ValueError) as e:
            raise SceneError(f"{path}: invalid PLY header line {raw_line.strip()!r} ({e})") from None
    if fmt is None:
        raise SceneError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, data_start


def _read_binary_element(buf: memoryview, off: int, el: _PlyElement, bo: str, path: Path):
    """Returns ({name: array (N,) or list-of-arrays (N, k) / list}, new offset)."""
    has_list = any(p.count_dtype for p in el.props)
    if not has_list:
        dt = np.dtype([(p.name, bo + p.dtype) for p in el.props])
        need = dt.itemsize * el.count
        if off + need > len(buf):
            raise SceneError(f"{path}: PLY file is truncated in element '{el.name}'")
        rec = np.frombuffer(buf, dtype=dt, count=el.count, offset=off)
        return {p.name: rec[p.name] for p in el.props}, off + need
    if el.count == 0:
        return {p.name: np.zeros((0, 3)) if p.count_dtype else np.zeros(0) for p in el.props}, off
    # Fast path: every list of the element has the length found in the first record.
    lens, pos = [], off
    try:
        for p in el.props:
            if p.count_dtype:
                n = int(np.frombuffer(buf, dtype=bo + p.count_dtype, count=1, offset=pos)[0])
                lens.append(n)
                pos += np.dtype(p.count_dtype).itemsize + n * np.dtype(p.dtype).itemsize
            else:
                pos += np.dtype(p.dtype).itemsize
    except ValueError:
        raise SceneError(f"{path}: PLY file is truncated in element '{el.name}'") from None
    fields, li = [], 0
    for p in el.props:
        if p.count_dtype:
            fields.append((p.name + "#n", bo + p.count_dtype))
            fields.append((p.name, bo + p.dtype, (lens[li],)))
            li += 1
        else:
            fields.append((p.name, bo + p.dtype))
    dt = np.dtype(fields)
    if off + dt.itemsize * el.count <= len(buf):
        rec = np.frombuffer(buf, dtype=dt, count=el.count, offset=off)
        li = 0
        uniform = True
        for p in el.props:
            if p.count_dtype:
                uniform &= bool((rec[p.name + "#n"] == lens[li]).all())
                li += 1
        if uniform:
            return {p.name: rec[p.name] for p in el.props}, off + dt.itemsize * el.count
    # Slow path: variable-length lists, walk record by record.
    out: dict[str, list] = {p.name: [] for p in el.props}
    codes = {t: struct.Struct(("<" if bo == "<" else ">") + np.dtype(t).char) for p in el.props
             for t in ([p.dtype] + ([p.count_dtype] if p.count_dtype else []))}
    try:
        for _ in range(el.count):
            for p in el.props:
                if p.count_dtype:
                    cs = codes[p.count_dtype]
                    n = cs.unpack_from(buf, off)[0]
                    off += cs.size
                    isz = np.dtype(p.dtype).itemsize
                    out[p.name].append(np.frombuffer(buf, dtype=bo + p.dtype, count=n, offset=off))
                    off += n * isz
                else:
                    s = codes[p.dtype]
                    out[p.name].append(s.unpack_from(buf, off)[0])
                    off += s.size
    except (struct.error, ValueError):
        raise SceneError(f"{path}: PLY file is truncated in element '{el.name}'") from None
    return out, off


def _read_ascii_elements(text: str, elements: list[_PlyElement], path: Path) -> dict[str, dict]:
    tok = text.split()
    pos, result = 0, {}
    try:
        for el in elements:
            if not any(p.count_dtype for p in el.props):
                k = len(el.props)
                arr = np.asarray(tok[pos:pos + k * el.count], dtype=np.float64).reshape(el.count, k)
                pos += k * el.count
                result[el.name] = {p.name: arr[:, i] for i, p in enumerate(el.props)}
                continue
            out: dict[str, list] = {p.name: [] for p in el.props}
            for _ in range(el.count):
                for p in el.props:
                    if p.count_dtype:
                        n = int(tok[pos])
                        out[p.name].append([int(float(t)) for t in tok[pos + 1:pos + 1 + n]])
                        pos += 1 + n
                    else:
                        out[p.name].append(float(tok[pos]))
                        pos += 1
            result[el.name] = out
    except (IndexError, ValueError) as e:
        raise SceneError(f"{path}: malformed ASCII PLY data ({e})") from None
    return result


def read_ply(path: str | Path) -> MeshData:
    """Read a PLY triangle (or polygon) mesh; see the module docstring for the accepted layout."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise SceneError(f"{path}: cannot read PLY file ({e.strerror})") from None
    fmt, elements, start = _parse_ply_header(raw, path)
    if fmt == "ascii":
        data = _read_ascii_elements(raw[start:].decode("latin-1"), elements, path)
    else:
        bo = "<" if fmt == "binary_little_endian" else ">"
        mv, off, data = memoryview(raw), start, {}
        for el in elements:
            data[el.name], off = _read_binary_element(mv, off, el, bo, path)
    if "vertex" not in data:
        raise SceneError(f"{path}: PLY file has no 'vertex' element")
    v = data["vertex"]
    if not {"x", "y", "z"} <= set(v):
        raise SceneError(f"{path}: PLY vertex element lacks x/y/z properties")
    positions = np.stack([np.asarray(v[c], dtype=np.float64) for c in "xyz"], axis=1)
    normals = None
    if {"nx", "ny", "nz"} <= set(v):
        normals = np.stack([np.asarray(v[c], dtype=np.float64) for c in ("nx", "ny", "nz")], axis=1)
    uvs = None
    for un, vn in (("u", "v"), ("texture_u", "texture_v"), ("s", "t"), ("texture_s", "texture_t")):
        if un in v and vn in v:
            uvs = np.stack([np.asarray(v[un], dtype=np.float64), np.asarray(v[vn], dtype=np.float64)], axis=1)
            break
    order = {el.name: [p.name for p in el.props if p.count_dtype is None] for el in elements}
    reserved = {"x", "y", "z", "nx", "ny", "nz", "u", "v", "texture_u", "texture_v", "s", "t", "texture_s",
                "texture_t"}
    attributes = _ply_attributes(v, order["vertex"], "vertex", reserved, path)
    faces, bad = np.zeros((0, 3), dtype=np.int64), 0
    if "face" in data:
        f = data["face"]
        key = "vertex_indices" if "vertex_indices" in f else "vertex_index" if "vertex_index" in f else None
        if key is None:
            raise SceneError(f"{path}: PLY face element has no vertex_indices/vertex_index list")
        idx = f[key]
        src = None
        if isinstance(idx, np.ndarray) and idx.ndim == 2:
            if idx.shape[1] >= 3:
                faces = _fan_uniform(idx)
                src = np.repeat(np.arange(idx.shape[0]), idx.shape[1] - 2)
            else:
                bad = idx.shape[0]
        else:
            faces, bad, src = _fan([np.asarray(p, dtype=np.int64) for p in idx])
        if src is not None:
            face_attrs = _ply_attributes(f, order["face"], "face", set(), path)
            attributes.update({k: a[src] for k, a in face_attrs.items()})
    return MeshData(positions, faces, normals, uvs, name=path.name, n_bad_faces=bad, attributes=attributes)


# --------------------------------------------------------------------------------------------------
# OBJ
# --------------------------------------------------------------------------------------------------

def read_obj(path: str | Path, flip_tex_coords: bool = True) -> MeshData:
    """Read a Wavefront OBJ mesh (geometry only) with Mitsuba's vertex de-duplication and fan triangulation."""
    path = Path(path)
    try:
        text = path.read_text(encoding="latin-1")
    except OSError as e:
        raise SceneError(f"{path}: cannot read OBJ file ({e.strerror})") from None
    pos, tex, nrm = [], [], []
    vmap: dict[tuple[int, int, int], int] = {}
    keys: list[tuple[int, int, int]] = []
    polys: list[list[int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        head = parts[0]
        try:
            if head == "v":
                pos.append((float(parts[1]), float(parts[2]), float(parts[3])))
            elif head == "vn":
                nrm.append((float(parts[1]), float(parts[2]), float(parts[3])))
            elif head == "vt":
                u = float(parts[1])
                w = float(parts[2]) if len(parts) > 2 else 0.0
                tex.append((u, 1.0 - w if flip_tex_coords else w))
            elif head == "f":
                poly = []
                for t in parts[1:]:
                    ids = t.split("/")
                    vi = int(ids[0])
                    ti = int(ids[1]) if len(ids) > 1 and ids[1] else 0
                    ni = int(ids[2]) if len(ids) > 2 and ids[2] else 0
                    # Negative (relative) indices are an OBJ feature Mitsuba lacks; resolve them anyway.
                    vi = vi + len(pos) + 1 if vi < 0 else vi
                    ti = ti + len(tex) + 1 if ti < 0 else ti
                    ni = ni + len(nrm) + 1 if ni < 0 else ni
                    if not 1 <= vi <= len(pos) or ti > len(tex) or ni > len(nrm):
                        raise SceneError(f"{path}: line {lineno}: face refers to a missing vertex/uv/normal ({t})")
                    key = (vi, ti, ni)
                    j = vmap.get(key)
                    if j is None:
                        j = vmap[key] = len(keys)
                        keys.append(key)
                    poly.append(j)
                polys.append(poly)
        except (IndexError, ValueError):
            raise SceneError(f"{path}: line {lineno}: could not parse {line.strip()!r}") from None
    faces, bad, _ = _fan(polys)
    k = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
    P = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
    positions = P[k[:, 0] - 1] if len(k) else np.zeros((0, 3))
    uvs = normals = None
    if tex and len(k):
        T = np.vstack([np.zeros((1, 2)), np.asarray(tex, dtype=np.float64)])
        uvs = T[k[:, 1]]
    if nrm and len(k):
        N = np.vstack([np.zeros((1, 3)), np.asarray(nrm, dtype=np.float64)])
        normals = N[k[:, 2]]  # vertices without a normal get 0 and are repaired in build_triangles
    return MeshData(positions, faces, normals, uvs, name=path.name, n_bad_faces=bad)


# --------------------------------------------------------------------------------------------------
# Analytic shapes, tessellated
# --------------------------------------------------------------------------------------------------

def rectangle_mesh() -> MeshData:
    """Mitsuba's ``rectangle``: [-1, 1]^2 at z = 0, normal +z, uv = ((x + 1) / 2, (y + 1) / 2)."""
    p = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64)
    return MeshData(p, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64),
                    normals=np.tile([0.0, 0.0, 1.0], (4, 1)), uvs=(p[:, :2] + 1) / 2, name="rectangle")


def cube_mesh() -> MeshData:
    """Mitsuba's ``cube``: [-1, 1]^3 as 12 triangles, 24 vertices with outward face normals, each face
    mapped onto [0, 1]^2 (same vertex order, winding and uvs as ``src/shapes/cube.cpp``)."""
    # Per face: outward normal and its 4 corners, ordered so the triangles (0,1,2), (3,0,2) wind outwards.
    faces = [
        ((0, -1, 0), [(1, -1, -1), (1, -1, 1), (-1, -1, 1), (-1, -1, -1)]),
        ((0, 1, 0), [(1, 1, -1), (-1, 1, -1), (-1, 1, 1), (1, 1, 1)]),
        ((1, 0, 0), [(1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1)]),
        ((0, 0, 1), [(1, -1, 1), (1, 1, 1), (-1, 1, 1), (-1, -1, 1)]),
        ((-1, 0, 0), [(-1, -1, 1), (-1, 1, 1), (-1, 1, -1), (-1, -1, -1)]),
        ((0, 0, -1), [(1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1)]),
    ]
    p = np.array([c for _, cs in faces for c in cs], dtype=np.float64)
    n = np.repeat(np.array([f[0] for f in faces], dtype=np.float64), 4, axis=0)
    uv = np.tile(np.array([[0, 1], [1, 1], [1, 0], [0, 0]], dtype=np.float64), (6, 1))
    tri = np.concatenate([np.array([[0, 1, 2], [3, 0, 2]]) + 4 * i for i in range(6)]).astype(np.int64)
    return MeshData(p, tri, normals=n, uvs=uv, name="cube")


@functools.lru_cache(maxsize=4)
def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(ico.vertices, dtype=np.float64)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    return v, np.asarray(ico.faces, dtype=np.int64)


def _sphere_corner_uvs(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Mitsuba's sphere parameterisation u = phi / 2pi, v = theta / pi per corner, with the seam and
    the poles fixed so that each triangle interpolates a continuous range."""
    c = v[f]                                                    # (F, 3, 3)
    u = np.mod(np.arctan2(c[..., 1], c[..., 0]) / (2 * np.pi), 1.0)
    w = np.arccos(np.clip(c[..., 2], -1.0, 1.0)) / np.pi
    pole = np.hypot(c[..., 0], c[..., 1]) < 1e-9
    seam = (np.where(pole, -np.inf, u).max(axis=1) - np.where(pole, np.inf, u).min(axis=1)) > 0.5
    u = np.where(seam[:, None] & (u < 0.5) & ~pole, u + 1.0, u)
    if pole.any():
        others = np.where(pole, 0.0, u).sum(axis=1) / np.maximum((~pole).sum(axis=1), 1)
        u = np.where(pole, others[:, None], u)
    return np.stack([u, w], axis=-1)


def sphere_mesh(subdivisions: int = SPHERE_SUBDIVISIONS) -> MeshData:
    """Unit sphere as an icosphere (5120 triangles at level 4) with analytic normals (= positions)."""
    v, f = _icosphere(subdivisions)
    return MeshData(v.copy(), f.copy(), normals=v.copy(), corner_uvs=_sphere_corner_uvs(v, f), name="sphere")


def disk_mesh(segments: int = DISK_SEGMENTS) -> MeshData:
    """Mitsuba's ``disk``: unit disk at z = 0, normal +z, uv = (r, phi / 2pi), as a fan of ``segments``."""
    phi = 2 * np.pi * np.arange(segments) / segments
    p = np.vstack([[0.0, 0.0, 0.0], np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)])
    k = np.arange(segments)
    f = np.stack([np.zeros_like(k), 1 + k, 1 + (k + 1) % segments], axis=1).astype(np.int64)
    v0, v1 = k / segments, (k + 1) / segments
    cuv = np.stack([np.stack([np.zeros(segments), (v0 + v1) / 2], 1), np.stack([np.ones(segments), v0], 1),
                    np.stack([np.ones(segments), v1], 1)], axis=1)
    return MeshData(p, f, normals=np.tile([0.0, 0.0, 1.0], (segments + 1, 1)), corner_uvs=cuv, name="disk")


def cylinder_mesh(segments: int = CYLINDER_SEGMENTS) -> MeshData:
    """Mitsuba's ``cylinder`` in its local frame: the open tube of radius 1 around +z from z = 0 to 1 (no
    caps), outward normals (x, y, 0), uv = (phi / 2pi, z), as ``segments`` quads. Every corner of the
    seam quad gets its own uv (u = 1 on the far side), so the texture does not wrap backwards."""
    phi = 2 * np.pi * np.arange(segments + 1) / segments          # ring with a duplicated seam column
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    p = np.vstack([ring, ring + [0.0, 0.0, 1.0]])
    k = np.arange(segments)
    lo0, lo1, hi0, hi1 = k, k + 1, k + segments + 1, k + segments + 2
    # Counter-clockwise seen from outside: the winding normal points away from the axis.
    f = np.concatenate([np.stack([lo0, lo1, hi1], 1), np.stack([lo0, hi1, hi0], 1)]).astype(np.int64)
    u = np.concatenate([phi, phi]) / (2 * np.pi)
    uv = np.stack([u, np.concatenate([np.zeros(segments + 1), np.ones(segments + 1)])], axis=1)
    return MeshData(p, f, normals=np.vstack([ring, ring]), corner_uvs=uv[f], name="cylinder")


# --------------------------------------------------------------------------------------------------
# World-space triangles
# --------------------------------------------------------------------------------------------------

def _unit_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit vectors, accurate near 0 and pi (the half-chord form)."""
    dot = (a * b).sum(-1)
    return np.where(dot < 0, np.pi - 2 * np.arcsin(np.clip(np.linalg.norm(a + b, axis=-1) / 2, 0, 1)),
                    2 * np.arcsin(np.clip(np.linalg.norm(a - b, axis=-1) / 2, 0, 1)))


def _normalize(x: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return x / np.linalg.norm(x, axis=-1, keepdims=True)


def recompute_vertex_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth vertex normals, Mitsuba's ``Mesh::recompute_vertex_normals``: the sum over incident
    non-degenerate faces of (unit face normal x face angle at the vertex), normalised.

    Args: positions (V, 3), faces (F, 3). Returns (V, 3) float64; rows of unreferenced or only
    degenerate-adjacent vertices are NaN (callers substitute the face normal).
    """
    V = positions.shape[0]
    c = positions[faces]                                          # (F, 3, 3)
    n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    ok = (n * n).sum(-1) > 0
    c, n, fi = c[ok], _normalize(n[ok]), faces[ok]
    # Angle at corner j between the edges towards the two other corners.
    ang = np.stack([
        _unit_angle(_normalize(c[:, (j + 1) % 3] - c[:, j]), _normalize(c[:, (j + 2) % 3] - c[:, j]))
        for j in range(3)], axis=1)                               # (F, 3)
    acc = np.zeros((V, 3))
    idx = fi.reshape(-1)
    for k in range(3):
        acc[:, k] = np.bincount(idx, weights=(n[:, None, k] * ang).reshape(-1), minlength=V)
    return _normalize(acc)


def _transform(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


def build_triangles(mesh: MeshData, to_world: np.ndarray, *, where: str, face_normals: bool = False,
                    flip_normals: bool = False, analytic: bool = False) -> Triangles:
    """World-space triangles of ``mesh`` under ``to_world`` (4, 4), with Mitsuba's normal semantics.

    Args:
        where: the element, for messages (e.g. ``scene.xml: line 40: <shape type="ply">``).
        analytic: the mesh tessellates an analytic shape (rectangle, disk, sphere), whose emitting side is
            the transformed analytic normal even under a mirroring ``to_world``.
    Returns:
        The triangles; possibly none, when every triangle of the mesh has zero area (the caller warns).
    Raises:
        SceneError: an empty mesh (no faces at all), NaN/Inf positions, or indices out of range.
    """
    m = np.asarray(to_world, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    nv = mesh.positions.shape[0]
    if faces.size and (faces.min() < 0 or faces.max() >= nv):
        raise SceneError(f"{where}: mesh '{mesh.name}' has face indices outside [0, {nv})")
    if faces.shape[0] == 0:
        raise SceneError(f"{where}: empty mesh '{mesh.name}' (no triangles)")
    P = _transform(m, np.asarray(mesh.positions, dtype=np.float64)).astype(np.float32)
    if not np.isfinite(P).all():
        raise SceneError(f"{where}: mesh '{mesh.name}' contains NaN/Inf vertex positions")
    tri = P[faces]                                                # (T, 3, 3) float32
    geo = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # float32, as a renderer computes it
    geo64 = np.cross((tri[:, 1] - tri[:, 0]).astype(np.float64), (tri[:, 2] - tri[:, 0]).astype(np.float64))
    keep = (np.abs(geo).max(axis=1) > 0) & (np.abs(geo64).max(axis=1) > 0) & np.isfinite(geo).all(axis=1)
    geo_n = _normalize(geo.astype(np.float64))

    # Shading normals, per corner.
    if face_normals:
        cn = np.repeat(geo_n[:, None, :], 3, axis=1)
    else:
        if mesh.normals is not None:
            inv_t = np.linalg.inv(m[:3, :3]).T
            N = _normalize(np.asarray(mesh.normals, dtype=np.float64) @ inv_t.T)
        else:
            N = recompute_vertex_normals(P.astype(np.float64), faces)
        cn = N[faces]
        bad = ~np.isfinite(cn).all(axis=-1) | (np.abs(cn).max(axis=-1) == 0)
        if bad.any():
            cn = np.where(bad[..., None], geo_n[:, None, :], cn)

    # Texture coordinates, per corner.
    if mesh.corner_uvs is not None:
        cuv = np.asarray(mesh.corner_uvs, dtype=np.float64)
    elif mesh.uvs is not None:
        cuv = np.asarray(mesh.uvs, dtype=np.float64)[faces]
    else:
        cuv = np.broadcast_to(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), (faces.shape[0], 3, 2))

    # Mesh attributes, per corner (vertex ones interpolate, face ones are constant on the triangle).
    attrs = {}
    for name, a in mesh.attributes.items():
        a = np.asarray(a, dtype=np.float64)
        attrs[name] = a[faces] if name.startswith("vertex_") else np.repeat(a[:, None, :], 3, axis=1)

    # Emitting side: analytic shapes keep their transformed analytic normal's side.
    swap = flip_normals ^ (analytic and np.linalg.det(m[:3, :3]) < 0)
    if swap:
        order = [0, 2, 1]
        tri, cn, cuv = tri[:, order], cn[:, order], cuv[:, order]
        attrs = {k: a[:, order] for k, a in attrs.items()}
    if flip_normals:
        cn = -cn

    n_drop = int((~keep).sum())
    if n_drop:
        tri, cn, cuv = tri[keep], cn[keep], cuv[keep]
        attrs = {k: a[keep] for k, a in attrs.items()}
    return Triangles(np.ascontiguousarray(tri, dtype=np.float32), np.ascontiguousarray(cn, dtype=np.float32),
                     np.ascontiguousarray(cuv, dtype=np.float32), n_drop + mesh.n_bad_faces,
                     {k: np.ascontiguousarray(a, dtype=np.float32) for k, a in attrs.items()})


# --------------------------------------------------------------------------------------------------
# Whole mesh files (trimesh) as scene dicts
# --------------------------------------------------------------------------------------------------

def _trimesh_material(geo, double_sided_default: bool) -> tuple[dict, np.ndarray | None]:
    """(BSDF dict, emitted radiance or None) of a trimesh geometry's material: glTF base colour factor x
    base colour texture (sRGB-decoded) -> diffuse reflectance; emissiveFactor -> an area emitter."""
    from .textures import srgb_to_linear

    visual = getattr(geo, "visual", None)
    mat = getattr(visual, "material", None)
    if mat is None:
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}, None
    if hasattr(mat, "to_pbr") and not hasattr(mat, "baseColorFactor"):
        mat = mat.to_pbr()
    factor = getattr(mat, "baseColorFactor", None)
    factor = np.ones(3) if factor is None else np.asarray(factor, dtype=np.float64).reshape(-1)[:3]
    if factor.max() > 1.0:  # trimesh stores colours as uint8
        factor = factor / 255.0
    refl: dict = {"type": "rgb", "value": factor.tolist()}
    tex = getattr(mat, "baseColorTexture", None)
    if tex is not None and getattr(visual, "uv", None) is not None:
        img = np.asarray(tex.convert("RGB"), dtype=np.float64) / 255.0
        refl = {"type": "bitmap", "data": (srgb_to_linear(img) * factor).astype(np.float32),
                "filter_type": "bilinear", "wrap_mode": "repeat", "filename": f"<{getattr(mat, 'name', 'texture')}>"}
    bsdf = {"type": "diffuse", "reflectance": refl}
    double = getattr(mat, "doubleSided", None)
    if double if double is not None else double_sided_default:
        bsdf = {"type": "twosided", "bsdf": bsdf}
    emissive = getattr(mat, "emissiveFactor", None)
    rad = None
    if emissive is not None and np.asarray(emissive, dtype=np.float64).max() > 0:
        rad = np.asarray(emissive, dtype=np.float64).reshape(-1)[:3]
    return bsdf, rad


def mesh_file_to_dict(path: str | Path) -> dict:
    """A mesh file as a scene dict: one shape per mesh node, materials from the file, the file's camera if it
    has one (else a camera looking at the bounding box along -z), and a white ``constant`` environment of
    radiance 1 when nothing in the file emits.

    ``.ply`` uses :func:`read_ply` (Mitsuba semantics); ``.obj .glb .gltf .stl .off`` go through trimesh.
    Texture coordinates are converted to Mitsuba's convention (v = 0 at the image's top row).
    """
    path = Path(path)
    scene: dict = {"type": "scene"}
    if path.suffix.lower() == ".ply":
        scene[path.stem] = {"type": "ply", "filename": str(path.resolve())}
        bounds = _bounds_of(read_ply(path).positions)
        emissive = False
    else:
        import trimesh

        try:
            ts = trimesh.load(str(path), force="scene", process=False)
        except Exception as e:  # noqa: BLE001 - any reader failure is a bad input file
            raise SceneError(f"{path}: trimesh could not read the file: {e}") from None
        double_default = path.suffix.lower() not in (".glb", ".gltf")
        emissive, pts = False, []
        for node in ts.graph.nodes_geometry:
            T, gname = ts.graph[node]
            geo = ts.geometry[gname]
            if not isinstance(geo, trimesh.Trimesh):
                warnings.warn(f"{path}: skipping non-triangle geometry '{gname}' ({type(geo).__name__})", stacklevel=3)
                continue
            normals = None
            if "vertex_normals" in geo._cache:  # normals stored in the file (trimesh caches them on load)
                normals = np.asarray(geo.vertex_normals, dtype=np.float64)
            uv = getattr(geo.visual, "uv", None)
            uvs = None if uv is None else np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float64)
            bsdf, rad = _trimesh_material(geo, double_default)
            shape = {"type": "mesh", "name": f"{path.name}:{gname}", "vertices": np.asarray(geo.vertices, dtype=np.float64),
                     "faces": np.asarray(geo.faces, dtype=np.int64), "normals": normals, "uvs": uvs,
                     "to_world": np.asarray(T, dtype=np.float64).tolist(), "bsdf": bsdf}
            if rad is not None:
                shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": rad.tolist()}}
                emissive = True
            key = str(node)
            while key in scene:
                key += "_"
            scene[key] = shape
            pts.append(_transform(np.asarray(T, dtype=np.float64), np.asarray(geo.vertices, dtype=np.float64)))
        if not pts:
            raise SceneError(f"{path}: empty mesh (no triangle geometry in the file)")
        bounds = _bounds_of(np.concatenate(pts))
        if ts.has_camera:
            cam = ts.camera
            m = np.asarray(ts.camera_transform, dtype=np.float64) @ np.diag([-1.0, 1.0, -1.0, 1.0])  # GL -> Mitsuba
            fx, fy = (float(f) for f in cam.fov)
            aspect = np.tan(np.radians(fx) / 2) / np.tan(np.radians(fy) / 2)
            scene["camera"] = {"type": "perspective", "fov": fy, "fov_axis": "y", "to_world": m.tolist(),
                               "film": {"type": "hdrfilm", "width": max(1, int(round(256 * aspect))), "height": 256,
                                        "rfilter": {"type": "box"}}}
    if "camera" not in scene:
        from .transforms import look_at

        lo, hi = bounds
        c, ext = (lo + hi) / 2, hi - lo
        dist = max(float(np.linalg.norm(ext)), 1e-6) / (2 * np.tan(np.radians(45.0 / 2)))
        scene["camera"] = {"type": "perspective", "fov": 45.0, "fov_axis": "smaller",
                           "to_world": look_at(c + [0.0, 0.0, ext[2] / 2 + dist], c, [0.0, 1.0, 0.0]).tolist(),
                           "film": {"type": "hdrfilm", "width": 256, "height": 256, "rfilter": {"type": "box"}}}
    if not emissive:
        scene["environment"] = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
    return scene


def _bounds_of(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    if p.size == 0 or not np.isfinite(p).all():
        return np.zeros(3), np.ones(3)
    return p.min(0), p.max(0)
