"""Broken scene inputs: every one is a SceneError naming the file and the element (fixtures in tmp_path)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from torch_restcv.errors import SceneError
from torch_restcv.scene import load_scene

HEAD = '<scene version="3.0.0">\n'


def write_ply(path: Path, verts, faces) -> Path:
    verts = np.asarray(verts, dtype="<f4").reshape(-1, 3)
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(verts)}", "property float x",
            "property float y", "property float z", f"element face {len(faces)}",
            "property list uchar int vertex_indices", "end_header"]
    body = verts.tobytes() + b"".join(bytes([len(f)]) + np.asarray(f, dtype="<i4").tobytes() for f in faces)
    path.write_bytes(("\n".join(head) + "\n").encode() + body)
    return path


def xml(tmp_path: Path, body: str, name: str = "broken.xml") -> Path:
    p = tmp_path / name
    p.write_text(HEAD + body + "\n</scene>\n")
    return p


def expect(path_or_dict, *patterns: str, **params) -> str:
    with pytest.raises(SceneError) as e:
        load_scene(path_or_dict, **params)
    msg = str(e.value)
    for pat in patterns:
        assert re.search(pat, msg), f"{pat!r} not in {msg!r}"
    return msg


SHAPE = '<shape type="rectangle">{}</shape>'


def test_missing_mesh_file(tmp_path):
    p = xml(tmp_path, '<shape type="ply"><string name="filename" value="meshes/nope.ply"/></shape>')
    expect(p, r"broken\.xml", r"line 2", r'<shape type="ply">', re.escape(str(tmp_path / "meshes" / "nope.ply")))


def test_unknown_shape_type(tmp_path):
    expect(xml(tmp_path, '<shape type="teapot"/>'), r"broken\.xml", r'<shape type="teapot">', "teapot")
    expect(xml(tmp_path, '<shape type="bsplinecurve"/>'), r"broken\.xml", "not supported")
    expect(xml(tmp_path, '<shape type="serialized"/>'), r"broken\.xml", "missing 'filename'")
    expect(xml(tmp_path, '<shape type="Rectangle"/>'), r"broken\.xml", r"did you mean 'rectangle'")


def test_unknown_element_and_unsupported_objects(tmp_path):
    expect(xml(tmp_path, "<shapes/>"), r"broken\.xml", r"line 2", r"unknown element <shapes>")
    # A used medium with an unsupported parameter is an error naming it; an unused medium is a warning
    expect(xml(tmp_path, '<medium type="homogeneous" id="fog"><float name="density" value="1"/></medium>'
                         + SHAPE.format('<ref name="interior" id="fog"/>')),
           r"broken\.xml", r'<medium type="homogeneous" id="fog">', "'density'")
    with pytest.warns(UserWarning, match=r'<medium type="homogeneous" id="fog">.*unused'):
        load_scene(xml(tmp_path, '<medium type="homogeneous" id="fog"/>' + SHAPE.format("")))
    expect(xml(tmp_path, '<emitter type="envmap"><string name="filename" value="sky.exr"/></emitter>'),
           r"broken\.xml", r'<emitter type="envmap">', "sky.exr", "does not exist")
    expect(xml(tmp_path, '<emitter type="directionalarea"/>' + SHAPE.format("")), r"broken\.xml", r"directionalarea")
    expect(xml(tmp_path, '<sensor type="thinlens"/>' + SHAPE.format("")), r"broken\.xml", r"thinlens")
    expect(xml(tmp_path, SHAPE.format('<float name="radius" value="1"/>')), r"broken\.xml",
           r'<shape type="rectangle">', r"unknown parameter 'radius'")


@pytest.mark.parametrize("matrix,why", [
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0", r"16 \(or 9\) numbers, got 15"),
    ("1 0 0 0 0 nan 0 0 0 0 1 0 0 0 0 1", r"NaN/Inf"),
    ("1 0 0 0 0 1 0 0 0 0 0 0 0 0 0 1", r"singular"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 1 x 0 1", r"could not parse"),
])
def test_bad_matrix(tmp_path, matrix, why):
    p = xml(tmp_path, SHAPE.format(f'\n<transform name="to_world"><matrix value="{matrix}"/></transform>'))
    msg = expect(p, r"broken\.xml", why)
    assert "<matrix" in msg or '<shape type="rectangle">' in msg


def test_bad_transform_ops(tmp_path):
    expect(xml(tmp_path, SHAPE.format('<transform name="to_world"><rotate x="0" y="0" z="0" angle="3"/></transform>')),
           r"broken\.xml", r"<rotate>", "axis")
    expect(xml(tmp_path, SHAPE.format('<transform name="to_world"><lookat origin="0 0 0" target="0 0 0"/></transform>')),
           r"broken\.xml", r"<lookat>")
    expect(xml(tmp_path, SHAPE.format('<transform name="to_world"><scale value="1 2"/></transform>')),
           r"broken\.xml", r"<scale>", "1 or 3")
    expect(xml(tmp_path, SHAPE.format('<translate x="1"/>')), r"broken\.xml", "only occur in a <transform>")


def test_unresolved_ref(tmp_path):
    expect(xml(tmp_path, SHAPE.format('<ref id="Gold"/>')), r"broken\.xml", r"line 2", r'<ref id="Gold">',
           r"unresolved reference.*'Gold'")
    expect({"type": "scene", "r": {"type": "rectangle", "bsdf": {"type": "ref", "id": "Gold"}}},
           r"<dict>", r"'r'", r"unresolved reference.*'Gold'")


def test_empty_mesh(tmp_path):
    write_ply(tmp_path / "empty.ply", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [])
    p = xml(tmp_path, '<shape type="ply"><string name="filename" value="empty.ply"/></shape>')
    expect(p, r"broken\.xml", r'<shape type="ply">', r"empty mesh 'empty\.ply'")


def test_nan_vertex(tmp_path):
    write_ply(tmp_path / "nan.ply", [[0, 0, 0], [1, np.nan, 0], [0, 1, 0]], [[0, 1, 2]])
    p = xml(tmp_path, '<shape type="ply"><string name="filename" value="nan.ply"/></shape>')
    expect(p, r"broken\.xml", r'<shape type="ply">', r"nan\.ply", "NaN/Inf")


def test_bad_ply_files(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"not a ply file")
    expect(xml(tmp_path, '<shape type="ply"><string name="filename" value="junk.ply"/></shape>'), r"junk\.ply", "not a PLY")
    write_ply(tmp_path / "idx.ply", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 7]])
    expect(xml(tmp_path, '<shape type="ply"><string name="filename" value="idx.ply"/></shape>'), r"idx\.ply", "outside")
    raw = write_ply(tmp_path / "cut.ply", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]).read_bytes()
    (tmp_path / "cut.ply").write_bytes(raw[:-20])
    expect(xml(tmp_path, '<shape type="ply"><string name="filename" value="cut.ply"/></shape>'), r"cut\.ply", "truncated")


def test_malformed_xml(tmp_path):
    p = tmp_path / "syntax.xml"
    p.write_text(HEAD + '  <shape type="cube">\n  </shap>\n</scene>\n')
    expect(p, r"syntax\.xml", r"line 3", "malformed XML")
    p.write_text(HEAD + "  hello\n</scene>\n")
    expect(p, r"syntax\.xml", "unexpected text")
    p.write_text('<scene><shape type="cube"/></scene>')
    expect(p, r"syntax\.xml", "version")


def test_missing_param_default(tmp_path):
    p = xml(tmp_path, '<integrator type="path"><integer name="max_depth" value="$depth"/></integrator>' + SHAPE.format(""))
    expect(p, r"broken\.xml", r"line 2", r'<integer name="max_depth">', r"undefined parameter \$depth")
    assert load_scene(p, depth=4).max_depth == 4
    expect({"type": "scene", "c": {"type": "cube"}}, "only apply to XML files", depth=1)


def test_bad_values(tmp_path):
    expect(xml(tmp_path, '<integrator type="path"><integer name="max_depth" value="4.5"/></integrator>'),
           r"broken\.xml", r"<integer", "integer")
    expect(xml(tmp_path, SHAPE.format('<boolean name="flip_normals" value="yes"/>')), r"broken\.xml", "true")
    expect(xml(tmp_path, SHAPE.format('<bsdf type="diffuse"><rgb name="reflectance" value="1 2"/></bsdf>')),
           r"broken\.xml", r"<rgb", "one or three")
    expect(xml(tmp_path, SHAPE.format('<emitter type="area"><rgb name="radiance" value="-1 0 0"/></emitter>')),
           r"broken\.xml", r'<emitter type="area">', ">= 0")
    expect(xml(tmp_path, '<sensor type="perspective"><string name="fov_axis" value="z"/></sensor>' + SHAPE.format("")),
           r"broken\.xml", r'<sensor type="perspective">', "fov_axis")
    expect(xml(tmp_path, SHAPE.format('<bsdf type="diffuse"/><bsdf type="diffuse"/>')), r"broken\.xml", "only one BSDF")
    expect(xml(tmp_path, '<bsdf type="diffuse" id="a"/><bsdf type="diffuse" id="a"/>'), r"broken\.xml", "duplicate id 'a'")


def test_bad_textures(tmp_path):
    body = SHAPE.format('<bsdf type="diffuse"><texture type="bitmap" name="reflectance">'
                        '<string name="filename" value="{}"/></texture></bsdf>')
    expect(xml(tmp_path, body.format("missing.png")), r"broken\.xml", r'<texture type="bitmap"', r"missing\.png")
    OpenEXR = pytest.importorskip("OpenEXR")
    px = np.ones((2, 2, 3), np.float32)
    px[1, 1, 0] = np.inf
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"RGB": px}) as f:
        f.write(str(tmp_path / "inf.exr"))
    expect(xml(tmp_path, body.format("inf.exr")), r"broken\.xml", r"inf\.exr", "NaN/Inf")


def test_bad_dicts():
    expect({"type": "scene", "x": 3}, r"<dict>", r"'x' must be a dict")
    expect({"c": {"type": "cube"}}, r"<dict>", r'"type": "scene"')
    expect({"type": "scene", "c": {"type": "cube", "to_world": [[1, 0, 0], [0, 1, 0]]}}, r"'c'", r"4x4")
    expect({"type": "scene", "c": {"type": "cube", "e": {"type": "constant"}}}, r"'c'", "only 'area' emitters")
    expect({"type": "scene", "c": {"type": "cube", "s": {"type": "perspective"}}}, r"'c'", "cannot be attached")
    expect({"type": "scene", "c": {"type": "sphere", "radius": -1}}, r"'c'", "radius > 0")
    expect({"type": "scene", "m": {"type": "mesh", "vertices": np.zeros((3, 3)), "faces": [[0, 1, 2]],
                                   "normals": np.zeros((2, 3))}}, r"'m'", "3 vertices but 2 normals")
    expect({"type": "scene", "m": {"type": "mesh", "faces": [[0, 1, 2]]}}, r"'m'", "needs 'vertices' and 'faces'")


def test_bad_yaml(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("shapes:\n  - {type: cube\n")
    expect(p, r"bad\.yaml", r"line \d+", "malformed YAML")
    p.write_text("shapes:\n  - {type: cube, material: gold}\n")
    expect(p, r"bad\.yaml", r"shapes\[0\]", "material 'gold' is not defined")
    p.write_text("shapes:\n  - {type: cube, transform: {twist: 3}}\n")
    expect(p, r"bad\.yaml", r"shapes\[0\]", "unknown transform operation 'twist'")
    p.write_text("lights: []\nshapes:\n  - {type: cube}\n")
    expect(p, r"bad\.yaml", "unknown top-level key")


def test_missing_and_unsupported_files(tmp_path):
    expect(tmp_path / "nope.xml", r"nope\.xml", "does not exist")
    (tmp_path / "scene.txt").write_text("x")
    expect(tmp_path / "scene.txt", r"scene\.txt", "unsupported scene file type")


def test_unknown_bsdf_type_and_bad_bsdf_parameter_at_load(tmp_path):
    from torch_restcv.scene.builtin import cornell_box_dict

    d = cornell_box_dict()
    d["floor"]["bsdf"] = {"type": "velvet"}
    with pytest.raises(SceneError, match="unknown BSDF type 'velvet'"):
        load_scene(d)
    xml = tmp_path / "bad_alpha.xml"
    xml.write_text('<scene version="3.0.0"><shape type="rectangle"><bsdf type="roughconductor" id="Metal">'
                   '<float name="alpha" value="-1"/></bsdf></shape></scene>')
    with pytest.raises(SceneError, match=r"bad_alpha\.xml.*alpha"):
        load_scene(str(xml))
