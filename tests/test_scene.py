"""Scene loaders: the shared scenes, Mitsuba parity, meshes, transforms, textures, YAML, dicts, trimesh files."""
from __future__ import annotations

import re
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings

from hypothesis import strategies as st

from torch_restcv.errors import SceneError
from torch_restcv.scene import CORNELL_VARIANTS, Scene, cornell_box, cornell_box_dict, load_scene
from torch_restcv.scene import meshes as M
from torch_restcv.scene.mitsuba import xml_to_dict
from torch_restcv.scene.textures import read_image, srgb_to_linear
from torch_restcv.scene.transforms import look_at, rotate, scale, translate
from torch_restcv.scene.yaml_scene import yaml_to_dict
from torch_restcv.testing.checkout import REQUIRE_SHARED_SCENES, SHARED_SCENES as SHARED, missing_shared

SCENE_FILES = [
    ("cornell-box", "scene.xml"), ("veach-mis", "scene.xml"), ("veach-mis", "scene_tess.xml"),
    ("veach-mis-colorized", "scene.xml"), ("veach-mis-colorized", "scene_tess.xml"),
    ("veach-ajar", "scene.xml"), ("staircase", "scene.xml"), ("bathroom", "scene.xml"),
]
# Skipped without the shared scenes, unless they are required
# (torch_restcv.testing.checkout.REQUIRE_SHARED_SCENES): then the tests run and fail in the ``shared_scenes`` fixture.
needs_shared = pytest.mark.skipif(not (SHARED / "MANIFEST.md").is_file() and not REQUIRE_SHARED_SCENES,
                                  reason=f"shared test scenes not found at {SHARED}")


def write_ply(path: Path, verts, faces, normals=None, uvs=None) -> Path:
    """Binary little-endian PLY: float x y z [nx ny nz] [u v], ``list uchar int vertex_indices``."""
    verts = np.asarray(verts, dtype=np.float32)
    cols, props = [verts], ["x", "y", "z"]
    if normals is not None:
        cols.append(np.asarray(normals, dtype=np.float32))
        props += ["nx", "ny", "nz"]
    if uvs is not None:
        cols.append(np.asarray(uvs, dtype=np.float32))
        props += ["u", "v"]
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(verts)}"]
    head += [f"property float {p}" for p in props]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    body = np.concatenate(cols, axis=1).astype("<f4").tobytes()
    for f in faces:
        body += bytes([len(f)]) + np.asarray(f, dtype="<i4").tobytes()
    path.write_bytes(("\n".join(head) + "\n").encode() + body)
    return path


def tri_area(scene: Scene) -> np.ndarray:
    v = scene.vertices.double().numpy()
    return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def manifest() -> dict[str, dict]:
    out, cur = {}, None
    for line in (SHARED / "MANIFEST.md").read_text().splitlines():
        if line.startswith("## "):
            cur = out.setdefault(line[3:].strip(), {})
        elif cur is not None and "triangles (instanced):" in line:
            cur["triangles"] = int(re.search(r"instanced\): (\d+)", line).group(1))
        elif cur is not None and line.startswith("- camera:"):
            w, h = re.search(r"(\d+)x(\d+)", line).groups()
            cur["res"] = (int(w), int(h))
            cur["max_depth"] = int(re.search(r"max_depth (\d+)", line).group(1))
    return out


@pytest.fixture(scope="module")
def shared_scenes():
    """All shared scene files, loaded once: {(dir, file): (scene, seconds, warning messages)}."""
    if not (SHARED / "MANIFEST.md").is_file():
        missing_shared("the shared test scenes")
    out = {}
    for d, f in SCENE_FILES:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            t = time.perf_counter()
            sc = load_scene(SHARED / d / f)
            out[(d, f)] = (sc, time.perf_counter() - t, [str(x.message) for x in w])
    return out


# ------------------------------------------------------------------------------------------------
# Shared scenes
# ------------------------------------------------------------------------------------------------

@needs_shared
@pytest.mark.parametrize("d,f", SCENE_FILES)
def test_shared_scene_loads(shared_scenes, d, f):
    sc, seconds, msgs = shared_scenes[(d, f)]
    info = manifest()[d]
    dropped = sum(int(m) for msg in msgs for m in re.findall(r"dropped (\d+) degenerate", msg))
    assert sc.num_triangles + dropped == info["triangles"]
    assert dropped <= 0.001 * info["triangles"]
    feats = sc.features()
    assert feats.num_emissive_triangles > 0
    assert (sc.camera.width, sc.camera.height) == info["res"]
    assert sc.max_depth == info["max_depth"]
    assert sc.spp == 64
    assert all(not m.startswith("ignoring") for m in msgs) and len(msgs) <= 1, msgs
    # Layout and dtypes of the Scene.
    T = sc.num_triangles
    assert sc.vertices.shape == (T, 3, 3) and sc.normals.shape == (T, 3, 3) and sc.uvs.shape == (T, 3, 2)
    assert sc.vertices.dtype == torch.float32 and sc.material_id.dtype == torch.int64
    assert sc.emission.shape == (T, 3) and sc.shape_id.shape == (T,)
    assert int(sc.material_id.max()) < len(sc.materials) == len(sc.material_names)
    assert torch.isfinite(sc.vertices).all() and torch.isfinite(sc.normals).all()
    assert torch.allclose(sc.normals.norm(dim=-1), torch.ones(T, 3), atol=1e-4)
    assert (tri_area(sc) > 0).all()
    assert all("'ref'" not in repr(m) for m in sc.materials)


@needs_shared
@pytest.mark.parametrize("d", ["veach-mis", "veach-mis-colorized"])
def test_tessellated_spheres_match_scene_tess(shared_scenes, d):
    """scene.xml (analytic spheres, tessellated by us) and scene_tess.xml (icosphere4.ply) agree."""
    a, _, _ = shared_scenes[(d, "scene.xml")]
    b, _, _ = shared_scenes[(d, "scene_tess.xml")]
    assert a.num_triangles == b.num_triangles
    ea, eb = a.emission.amax(1) > 0, b.emission.amax(1) > 0
    assert int(ea.sum()) == int(eb.sum())
    power_a = (torch.from_numpy(tri_area(a))[:, None] * a.emission.double()).sum(0)
    power_b = (torch.from_numpy(tri_area(b))[:, None] * b.emission.double()).sum(0)
    assert torch.allclose(power_a, power_b, rtol=1e-5)
    key = lambda s, m: np.sort(np.round(s.vertices[m].reshape(-1, 3).numpy(), 4), axis=0)  # noqa: E731
    assert np.allclose(key(a, ea), key(b, eb), atol=2e-4)
    # Smooth normals on the spheres: ours are analytic, the PLY's are the normalised positions.
    na = np.sort(np.round(a.normals[ea].reshape(-1, 3).numpy(), 3), axis=0)
    nb = np.sort(np.round(b.normals[eb].reshape(-1, 3).numpy(), 3), axis=0)
    assert np.allclose(na, nb, atol=2e-3)


@needs_shared
@pytest.mark.parametrize("d,f", [("cornell-box", "scene.xml"), ("veach-mis", "scene.xml"), ("veach-mis", "scene_tess.xml")])
def test_matches_mitsuba(shared_scenes, d, f):
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    ms = mi.load_file(str(SHARED / d / f))
    sc, _, _ = shared_scenes[(d, f)]
    area_mi = sum(float(s.surface_area()) for s in ms.shapes())
    # Analytic spheres are tessellated (icosphere, 5120 triangles): ~1e-5 of veach-mis's total area.
    assert tri_area(sc).sum() == pytest.approx(area_mi, rel=1e-4 if f == "scene.xml" and d != "cornell-box" else 1e-6)
    emitting_shapes = torch.unique(sc.shape_id[sc.emission.amax(1) > 0]).numel()
    assert emitting_shapes == len(ms.emitters())
    world = np.array(ms.sensors()[0].world_transform().matrix)
    assert np.allclose(sc.camera.to_world.numpy(), world, atol=1e-5)
    assert sc.camera.to_world.dtype == torch.float64


@needs_shared
def test_xml_dict_round_trip_and_mitsuba_load_dict():
    """The XML converter's dict loads to the same Scene, and Mitsuba's load_dict accepts it too."""
    path = SHARED / "cornell-box" / "scene.xml"
    d = xml_to_dict(path, resx=32, resy=16)
    a, b = load_scene(path, resx=32, resy=16), load_scene(d)
    for name in ("vertices", "normals", "uvs", "material_id", "emission", "shape_id"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.material_names == b.material_names and (b.camera.width, b.camera.height) == (32, 16)
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")

    def to_mi(x):
        if isinstance(x, dict):
            return {k: (mi.ScalarTransform4f(np.array(v)) if k == "to_world" else to_mi(v)) for k, v in x.items()}
        return x

    ms = mi.load_dict(to_mi(d))
    assert sum(float(s.surface_area()) for s in ms.shapes()) == pytest.approx(tri_area(a).sum(), rel=1e-6)
    assert tuple(ms.sensors()[0].film().size()) == (32, 16)


# ------------------------------------------------------------------------------------------------
# Built-in scenes and dicts
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("variant", CORNELL_VARIANTS)
def test_cornell_box_builtin(variant):
    sc = cornell_box(variant, width=64, height=48, max_depth=5)
    emissive = sc.emission.amax(1) > 0
    assert int(emissive.sum()) == 2
    assert torch.unique(sc.shape_id[emissive]).numel() == 1
    assert sc.shape_names[int(sc.shape_id[emissive][0])] == "light"
    assert sc.num_triangles == 6 * 2 + 2 * 12
    assert (sc.camera.width, sc.camera.height, sc.max_depth) == (64, 48, 5)
    assert torch.allclose(sc.emission[emissive], torch.tensor([17.0, 12.0, 4.0]))
    # The light faces down (-y): its winding normal points into the box.
    v = sc.vertices[emissive].double()
    n = torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert (n[:, 1] < 0).all()
    d = cornell_box_dict(variant)
    assert load_scene(d).num_triangles == sc.num_triangles


def test_cornell_box_matches_mitsuba_load_dict():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    d = cornell_box_dict("diffuse")

    def to_mi(x):
        if isinstance(x, dict):
            return {k: (mi.ScalarTransform4f(np.array(v)) if k == "to_world" else to_mi(v)) for k, v in x.items()}
        return x

    ms = mi.load_dict(to_mi(d))
    sc = load_scene(d)
    assert tri_area(sc).sum() == pytest.approx(sum(float(s.surface_area()) for s in ms.shapes()), rel=1e-6)
    assert np.allclose(sc.camera.to_world.numpy(), np.array(ms.sensors()[0].world_transform().matrix), atol=1e-5)


def test_dict_default_bsdf_and_camera():
    sc = load_scene({"type": "scene", "c": {"type": "cube"}})
    assert sc.materials == [{"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}]
    assert sc.material_names == ["default"] and sc.max_depth is None and sc.spp is None
    # Default camera: in front of the box (z < -1), looking down +z, the whole box in view.
    m = sc.camera.to_world.numpy()
    assert m[2, 3] < -1 and np.allclose(m[:3, 2], [0, 0, 1])


def test_dict_refs_spectrum_and_shared_material():
    d = {
        "type": "scene",
        "white": {"type": "diffuse", "reflectance": {"type": "spectrum", "value": 0.25}},
        "a": {"type": "rectangle", "bsdf": {"type": "ref", "id": "white"}},
        "b": {"type": "cube", "mat": {"type": "ref", "id": "white"}},
        "c": {"type": "sphere", "radius": 2.0, "bsdf": {"type": "twosided", "id": "ts",
                                                        "bsdf": {"type": "ref", "id": "white"}}},
        "env": {"type": "constant", "radiance": 0.5},
    }
    sc = load_scene(d)
    assert sc.material_names == ["white", "ts"]
    assert sc.materials[0] == {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.25] * 3}}
    assert sc.materials[1]["bsdf"] == sc.materials[0]
    assert sc.material_id[sc.shape_id == 0].unique().tolist() == [0]
    assert sc.material_id[sc.shape_id == 1].unique().tolist() == [0]
    assert torch.allclose(sc.env_radiance, torch.full((3,), 0.5))
    assert d["a"]["bsdf"] == {"type": "ref", "id": "white"}  # the input is not modified


# ------------------------------------------------------------------------------------------------
# Analytic shapes and meshes
# ------------------------------------------------------------------------------------------------

def test_rectangle_uv_normal_and_emission_side():
    sc = load_scene({"type": "scene", "r": {"type": "rectangle", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1, 2, 3]}}}})
    v, uv = sc.vertices.numpy(), sc.uvs.numpy()
    assert np.allclose(uv, (v[..., :2] + 1) / 2)           # Mitsuba: uv = ((x + 1) / 2, (y + 1) / 2)
    assert np.allclose(sc.normals.numpy(), [0, 0, 1])
    assert np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])[:, 2].min() > 0
    assert tri_area(sc).sum() == pytest.approx(4.0)
    assert torch.allclose(sc.emission, torch.tensor([1.0, 2.0, 3.0]))
    flipped = load_scene({"type": "scene", "r": {"type": "rectangle", "flip_normals": True}})
    fv = flipped.vertices.numpy()
    assert np.cross(fv[:, 1] - fv[:, 0], fv[:, 2] - fv[:, 0])[:, 2].max() < 0
    assert np.allclose(flipped.normals.numpy(), [0, 0, -1])


def test_mirrored_rectangle_keeps_analytic_side():
    """Mitsuba's rectangle emits along its inverse-transpose normal, even under a mirroring to_world."""
    sc = load_scene({"type": "scene", "r": {"type": "rectangle", "to_world": scale([1, 1, -1]).tolist()}})
    v = sc.vertices.numpy()
    geo = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert (geo[:, 2] < 0).all() and np.allclose(sc.normals.numpy(), [0, 0, -1])


def test_cube_matches_mitsuba():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    m = translate([0.3, -0.2, 1]) @ rotate([0, 1, 0], 25) @ scale([0.5, 1, 2])
    p = mi.traverse(mi.load_dict({"type": "cube", "to_world": mi.ScalarTransform4f(m)}))
    F = np.array(p["faces"]).reshape(-1, 3)
    ref_v = np.array(p["vertex_positions"]).reshape(-1, 3)[F]
    ref_n = np.array(p["vertex_normals"]).reshape(-1, 3)[F]
    ref_uv = np.array(p["vertex_texcoords"]).reshape(-1, 2)[F]
    sc = load_scene({"type": "scene", "c": {"type": "cube", "to_world": m.tolist()}})
    assert np.allclose(sc.vertices.numpy(), ref_v, atol=1e-5)
    assert np.allclose(sc.normals.numpy(), ref_n, atol=1e-5)
    assert np.allclose(sc.uvs.numpy(), ref_uv)


def test_sphere_tessellation():
    sc = load_scene({"type": "scene", "s": {"type": "sphere", "center": [1, 2, 3], "radius": 0.5}})
    assert sc.num_triangles == 5120
    v, n = sc.vertices.double().numpy(), sc.normals.double().numpy()
    c = np.array([1.0, 2.0, 3.0])
    assert np.allclose(np.linalg.norm(v - c, axis=-1), 0.5, atol=1e-6)
    assert np.allclose(n, (v - c) / 0.5, atol=1e-5)                     # analytic normals
    geo = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert ((geo * (v.mean(1) - c)).sum(-1) > 0).all()                  # outward winding
    assert tri_area(sc).sum() == pytest.approx(np.pi, rel=5e-3)
    assert sc.uvs.min() >= 0 and sc.uvs[..., 1].max() <= 1 and sc.uvs[..., 0].max() <= 1.5
    via_matrix = load_scene({"type": "scene", "s": {"type": "sphere", "to_world": (translate(c) @ scale(0.5)).tolist()}})
    assert torch.allclose(via_matrix.vertices, sc.vertices, atol=1e-6)


def test_disk():
    sc = load_scene({"type": "scene", "d": {"type": "disk"}})
    assert sc.num_triangles == M.DISK_SEGMENTS
    assert tri_area(sc).sum() == pytest.approx(np.pi, rel=1e-3)
    assert np.allclose(sc.normals.numpy(), [0, 0, 1])


def test_ply_without_normals_recomputed_like_mitsuba(tmp_path):
    import trimesh

    mesh = trimesh.creation.capsule(height=1.0, radius=0.4, count=[12, 8])
    path = write_ply(tmp_path / "capsule.ply", mesh.vertices, mesh.faces)
    m = translate([0, 1, 0]) @ rotate([1, 0, 0], 30) @ scale([1, 2, 1])
    sc = load_scene({"type": "scene", "s": {"type": "ply", "filename": str(path), "to_world": m.tolist()}})
    # Reference: angle-weighted face normals, computed independently (float64, world space).
    P = mesh.vertices @ m[:3, :3].T + m[:3, 3]
    ref = np.zeros_like(P)
    for f in mesh.faces:
        a, b, c = P[f]
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n)
        for i, (p, q, r) in enumerate(((a, b, c), (b, c, a), (c, a, b))):
            u, w = (q - p) / np.linalg.norm(q - p), (r - p) / np.linalg.norm(r - p)
            ref[f[i]] += n * np.arccos(np.clip(u @ w, -1, 1))
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    assert np.allclose(sc.normals.numpy(), ref[mesh.faces], atol=1e-5)
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    p = mi.traverse(mi.load_dict({"type": "ply", "filename": str(path), "to_world": mi.ScalarTransform4f(m)}))
    F = np.array(p["faces"]).reshape(-1, 3)
    assert np.allclose(sc.normals.numpy(), np.array(p["vertex_normals"]).reshape(-1, 3)[F], atol=1e-4)
    # No uvs in the file: barycentric corners, as Mitsuba's si.uv.
    assert np.allclose(sc.uvs.numpy(), [[0, 0], [1, 0], [0, 1]])
    # face_normals: the geometric normal everywhere.
    fn = load_scene({"type": "scene", "s": {"type": "ply", "filename": str(path), "face_normals": True}})
    v = fn.vertices.double().numpy()
    g = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert np.allclose(fn.normals.numpy(), (g / np.linalg.norm(g, axis=1, keepdims=True))[:, None], atol=1e-5)


def test_ply_normals_uvs_transform_and_flip(tmp_path):
    verts = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    normals = [[0, 0, 1], [0, 0.6, 0.8], [0, 0, 1], [0.6, 0, 0.8]]
    uvs = [[0, 0], [1, 0], [1, 1], [0, 1]]
    path = write_ply(tmp_path / "quad.ply", verts, [[0, 1, 2, 3]], normals, uvs)
    m = scale([2, 1, 1])
    sc = load_scene({"type": "scene", "s": {"type": "ply", "filename": str(path), "to_world": m.tolist()}})
    assert sc.num_triangles == 2                                           # quad -> fan of 2
    n = np.asarray(normals, dtype=np.float64) @ np.linalg.inv(m[:3, :3])   # inverse transpose
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.allclose(sc.normals.numpy(), n[[[0, 1, 2], [0, 2, 3]]], atol=1e-6)
    assert np.allclose(sc.uvs.numpy(), np.asarray(uvs)[[[0, 1, 2], [0, 2, 3]]])
    fl = load_scene({"type": "scene", "s": {"type": "ply", "filename": str(path), "flip_normals": True}})
    v = fl.vertices.numpy()
    assert (np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])[:, 2] < 0).all()
    assert (fl.normals[..., 2] < 0).all()
    assert np.allclose(fl.uvs.numpy()[0], np.asarray(uvs)[[0, 2, 1]])      # corners keep their uvs


def test_ascii_ply_and_degenerate_triangles_dropped(tmp_path):
    text = "\n".join(["ply", "format ascii 1.0", "element vertex 4", "property float x", "property float y",
                      "property float z", "element face 3", "property list uchar int vertex_indices", "end_header",
                      "0 0 0", "1 0 0", "0 1 0", "2 0 0", "3 0 1 2", "3 0 1 3", "4 0 1 2 2"]) + "\n"
    (tmp_path / "a.ply").write_text(text)
    with pytest.warns(UserWarning, match=r"dropped 2 degenerate"):
        sc = load_scene({"type": "scene", "s": {"type": "ply", "filename": str(tmp_path / "a.ply")}})
    assert sc.num_triangles == 2  # (0 1 2) and the fan's (0 1 2); (0 1 3) and (0 2 2) have zero area
    # Binary with mixed triangles and quads (the record-by-record path).
    path = write_ply(tmp_path / "mixed.ply", [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1]],
                     [[0, 1, 2], [0, 1, 2, 3], [0, 4, 1]])
    mesh = M.read_ply(path)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 1, 2], [0, 2, 3], [0, 4, 1]]


def test_obj_like_mitsuba(tmp_path):
    obj = tmp_path / "m.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                   "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1 4/4/1\n")
    sc = load_scene({"type": "scene", "o": {"type": "obj", "filename": str(obj)}})
    assert sc.num_triangles == 2
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    p = mi.traverse(mi.load_dict({"type": "obj", "filename": str(obj)}))
    F = np.array(p["faces"]).reshape(-1, 3)
    assert np.allclose(sc.vertices.numpy(), np.array(p["vertex_positions"]).reshape(-1, 3)[F])
    assert np.allclose(sc.uvs.numpy(), np.array(p["vertex_texcoords"]).reshape(-1, 2)[F])  # v flipped
    assert np.allclose(sc.normals.numpy(), np.array(p["vertex_normals"]).reshape(-1, 3)[F])


# ------------------------------------------------------------------------------------------------
# XML: transforms, parameters, textures
# ------------------------------------------------------------------------------------------------

XML_HEAD = '<scene version="3.0.0">\n'


def test_xml_transform_order(tmp_path):
    """<translate/> then <rotate/> gives rotate @ translate (each later op is applied after), like Mitsuba."""
    (tmp_path / "t.xml").write_text(XML_HEAD + """
    <shape type="cube" id="box">
        <transform name="to_world">
            <scale x="1" y="2" z="0.5"/>
            <translate x="1" y="0" z="0"/>
            <rotate y="1" angle="90"/>
        </transform>
    </shape>
    <sensor type="perspective"><transform name="to_world"><lookat origin="0, 0, 5" target="0 0 0" up="0 1 0"/></transform></sensor>
</scene>""")
    sc = load_scene(tmp_path / "t.xml")
    m = rotate([0, 1, 0], 90) @ translate([1, 0, 0]) @ scale([1, 2, 0.5])
    ref = M.cube_mesh().positions @ m[:3, :3].T + m[:3, 3]
    assert np.allclose(sc.vertices.numpy(), ref[M.cube_mesh().faces], atol=1e-6)
    assert np.allclose(sc.camera.to_world.numpy(), look_at([0, 0, 5], [0, 0, 0], [0, 1, 0]))
    assert sc.shape_names == ["box"]
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    ms = mi.load_file(str(tmp_path / "t.xml"))
    p = mi.traverse(ms.shapes()[0])
    F = np.array(p["faces"]).reshape(-1, 3)
    assert np.allclose(sc.vertices.numpy(), np.array(p["vertex_positions"]).reshape(-1, 3)[F], atol=1e-5)
    assert np.allclose(sc.camera.to_world.numpy(), np.array(ms.sensors()[0].world_transform().matrix), atol=1e-6)


def test_xml_params_defaults_and_values(tmp_path):
    (tmp_path / "p.xml").write_text(XML_HEAD + """
    <default name="spp" value="16"/>
    <default name="res" value="40"/>
    <integrator type="path"><integer name="max_depth" value="$depth"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="30"/><string name="fov_axis" value="y"/>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="box"/></film>
    </sensor>
    <bsdf type="roughconductor" id="metal">
        <string name="distribution" value="ggx"/><float name="alpha" value="0.2"/>
        <spectrum name="eta" value="1.5"/><rgb name="k" value="0.5"/><boolean name="sample_visible" value="TRUE"/>
    </bsdf>
    <shape type="rectangle"><ref id="metal"/></shape>
    <shape type="disk"><bsdf type="twosided"><bsdf type="diffuse"/></bsdf></shape>
    <emitter type="constant"><rgb name="radiance" value="0.1, 0.2, 0.3"/></emitter>
</scene>""")
    with pytest.raises(SceneError, match=r"\$depth"):
        load_scene(tmp_path / "p.xml")
    sc = load_scene(tmp_path / "p.xml", depth=3, res=24)
    assert (sc.max_depth, sc.spp, sc.camera.width, sc.camera.height) == (3, 16, 24, 24)
    assert (sc.camera.fov, sc.camera.fov_axis) == (30.0, "y")
    assert sc.materials[0] == {"type": "roughconductor", "distribution": "ggx", "alpha": 0.2,
                               "eta": {"type": "rgb", "value": [1.5] * 3},
                               "k": {"type": "rgb", "value": [0.5] * 3}, "sample_visible": True}
    assert sc.material_names[0] == "metal"
    assert sc.materials[1] == {"type": "twosided", "bsdf": {"type": "diffuse"}}
    assert torch.allclose(sc.env_radiance, torch.tensor([0.1, 0.2, 0.3]))


def test_xml_include_and_path(tmp_path):
    (tmp_path / "parts").mkdir()
    write_ply(tmp_path / "parts" / "tri.ply", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    (tmp_path / "parts" / "mats.xml").write_text(XML_HEAD + '<bsdf type="diffuse" id="grey"/>\n</scene>')
    (tmp_path / "main.xml").write_text(XML_HEAD + """
    <path value="parts"/>
    <include filename="mats.xml"/>
    <shape type="ply"><string name="filename" value="tri.ply"/><ref id="grey"/></shape>
</scene>""")
    sc = load_scene(tmp_path / "main.xml")
    assert sc.num_triangles == 1 and sc.material_names == ["grey"]


_OPS = st.sampled_from(["translate", "rotate", "scale"])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(_OPS, st.lists(st.floats(-2, 2).filter(lambda x: abs(x) > 0.1), min_size=4, max_size=4)),
                min_size=1, max_size=4))
def test_xml_transform_composition_property(ops):
    """Any op sequence in a <transform> equals the product, later ops on the left (M = op @ M)."""
    xml_ops, m = [], np.eye(4)
    for name, (a, b, c, ang) in ops:
        if name == "translate":
            xml_ops.append(f'<translate x="{a}" y="{b}" z="{c}"/>')
            t = translate([a, b, c])
        elif name == "scale":
            xml_ops.append(f'<scale value="{a} {b} {c}"/>')
            t = scale([a, b, c])
        else:
            xml_ops.append(f'<rotate value="{a}, {b}, {c}" angle="{ang * 90}"/>')
            t = rotate([a, b, c], ang * 90)
        m = t @ m
    with tempfile.TemporaryDirectory() as td:
        p = Path(td) / "t.xml"
        p.write_text(XML_HEAD + f'<shape type="cube"><transform name="to_world">{"".join(xml_ops)}</transform></shape></scene>')
        d = xml_to_dict(p)
    assert np.allclose(d["shape_000"]["to_world"], m, atol=1e-12)


def test_srgb_curve_and_bitmap_texture(tmp_path):
    from PIL import Image

    img = np.arange(256, dtype=np.uint8).reshape(16, 16)
    rgb = np.stack([img, img[::-1], np.full_like(img, 200)], axis=-1)
    Image.fromarray(rgb).save(tmp_path / "tex.png")
    lin = read_image(tmp_path / "tex.png")
    x = rgb / 255.0
    ref = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    assert lin.shape == (16, 16, 3) and lin.dtype == np.float32
    assert np.allclose(lin, ref, atol=1e-6)
    assert np.allclose(srgb_to_linear([0.0, 1.0]), [0.0, 1.0])
    assert np.allclose(read_image(tmp_path / "tex.png", raw=True), x, atol=1e-7)
    (tmp_path / "t.xml").write_text(XML_HEAD + """
    <bsdf type="diffuse" id="tex">
        <texture type="bitmap" name="reflectance"><string name="filename" value="tex.png"/>
            <string name="filter_type" value="nearest"/></texture>
    </bsdf>
    <shape type="rectangle"><ref id="tex"/></shape>
</scene>""")
    sc = load_scene(tmp_path / "t.xml")
    t = sc.materials[0]["reflectance"]
    assert t["type"] == "bitmap" and t["filter_type"] == "nearest" and t["wrap_mode"] == "repeat"
    assert np.allclose(t["data"], ref, atol=1e-6)
    assert sc.features().has_textures
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    bmp = mi.Bitmap(str(tmp_path / "tex.png")).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, srgb_gamma=False)
    assert np.allclose(lin, np.array(bmp), atol=1e-6)


def test_exr_texture_is_linear(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    px = np.random.default_rng(0).random((3, 5, 3)).astype(np.float32) * 4
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGB": px}) as f:
        f.write(str(tmp_path / "t.exr"))
    assert np.array_equal(read_image(tmp_path / "t.exr"), px)


# ------------------------------------------------------------------------------------------------
# YAML and trimesh files
# ------------------------------------------------------------------------------------------------

def test_yaml_scene_matches_dict(tmp_path):
    write_ply(tmp_path / "tri.ply", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    (tmp_path / "s.yaml").write_text("""
camera: {origin: [0, 0, 4], target: [0, 0, 0], up: [0, 1, 0], fov: 40, width: 32, height: 24}
materials:
  white: {type: diffuse, reflectance: [0.7, 0.7, 0.7]}
shapes:
  - {type: ply, filename: tri.ply, material: white,
     transform: {translate: [0, 1, 0], rotate: {axis: [0, 1, 0], angle: 30}, scale: 2}}
  - {type: rectangle, material: white, emitter: {radiance: [10, 10, 10]},
     to_world: [[1, 0, 0, 0], [0, 1, 0, 2], [0, 0, 1, 0], [0, 0, 0, 1]]}
  - {type: sphere, center: [0, 0, -2], radius: 0.5, material: {type: dielectric, int_ior: 1.5}}
environment: {radiance: [0.1, 0.1, 0.1]}
max_depth: 8
spp: 4
""")
    sc = load_scene(tmp_path / "s.yaml")
    m = scale(2) @ rotate([0, 1, 0], 30) @ translate([0, 1, 0])   # in the order written, like XML
    d = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 8},
        "sensor": {"type": "perspective", "fov": 40, "to_world": look_at([0, 0, 4], [0, 0, 0], [0, 1, 0]).tolist(),
                   "sampler": {"type": "independent", "sample_count": 4},
                   "film": {"type": "hdrfilm", "width": 32, "height": 24, "rfilter": {"type": "box"}}},
        "white": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.7, 0.7]}},
        "tri": {"type": "ply", "filename": str(tmp_path / "tri.ply"), "to_world": m.tolist(), "bsdf": {"type": "ref", "id": "white"}},
        "light": {"type": "rectangle", "to_world": translate([0, 2, 0]).tolist(), "bsdf": {"type": "ref", "id": "white"},
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [10, 10, 10]}}},
        "ball": {"type": "sphere", "center": [0, 0, -2], "radius": 0.5, "bsdf": {"type": "dielectric", "int_ior": 1.5}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.1, 0.1, 0.1]}},
    }
    ref = load_scene(d)
    for name in ("vertices", "normals", "uvs", "material_id", "emission", "shape_id"):
        assert torch.allclose(getattr(sc, name).double(), getattr(ref, name).double(), atol=1e-6), name
    assert sc.materials == ref.materials and sc.material_names[0] == "white"
    assert (sc.max_depth, sc.spp, sc.camera.width, sc.camera.height) == (8, 4, 32, 24)
    assert torch.allclose(sc.camera.to_world, ref.camera.to_world)
    assert torch.allclose(sc.env_radiance, ref.env_radiance)
    assert np.allclose(yaml_to_dict(tmp_path / "s.yaml")["shape[0]"]["to_world"], m)


def test_gltf_material_texture_and_camera(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    from PIL import Image

    box = trimesh.creation.box()
    tex = (np.random.default_rng(1).random((4, 4, 3)) * 255).astype(np.uint8)
    mat = trimesh.visual.material.PBRMaterial(baseColorFactor=[1.0, 0.5, 0.25, 1.0],
                                              baseColorTexture=Image.fromarray(tex), doubleSided=True)
    box.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(2).random((len(box.vertices), 2)), material=mat)
    ts = trimesh.Scene(box)
    ts.camera_transform = ts.camera.look_at(box.vertices, rotation=np.eye(4), distance=4)
    ts.export(str(tmp_path / "b.glb"))
    sc = load_scene(tmp_path / "b.glb")
    assert sc.num_triangles == 12
    m = sc.materials[0]
    assert m["type"] == "twosided" and m["bsdf"]["type"] == "diffuse"
    data = m["bsdf"]["reflectance"]["data"]
    factor = np.round(np.array([1.0, 0.5, 0.25]) * 255) / 255
    assert np.allclose(data, srgb_to_linear(tex / 255.0) * factor, atol=1e-6)
    assert sc.env_radiance is not None  # nothing emits: white environment
    # The camera looks at the box: its +z axis (Mitsuba's forward) points at the origin.
    cam = sc.camera.to_world.numpy()
    assert np.dot(cam[:3, 2], -cam[:3, 3] / np.linalg.norm(cam[:3, 3])) > 0.99
    assert sc.camera.fov_axis == "y"
    # Without a camera: framed from +z.
    trimesh.Scene(box).export(str(tmp_path / "c.glb"))
    c = load_scene(tmp_path / "c.glb").camera.to_world.numpy()
    assert c[2, 3] > 1 and np.allclose(c[:3, 2], [0, 0, -1])


def test_mesh_file_sources(tmp_path):
    ply = write_ply(tmp_path / "tri.ply", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    assert load_scene(ply).num_triangles == 1
    import trimesh

    trimesh.creation.icosphere(1).export(str(tmp_path / "ico.stl"))
    trimesh.creation.icosphere(1).export(str(tmp_path / "ico.obj"))
    assert load_scene(tmp_path / "ico.stl").num_triangles == 80
    assert load_scene(tmp_path / "ico.obj").num_triangles == 80


def test_device_and_to():
    sc = load_scene(cornell_box_dict(), device="cpu")
    assert sc.device.type == "cpu" and sc.to("cpu").num_triangles == sc.num_triangles


def test_cylinder_matches_mitsuba_intersections():
    """Mitsuba's open ``cylinder`` (p0, p1, radius, to_world, flip_normals): random rays hit our
    tessellation where Mitsuba's analytic cylinder is hit: distance, shading normal and uv agree to the
    tessellation error (1 - cos(pi / 256) ~ 8e-5 of the radius), and misses agree."""
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    from torch_restcv.accel import EmbreeIntersector
    from torch_restcv.tracing.surface import SceneGeometry

    shape = {"type": "cylinder", "p0": [0.2, -0.3, 0.1], "p1": [-0.4, 0.8, 0.5], "radius": 0.35,
             "to_world": (translate([0.1, 0.0, -0.2]) @ rotate([0, 1, 0], 25)).tolist()}
    d = {"type": "scene", "c": shape}
    ours = load_scene(d)
    assert ours.num_triangles == 2 * M.CYLINDER_SEGMENTS
    rng = np.random.default_rng(3)
    n = 400
    o = rng.uniform(-2.0, 2.0, (n, 3))
    tgt = rng.uniform(-0.5, 0.5, (n, 3)) + np.array([-0.05, 0.25, 0.1])
    dirs = (tgt - o) / np.linalg.norm(tgt - o, axis=1, keepdims=True)
    geo = SceneGeometry(ours, "cpu")
    hit = EmbreeIntersector(geo.vertices).intersect(torch.from_numpy(o).float(), torch.from_numpy(dirs).float())
    valid = hit.valid.numpy()
    idx = torch.nonzero(hit.valid).flatten()
    si = geo.interaction(type(hit)(t=hit.t[idx], prim=hit.prim[idx], bary=hit.bary[idx], valid=hit.valid[idx]))
    ns, uv = np.zeros((n, 3)), np.zeros((n, 2))
    ns[valid], uv[valid] = si.ns.numpy(), si.uv.numpy()
    mscene = mi.load_dict({"type": "scene", "c": {**shape, "to_world": mi.ScalarTransform4f(shape["to_world"])}})
    ref_hit, t_ref, n_ref, uv_ref = np.zeros(n, bool), np.zeros(n), np.zeros((n, 3)), np.zeros((n, 2))
    for k in range(n):
        s = mscene.ray_intersect(mi.Ray3f(mi.Point3f(*o[k]), mi.Vector3f(*dirs[k])))
        ref_hit[k] = bool(s.is_valid())
        if ref_hit[k]:
            t_ref[k], n_ref[k], uv_ref[k] = s.t, np.array(s.sh_frame.n), np.array(s.uv)
    both = valid & ref_hit
    assert both.sum() > 150 and (valid != ref_hit).sum() <= 2      # grazing rays may differ
    t = hit.t.numpy()
    np.testing.assert_allclose(t[both], t_ref[both], atol=2e-3 * 0.35 * 4)
    assert (np.abs((ns[both] * n_ref[both]).sum(-1)) > 0.999).all()
    assert ((ns[both] * n_ref[both]).sum(-1) > 0).all()               # outward, as Mitsuba's
    np.testing.assert_allclose(uv[both, 1], uv_ref[both, 1], atol=2e-3)   # along the axis
    flipped = load_scene({"type": "scene", "c": {**shape, "flip_normals": True}})
    assert torch.allclose(flipped.normals.sum(1), -ours.normals.sum(1), atol=1e-5)   # (corner order is swapped)
    with pytest.raises(SceneError, match="p0 != p1"):
        load_scene({"type": "scene", "c": {"type": "cylinder", "p0": [0, 0, 0], "p1": [0, 0, 0]}})
