"""Mitsuba 3 scene-file features that public scenes use: serialized meshes, shapegroup/instance, top-level
objects referenced by id, wavelength:value spectra, checkerboard textures, volumes in BSDFs only where used, and
warnings that point at the user's file. Mitsuba itself (scalar_rgb) is the oracle wherever it can be."""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.errors import SceneError
from torch_restcv.materials import MaterialTable
from torch_restcv.scene import load_scene
from torch_restcv.scene.meshes import MeshData
from torch_restcv.scene.serialized import read_serialized, write_serialized
from torch_restcv.scene.spectra import spectrum_to_rgb
from torch_restcv.testing.mitsuba_ref import mitsuba_passes


def scene_xml(tmp_path: Path, body: str, name: str = "scene.xml") -> Path:
    p = tmp_path / name
    p.write_text('<scene version="3.0.0">\n' + body + "\n</scene>\n")
    return p


def _meshes(seed: int = 1) -> list[MeshData]:
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(4, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return [MeshData(rng.normal(size=(5, 3)), np.array([[0, 1, 2], [2, 3, 4]]), None, rng.uniform(size=(5, 2)),
                     name="first"),
            MeshData(rng.normal(size=(4, 3)), np.array([[0, 1, 2], [0, 2, 3]]), n, None, name="second")]


# ---- serialized -------------------------------------------------------------------------------
@pytest.mark.parametrize("version", [3, 4])
@pytest.mark.parametrize("double", [False, True])
def test_serialized_writer_read_by_mitsuba_and_us(mi, tmp_path, version, double):
    path = tmp_path / "m.serialized"
    meshes = _meshes()
    write_serialized(path, meshes, version=version, double=double)
    for i, m in enumerate(meshes):
        p = mi.traverse(mi.load_dict({"type": "serialized", "filename": str(path), "shape_index": i}))
        np.testing.assert_allclose(np.array(p["vertex_positions"]).reshape(-1, 3), m.positions, atol=1e-6)
        np.testing.assert_array_equal(np.array(p["faces"]).reshape(-1, 3), m.faces)
        ours, _ = read_serialized(path, i)
        np.testing.assert_allclose(ours.positions, m.positions, atol=0 if double else 1e-6)
        np.testing.assert_array_equal(ours.faces, m.faces)
        if m.uvs is not None:
            np.testing.assert_allclose(np.array(p["vertex_texcoords"]).reshape(-1, 2), m.uvs, atol=1e-6)
            np.testing.assert_allclose(ours.uvs, m.uvs, atol=1e-6)
        if m.normals is not None:
            np.testing.assert_allclose(ours.normals, m.normals, atol=1e-6)
        assert ours.name == (m.name if version == 4 else f"m.serialized@{i}")


def test_serialized_shape_matches_mitsuba_scene(mi, tmp_path):
    write_serialized(tmp_path / "m.serialized", _meshes())
    body = ('<shape type="serialized"><string name="filename" value="m.serialized"/>'
            '<integer name="shape_index" value="{}"/><transform name="to_world"><rotate y="1" angle="30"/>'
            '<translate x="1" y="2" z="3"/></transform></shape>')
    path = scene_xml(tmp_path, body.format(0) + body.format(1))
    ours = load_scene(path)
    ref = mi.load_file(str(path))
    want = []
    for shape in ref.shapes():
        p = mi.traverse(shape)
        want.append(np.array(p["vertex_positions"]).reshape(-1, 3)[np.array(p["faces"]).reshape(-1, 3)])
    want = np.concatenate(want)
    got = ours.vertices.numpy()
    order = lambda t: np.lexsort(t.reshape(len(t), -1).T[::-1])  # noqa: E731 - Mitsuba may reorder shapes
    np.testing.assert_allclose(got[order(got)], want[order(want)], atol=1e-5)
    assert ours.shape_names[0].endswith("m.serialized")


def test_serialized_errors(tmp_path):
    write_serialized(tmp_path / "m.serialized", _meshes())
    with pytest.raises(SceneError, match=r"shape_index 2 out of range.*2 mesh"):
        read_serialized(tmp_path / "m.serialized", 2)
    (tmp_path / "bad.serialized").write_bytes(b"\x1d\x04\x04\x00garbage")
    with pytest.raises(SceneError, match=r"format id 0x041D"):
        read_serialized(tmp_path / "bad.serialized")
    data = (tmp_path / "m.serialized").read_bytes()
    (tmp_path / "cut.serialized").write_bytes(data[:30])
    with pytest.raises(SceneError, match=r"cut\.serialized.*(truncated|corrupt)"):
        read_serialized(tmp_path / "cut.serialized")
    path = scene_xml(tmp_path, '<shape type="serialized"><string name="filename" value="m.serialized"/>'
                               '<integer name="shape_index" value="5"/></shape>')
    with pytest.raises(SceneError, match=r'scene\.xml: line 2: <shape type="serialized">.*out of range'):
        load_scene(path)


# ---- shapegroup / instance --------------------------------------------------------------------
def test_instances_flatten_like_mitsuba(mi, tmp_path):
    body = '''
    <bsdf type="diffuse" id="red"><rgb name="reflectance" value="0.8, 0.1, 0.1"/></bsdf>
    <shape type="shapegroup" id="group">
        <shape type="rectangle"><ref id="red"/><transform name="to_world"><scale x="0.5"/></transform></shape>
        <shape type="cube"><transform name="to_world"><translate z="2"/></transform></shape>
    </shape>
    <shape type="instance"><ref id="group"/><transform name="to_world"><translate x="3"/></transform></shape>
    <shape type="instance"><ref id="group"/>
        <transform name="to_world"><rotate z="1" angle="90"/><scale value="2"/></transform></shape>'''
    path = scene_xml(tmp_path, body)
    ours = load_scene(path)
    assert ours.num_triangles == 2 * (2 + 12)
    assert len(ours.materials) == 2                     # red (shared by both instances) and the default
    bbox = ours.vertices.reshape(-1, 3).amin(0).numpy(), ours.vertices.reshape(-1, 3).amax(0).numpy()
    b = mi.load_file(str(path)).bbox()
    ref_bbox = np.array(b.min), np.array(b.max)
    np.testing.assert_allclose(bbox[0], ref_bbox[0], atol=1e-5)
    np.testing.assert_allclose(bbox[1], ref_bbox[1], atol=1e-5)
    with pytest.raises(SceneError, match=r'<shape type="instance">.*needs a shapegroup'):
        load_scene(scene_xml(tmp_path, '<shape type="instance"/>', "bad.xml"))
    with pytest.warns(UserWarning, match=r"shapegroup 'g' is not used"):
        load_scene(scene_xml(tmp_path, '<shape type="shapegroup" id="g"><shape type="cube"/></shape>'
                                       '<shape type="cube"/>', "unused.xml"))


# ---- objects declared at the top level and referenced by id -----------------------------------
def test_top_level_emitter_film_sampler_refs(tmp_path):
    body = '''
    <film type="hdrfilm" id="film"><integer name="width" value="20"/><integer name="height" value="10"/>
        <rfilter type="box"/></film>
    <sampler type="independent" id="spl"><integer name="sample_count" value="7"/></sampler>
    <emitter type="area" id="lamp"><rgb name="radiance" value="3, 2, 1"/></emitter>
    <sensor type="perspective"><float name="fov" value="30"/><ref id="film"/><ref id="spl"/></sensor>
    <shape type="rectangle"><ref id="lamp"/></shape>'''
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # a complete scene loads without any warning
        s = load_scene(scene_xml(tmp_path, body))
    assert (s.camera.width, s.camera.height, s.spp) == (20, 10, 7)
    np.testing.assert_allclose(s.emission.numpy(), np.tile([3.0, 2.0, 1.0], (2, 1)))


def test_volumes_in_bsdfs_only_an_error_where_used(tmp_path):
    vol = '<bsdf type="diffuse" id="odd"><texture type="volume" name="reflectance">' \
          '<volume type="constvolume" name="volume"/></texture></bsdf>'
    s = load_scene(scene_xml(tmp_path, vol + '<shape type="cube"/>'))   # the BSDF is never used
    assert s.num_triangles == 12 and s.media is None
    with pytest.raises(SceneError, match=r"scene\.xml: line \d+: .*not supported"):
        load_scene(scene_xml(tmp_path, vol + '<shape type="cube"><ref id="odd"/></shape>'))
    # Media on shapes and the sensor load (tests/test_media.py); an unused one is a warning
    s = load_scene(scene_xml(tmp_path, '<shape type="cube"><medium type="homogeneous" name="exterior"/></shape>'))
    assert s.media.exterior.tolist() == [0]
    s = load_scene(scene_xml(tmp_path, '<medium type="homogeneous" id="m"/><shape type="cube"/>'
                                       '<sensor type="perspective"><ref id="m"/></sensor>'))
    assert s.media.camera == 0
    with pytest.warns(UserWarning, match=r"unused 'homogeneous' object 'm'"):
        assert load_scene(scene_xml(tmp_path, '<medium type="homogeneous" id="m"/><shape type="cube"/>')).media is None


# ---- warnings and messages --------------------------------------------------------------------
def test_warnings_point_at_the_users_file(tmp_path):
    path = scene_xml(tmp_path, '<shape type="cube"/>\n<sensor type="perspective">\n'
                               '  <film type="hdrfilm"><rfilter type="gaussian"/></film>\n</sensor>')
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        load_scene(path)
    msgs = [w for w in rec if issubclass(w.category, UserWarning)]
    assert len(msgs) == 1 and "gaussian" in str(msgs[0].message)   # no "no rfilter given" noise
    assert msgs[0].filename == str(path) and msgs[0].lineno == 4   # the <film> element
    # Without an rfilter there is nothing to warn about
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_scene(scene_xml(tmp_path, '<shape type="cube"/><sensor type="perspective"><film type="hdrfilm"/>'
                                       '</sensor>', "plain.xml"))


def test_warning_for_a_dict_points_at_the_caller():
    d = {"type": "scene", "c": {"type": "cube"}, "i": {"type": "path", "max_depth": 3, "hide_emitters": True}}
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        load_scene(d)
    assert rec and all(w.filename == __file__ for w in rec), [(w.filename, str(w.message)) for w in rec]


def test_unknown_bsdf_message_lists_what_is_supported(tmp_path):
    with pytest.raises(SceneError) as e:
        load_scene(scene_xml(tmp_path, '<shape type="cube"><bsdf type="hair"/></shape>'))
    msg = str(e.value)
    supported, _, missing = msg.partition("Mitsuba types not supported yet:")
    assert '<bsdf type="hair">' in msg and "supported: diffuse" in supported and "roughconductor" in supported
    missing = [t.strip(" ()") for t in missing.split(",")]
    assert "hair" in missing and "diffuse" not in missing
    with pytest.raises(SceneError, match=r"'Diffuse'.*did you mean 'diffuse'"):
        load_scene(scene_xml(tmp_path, '<shape type="cube"><bsdf type="Diffuse"/></shape>'))


# ---- spectra ----------------------------------------------------------------------------------
@pytest.mark.parametrize("emitter", [False, True])
def test_spectrum_to_rgb_matches_mitsuba(mi, emitter):
    rng = np.random.default_rng(3)
    for _ in range(5):
        wl = np.sort(rng.uniform(340, 900, rng.integers(2, 9)))
        v = rng.uniform(0, 1.5, wl.size)
        want = mi.spectrum_list_to_srgb(wl.tolist(), v.tolist(), not emitter, not emitter)
        np.testing.assert_allclose(spectrum_to_rgb(wl, v, emitter=emitter), np.array(want), atol=2e-5)


def test_xml_spectra_like_mitsuba(mi, tmp_path):
    body = '''
    <shape type="rectangle"><bsdf type="diffuse"><spectrum name="reflectance" value="400:0.1, 500:0.6, 650:0.3"/>
        </bsdf><emitter type="area"><spectrum name="radiance" value="380:1, 550:4, 780:2"/></emitter></shape>
    <shape type="cube"><bsdf type="roughconductor"><spectrum name="eta" value="400:1.2, 700:2.4"/>
        <spectrum name="k" value="3"/></bsdf><emitter type="area"><spectrum name="radiance" value="5"/></emitter>
    </shape>'''
    path = scene_xml(tmp_path, body)
    ours = load_scene(path)
    ref = mi.load_file(str(path))
    rect, cube = ref.shapes() if ref.shapes()[0].face_count() == 2 else ref.shapes()[::-1]
    p_rect, p_cube = mi.traverse(rect), mi.traverse(cube)
    np.testing.assert_allclose(ours.materials[0]["reflectance"]["value"], p_rect["bsdf.reflectance.value"], atol=1e-5)
    np.testing.assert_allclose(ours.emission[0].numpy(), p_rect["emitter.radiance.value"], atol=1e-5)
    np.testing.assert_allclose(ours.materials[1]["eta"]["value"], p_cube["bsdf.eta.value"], atol=1e-5)
    np.testing.assert_allclose(ours.materials[1]["k"]["value"], [p_cube["bsdf.k.value"]] * 3, atol=1e-6)
    # A uniform emitter spectrum is not grey in Mitsuba's RGB variants (equal energy, not D65)
    np.testing.assert_allclose(ours.emission[-1].numpy(), p_cube["emitter.radiance.value"], atol=1e-5)
    # The same spectrum from a .spd file (one "wavelength value" pair per line)
    (tmp_path / "refl.spd").write_text("# reflectance\n400 0.1\n500 0.6\n650 0.3\n")
    spd = load_scene(scene_xml(tmp_path, '<shape type="rectangle"><bsdf type="diffuse"><spectrum name="reflectance" '
                                         'filename="refl.spd"/></bsdf></shape>', "spd.xml"))
    np.testing.assert_allclose(spd.materials[0]["reflectance"]["value"], ours.materials[0]["reflectance"]["value"])
    with pytest.raises(SceneError, match=r"<spectrum name=\"reflectance\">.*increasing"):
        load_scene(scene_xml(tmp_path, '<shape type="cube"><bsdf type="diffuse">'
                                       '<spectrum name="reflectance" value="500:1, 400:1"/></bsdf></shape>', "bad.xml"))


# ---- checkerboard -----------------------------------------------------------------------------
CHECKER = {"type": "checkerboard", "color0": {"type": "rgb", "value": [0.8, 0.7, 0.1]},
           "color1": {"type": "rgb", "value": [0.05, 0.2, 0.5]}}


def test_checkerboard_eval_matches_mitsuba(mi):
    to_uv = [[3.0, 0.5, 0.0, 0.1], [0.0, 2.0, 0.0, -0.3], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    tex = mi.load_dict({**CHECKER, "to_uv": mi.ScalarTransform4f(to_uv)})
    table = MaterialTable([{"type": "diffuse", "reflectance": {**CHECKER, "to_uv": to_uv}}])
    uv = torch.rand(500, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 3 - 1
    ours = table.gather(torch.zeros(500, dtype=torch.int64), uv.float()).diffuse.double().numpy()
    si = mi.SurfaceInteraction3f()
    want = []
    for u, v in uv.tolist():
        si.uv = mi.Point2f(u, v)
        want.append(list(tex.eval(si)))
    want = np.array(want)
    # Exact except within float rounding of a tile edge
    agree = np.isclose(ours, want, atol=1e-6).all(axis=1)
    assert agree.mean() > 0.99, f"{(~agree).sum()} of 500 lookups differ"
    # Plastics weigh their lobes with the texture mean: Mitsuba's checkerboard mean
    t2 = MaterialTable([{"type": "plastic", "diffuse_reflectance": CHECKER}])
    d_mean = 0.5 * (np.mean(CHECKER["color0"]["value"]) + np.mean(CHECKER["color1"]["value"]))
    assert math.isclose(float(t2._floats[0, t2._float_cols["spec_weight"][0]]), 1.0 / (1.0 + d_mean), rel_tol=1e-5)


@pytest.mark.slow
def test_checkerboard_image_matches_mitsuba(mi, tmp_path):
    """A checkerboard-textured floor (plastic coat on a checkerboard, diffuse checkerboard) under an area
    light: our converged image against Mitsuba's, block z-test with both images' standard errors."""
    body = '''
    <integrator type="path"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective"><float name="fov" value="50"/>
        <transform name="to_world"><lookat origin="0, -2.2, 2.2" target="0, 0, 0" up="0, 0, 1"/></transform>
        <film type="hdrfilm"><integer name="width" value="24"/><integer name="height" value="24"/>
            <rfilter type="box"/></film></sensor>
    <texture type="checkerboard" id="check"><rgb name="color0" value="0.85, 0.6, 0.1"/>
        <rgb name="color1" value="0.05, 0.2, 0.6"/>
        <transform name="to_uv"><scale x="3" y="3"/><translate x="0.25"/></transform></texture>
    <shape type="rectangle"><bsdf type="diffuse"><ref name="reflectance" id="check"/></bsdf>
        <transform name="to_world"><scale value="1.5"/></transform></shape>
    <shape type="rectangle"><bsdf type="plastic"><ref name="diffuse_reflectance" id="check"/></bsdf>
        <transform name="to_world"><rotate x="1" angle="90"/><translate y="1.5" z="1"/></transform></shape>
    <shape type="rectangle"><emitter type="area"><rgb name="radiance" value="6"/></emitter>
        <transform name="to_world"><scale value="0.5"/><rotate x="1" angle="180"/><translate z="2.5"/></transform>
    </shape>'''
    path = scene_xml(tmp_path, body)
    ref, ref_var = mitsuba_passes(mi, path, passes=16, spp=64)
    scene = load_scene(path)
    cfg = trc.RenderConfig(method="pt", width=24, height=24, max_depth=3, jitter=True, seed=7, aovs=[])
    ours = trc.render_reference(scene, cfg, spp=512, passes=32)
    m = ours.color.numpy().astype(np.float64)
    var = ours.variance.numpy().astype(np.float64) + ref_var
    diff = m - ref
    assert ref.mean() > 0.01 and np.isfinite(m).all()
    z_all = diff.sum() / math.sqrt(var.sum())
    assert abs(z_all) < 4.5, f"image total differs by {z_all:.2f} standard errors"
    b = 4
    d = diff.reshape(6, b, 6, b, 3).sum((1, 3))
    v = var.reshape(6, b, 6, b, 3).sum((1, 3))
    ok = v > 0                                          # blocks that see only the black background
    assert ok.mean() > 0.5
    z = d[ok] / np.sqrt(v[ok])
    # <= 108 block-channels: Bonferroni 4.5 sigma (false alarm < 0.1%); a wrong tiling or swapped colours
    # shifts whole blocks by many sigma
    print(f"\n[checkerboard vs Mitsuba] image z {z_all:+.2f}, worst 4x4 block |z| {np.abs(z).max():.2f}, "
          f"block mean z^2 {np.mean(z ** 2):.2f} over {z.size} block-channels")
    assert np.abs(z).max() < 4.5, f"worst 4x4 block differs by {np.abs(z).max():.2f} standard errors"
    assert float(np.mean(z ** 2)) < 1.0 + 5.0 * math.sqrt(2.0 / z.size) + 0.25


# ---- textured roughness -----------------------------------------------------------------------
ALPHA_TEX = np.random.default_rng(5).uniform(0.02, 0.6, (3, 4, 3)).astype(np.float32)
ROUGH_TEXTURED = {
    "checker_alpha": {"type": "roughconductor", "distribution": "ggx", "material": "Au",
                      "alpha": {"type": "checkerboard", "color0": 0.05, "color1": 0.5,
                                "to_uv": [[2, 0, 0, 0], [0, 3, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}},
    "bitmap_alpha_u": {"type": "roughconductor", "distribution": "beckmann", "alpha_v": 0.2,
                       "alpha_u": {"type": "bitmap", "data": ALPHA_TEX, "raw": True}},
}


def _to_mitsuba(mi, cfg):
    if isinstance(cfg, dict):
        out = {k: _to_mitsuba(mi, v) for k, v in cfg.items() if k != "data"}
        if cfg.get("type") == "bitmap":
            out["bitmap"] = mi.Bitmap(np.ascontiguousarray(cfg["data"]))
        if "to_uv" in cfg:
            out["to_uv"] = mi.ScalarTransform4f(np.asarray(cfg["to_uv"], dtype=np.float64))
        return out
    return cfg


@pytest.mark.parametrize("name", list(ROUGH_TEXTURED))
def test_textured_roughness_matches_mitsuba(mi, name):
    cfg = ROUGH_TEXTURED[name]
    rng = np.random.default_rng(11)
    n = 200
    def hemi(k):
        v = rng.normal(size=(k, 3))
        v[:, 2] = np.abs(v[:, 2]) + 0.05
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    wo, uv = hemi(n), rng.uniform(-0.5, 1.5, (n, 2))
    wi = wo * [-1, -1, 1] + 0.3 * rng.normal(size=(n, 3))      # near the mirror direction: the lobe matters
    wi[:, 2] = np.abs(wi[:, 2]) + 0.02
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    mb = mi.load_dict(_to_mitsuba(mi, cfg))
    ctx = mi.BSDFContext()
    f_mi, p_mi = np.zeros((n, 3)), np.zeros(n)
    for j in range(n):
        si = mi.SurfaceInteraction3f()
        si.sh_frame, si.n, si.wi, si.uv = mi.Frame3f([0, 0, 1]), [0, 0, 1], mi.Vector3f(*wo[j]), mi.Point2f(*uv[j])
        f_mi[j] = np.array(mb.eval(ctx, si, mi.Vector3f(*wi[j])))
        p_mi[j] = mb.pdf(ctx, si, mi.Vector3f(*wi[j]))
    table = MaterialTable([cfg], dtype=torch.float64)
    b = table.gather(torch.zeros(n, dtype=torch.int64), torch.from_numpy(uv))
    f, p = b.eval_pdf(torch.from_numpy(wo), torch.from_numpy(wi))
    assert len(torch.unique(b.alpha_u)) > 1                       # the roughness really varies per lane
    # Exact up to float32 texel rounding, except for lookups within rounding of a checkerboard edge
    close = np.isclose(p.numpy(), p_mi, rtol=2e-3, atol=1e-6) & np.isclose(f.numpy(), f_mi, rtol=2e-3, atol=1e-6).all(1)
    assert close.mean() > 0.98, f"{(~close).sum()} of {n} evaluations differ from Mitsuba"


def test_textured_roughness_rejected_for_roughplastic():
    with pytest.raises(SceneError, match=r"alpha.*roughplastic takes a float"):
        MaterialTable([{"type": "roughplastic", "alpha": ROUGH_TEXTURED["checker_alpha"]["alpha"]}])


def test_info_lists_texture_types(tmp_path, capsys):
    import json

    from torch_restcv.cli import main

    path = scene_xml(tmp_path, '<texture type="checkerboard" id="c"/>'
                               '<shape type="cube"><bsdf type="roughconductor"><ref name="alpha" id="c"/></bsdf></shape>'
                               '<shape type="rectangle"><bsdf type="diffuse"><ref name="reflectance" id="c"/></bsdf>'
                               '<emitter type="area"/></shape>')
    assert main(["info", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["textures"] is True and info["features"]["texture_types"] == ["checkerboard"]
    assert "textures" not in info["skipped_stages"]["pt"]


def test_emitter_without_bsdf_is_black_like_mitsuba(mi):
    """Mitsuba 3 gives an emitting shape without a BSDF a black diffuse one (a shape without either
    keeps the 0.5 grey): light reflected off a lamp's face would otherwise add a few per cent."""
    d = {"type": "scene", "lamp": {"type": "rectangle", "emitter": {"type": "area"}},
         "wall": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0, -1])}}
    ms = mi.load_dict(d)
    ctx = mi.BSDFContext()
    ref = []
    for z in (1.0, -0.5):
        si = ms.ray_intersect(mi.Ray3f([0.1, 0.1, z], [0, 0, -1]))
        ref.append(float(np.array(si.bsdf().eval(ctx, si, mi.Vector3f(0, 0, 1)))[0]) * math.pi)
    ours = load_scene({"type": "scene", "lamp": {"type": "rectangle", "emitter": {"type": "area"}},
                       "wall": {"type": "rectangle", "to_world": np.array(mi.ScalarTransform4f().translate([0, 0, -1]).matrix)}})
    mats = [ours.materials[int(ours.material_id[ours.emission.amax(-1) > 0][0])],
            ours.materials[int(ours.material_id[ours.emission.amax(-1) == 0][0])]]
    assert [m["reflectance"]["value"][0] for m in mats] == pytest.approx(ref, abs=1e-6) and ref == pytest.approx([0.0, 0.5])


# ---- spectrum plugins --------------------------------------------------------------------------------
SPECTRUM_PLUGINS = [
    '<spectrum type="d65" name="{n}"><float name="scale" value="3"/></spectrum>',
    '<spectrum type="d65" name="{n}"><rgb name="color" value="0.2, 0.5, 0.9"/></spectrum>',
    '<spectrum type="uniform" name="{n}"><float name="value" value="0.45"/></spectrum>',
    '<spectrum type="srgb" name="{n}"><rgb name="color" value="0.7, 0.1, 0.3"/></spectrum>',
]


@pytest.mark.parametrize("plugin", SPECTRUM_PLUGINS)
def test_spectrum_plugins_match_mitsuba(mi, tmp_path, plugin):
    """``<spectrum type=...>`` as an area emitter's radiance, a reflectance, a constant environment's
    radiance and a point light's intensity: the colours Mitsuba 3's RGB variant evaluates."""
    body = (f'<shape type="rectangle"><bsdf type="diffuse">{plugin.format(n="reflectance")}</bsdf>'
            f'<emitter type="area">{plugin.format(n="radiance")}</emitter></shape>'
            f'<emitter type="constant">{plugin.format(n="radiance")}</emitter>'
            f'<emitter type="point"><point name="position" x="0" y="0" z="2"/>{plugin.format(n="intensity")}</emitter>')
    path = scene_xml(tmp_path, body)
    ms = mi.load_file(str(path))
    si = ms.ray_intersect(mi.Ray3f([0.1, 0.1, 1], [0, 0, -1]))
    ref_le = np.array(si.emitter(ms).eval(si))
    ref_refl = np.array(si.bsdf().eval(mi.BSDFContext(), si, mi.Vector3f(0, 0, 1))) * math.pi
    env = [e for e in ms.emitters() if e.is_environment()][0]
    miss = mi.SurfaceInteraction3f()
    miss.wi = mi.Vector3f(0, 0, -1)
    ref_env = np.array(env.eval(miss))
    point = [e for e in ms.emitters() if str(e).startswith("PointLight")][0]
    it = mi.Interaction3f()
    it.p = mi.Point3f(0, 0, 0)
    ref_point = np.array(point.sample_direction(it, mi.Point2f(0.5, 0.5))[1]) * 4.0   # I / d^2 at d = 2
    ours = load_scene(path)
    assert np.allclose(ours.emission[0].numpy(), ref_le, rtol=1e-5)
    assert np.allclose(ours.materials[int(ours.material_id[0])]["reflectance"]["value"], ref_refl, rtol=1e-5)
    assert np.allclose(np.asarray(ours.env_radiance), ref_env, rtol=1e-5)
    assert np.allclose(ours.delta_lights.value[0].numpy(), ref_point, rtol=1e-4)


@pytest.mark.parametrize("plugin", ['<spectrum type="blackbody" name="radiance"><float name="temperature" value="3000"/></spectrum>',
                                    '<spectrum type="d65" name="radiance"><float name="temperature" value="3000"/></spectrum>',
                                    '<spectrum type="uniform" name="radiance"><float name="value" value="-1"/></spectrum>'])
def test_bad_spectrum_plugins(tmp_path, plugin):
    path = scene_xml(tmp_path, f'<shape type="rectangle"><emitter type="area">{plugin}</emitter></shape>')
    with pytest.raises(SceneError, match=r"spectral variants|unknown parameter|>= 0") as e:
        load_scene(path)
    assert "radiance" in str(e.value)
