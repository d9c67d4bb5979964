"""Constructs found by the public-scene survey (scripts/scene_survey.py) that Mitsuba 3 accepts and that
we used to refuse: the ``projector`` emitter and the ``polarizer`` BSDF (as Mitsuba's RGB variants
render it). Mitsuba 3 (scalar_rgb) is the oracle: the same XML is loaded by both; emitter values are
compared to float tolerance and images with block z-tests against Mitsuba's ``path``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from torch_restcv.errors import SceneError
from torch_restcv.scene import load_scene
from torch_restcv.testing.scenes import grid_mesh
from torch_restcv.testing.stats import assert_pt_matches

IMG = 16


def _png(tmp_path: Path, shape=(5, 9)) -> Path:
    from PIL import Image

    rng = np.random.default_rng(3)
    path = tmp_path / "tex.png"
    Image.fromarray((rng.random((*shape, 3)) * 255).astype(np.uint8)).save(path)
    return path


FLOOR = ('<shape type="rectangle"><bsdf type="diffuse"><rgb name="reflectance" value="0.6, 0.5, 0.4"/></bsdf>'
         '<transform name="to_world"><scale value="2"/><rotate x="1" angle="-90"/></transform></shape>'
         '<shape type="cube"><transform name="to_world"><scale value="0.3"/><rotate y="1" angle="30"/>'
         '<translate y="0.3"/></transform><bsdf type="diffuse"><rgb name="reflectance" value="0.3, 0.6, 0.3"/></bsdf>'
         '</shape>')
PROJECTOR = ('<emitter type="projector">{params}<transform name="to_world"><lookat origin="-0.6, 1.5, 0.4" '
             'target="0.1, 0, -0.1" up="0.3, 1, 0"/></transform>{irradiance}</emitter>')
BITMAP = '<texture type="bitmap" name="irradiance"><string name="filename" value="{png}"/></texture>'


def _scene(tmp_path: Path, body: str, name: str = "scene.xml", depth: int = 3) -> Path:
    p = tmp_path / name
    p.write_text(f'''<scene version="3.0.0"><integrator type="path"><integer name="max_depth" value="{depth}"/></integrator>
    <sensor type="perspective"><float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0, 1.2, 3.2" target="0, 0.2, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="{IMG}"/><integer name="height" value="{IMG}"/>
        <rfilter type="box"/></film></sensor>{body}</scene>''')
    return p


PROJECTOR_CASES = {
    "constant_fov_x": ('<float name="fov" value="40"/>', '<rgb name="irradiance" value="2, 3, 4"/>'),
    "bitmap_fov_y_scale": ('<float name="fov" value="50"/><string name="fov_axis" value="y"/>'
                           '<float name="scale" value="3"/>', BITMAP),
    "bitmap_focal_length": ('<string name="focal_length" value="35mm"/>', BITMAP),
    "bitmap_nearest_diagonal": ('<float name="fov" value="60"/><string name="fov_axis" value="diagonal"/>',
                                BITMAP.replace("</texture>", '<string name="filter_type" value="nearest"/></texture>')),
}


@pytest.mark.parametrize("case", sorted(PROJECTOR_CASES))
def test_projector_matches_mitsuba_sample_direction(mi, tmp_path, case):
    """Li of a projector equals Mitsuba's ``sample_direction`` weight (pdf 1) at points inside and outside
    its frustum: the image's uv from the perspective projection over the x field of view (Mitsuba's
    ``parse_fov`` with the image's aspect ratio), pi E(uv) scale / (z_local^2 cos), 0 outside."""
    params, irr = PROJECTOR_CASES[case]
    path = _scene(tmp_path, FLOOR + PROJECTOR.format(params=params, irradiance=irr.format(png=_png(tmp_path))))
    em = mi.load_file(str(path)).emitters()[0]
    rng = np.random.default_rng(7)
    p = rng.uniform(-1.0, 1.0, (400, 3)) * [1.5, 0.4, 1.5]
    ref = np.empty((len(p), 3))
    for i in range(len(p)):
        it = mi.Interaction3f()
        it.p = mi.Point3f(p[i])
        ref[i] = np.array(em.sample_direction(it, mi.Point2f(0.5, 0.5))[1])
    ours = load_scene(path).delta_lights.sample(torch.tensor(p), torch.zeros(len(p), dtype=torch.float64)).Li.numpy()
    lit = ref.max(1) > 0
    assert 0.1 < lit.mean() < 0.9
    np.testing.assert_allclose(ours, ref, rtol=2e-4, atol=1e-5)


def test_projector_errors(tmp_path):
    with pytest.raises(SceneError, match="unknown or unsupported parameter.*cutoff_angle"):
        load_scene(_scene(tmp_path, FLOOR + PROJECTOR.format(params='<float name="cutoff_angle" value="3"/>',
                                                             irradiance="")))
    with pytest.raises(SceneError, match="fov must be in"):
        load_scene(_scene(tmp_path, FLOOR + PROJECTOR.format(params='<float name="fov" value="190"/>', irradiance="")))


def _against_mitsuba(mi, path: Path, label: str, spp: int = 256, passes: int = 8) -> None:
    """Block z-test of our jittered ``pt`` against Mitsuba's ``path`` on the same file."""
    from torch_restcv.testing.mitsuba_ref import mitsuba_passes

    import torch_restcv as trc

    ref, ref_var = mitsuba_passes(mi, path, passes, 64)
    scene = load_scene(path)
    cfg = trc.RenderConfig(method="pt", width=IMG, height=IMG, jitter=True, seed=3, aovs=[])
    ours = trc.render_reference(scene, cfg, spp=spp, passes=passes)
    assert ref.sum() > 0
    # blocks black in both (outside every light) agree exactly and are left out
    assert_pt_matches(ours, {"color": ref, "variance": ref_var}, label, block_bound=4.5, mean_z2=None, black_blocks=True)


def test_projector_pt_matches_mitsuba_render(mi, tmp_path):
    """A textured projector lighting a floor and a cube: our ``pt`` against Mitsuba's render (direct
    and one bounce)."""
    body = FLOOR + PROJECTOR.format(params='<float name="fov" value="45"/><float name="scale" value="2"/>',
                                    irradiance=BITMAP.format(png=_png(tmp_path)))
    _against_mitsuba(mi, _scene(tmp_path, body), "projector")


POLARIZER = ('<shape type="rectangle"><bsdf type="polarizer">{params}</bsdf><transform name="to_world">'
             '<scale value="0.6"/><translate y="0.5" z="1.2"/></transform></shape>')
LIGHT = ('<shape type="rectangle"><emitter type="area"><rgb name="radiance" value="6, 5, 4"/></emitter>'
         '<transform name="to_world"><scale value="0.5"/><rotate x="1" angle="90"/><translate y="1.8"/></transform>'
         '</shape>')


def test_polarizer_pt_matches_mitsuba_render(mi, tmp_path):
    """Two polarizer sheets (one with an rgb transmittance) in front of the camera and one under the light:
    Mitsuba's RGB variants pass light through with weight 0.5 x transmittance (a null-like delta vertex;
    ``theta`` has no effect without polarisation). Our ``pt`` against Mitsuba's render."""
    sheets = (POLARIZER.format(params='<spectrum name="theta" value="90"/>')
              + POLARIZER.format(params='<rgb name="transmittance" value="0.9, 0.5, 0.2"/>').replace(
                  '<translate y="0.5" z="1.2"/>', '<translate x="0.3" y="0.2" z="1.6"/>')
              + POLARIZER.format(params="").replace('<scale value="0.6"/><translate y="0.5" z="1.2"/>',
                                                    '<scale value="0.7"/><rotate x="1" angle="90"/><translate y="1.5"/>'))
    path = _scene(tmp_path, FLOOR + LIGHT + sheets, depth=5)
    scene = load_scene(path)
    assert [m["type"] for m in scene.materials].count("thindielectric") == 3
    _against_mitsuba(mi, path, "polarizer")


def test_polarizer_errors(tmp_path):
    png = _png(tmp_path)
    with pytest.raises(SceneError, match="textured polarizer transmittance"):
        load_scene(_scene(tmp_path, FLOOR + LIGHT + POLARIZER.format(
            params=f'<texture type="bitmap" name="transmittance"><string name="filename" value="{png}"/></texture>')))
    with pytest.raises(SceneError, match="unknown parameter.*for a polarizer"):
        load_scene(_scene(tmp_path, FLOOR + LIGHT + POLARIZER.format(params='<float name="alpha" value="0.1"/>')))


@pytest.mark.parametrize("method", ["restir_di", "restcv_di", "restir_pt", "restcv"])
def test_reuse_methods_render_projector_and_polarizer(tmp_path, method):
    """Every method renders both constructs (the projector is reached through ``DeltaLights.connect`` by
    all of them; the polarizer is a thin pane of index 1): finite images whose mean agrees with ``pt``'s
    (direct light only for the DI methods) within 4 standard errors of the method's own spread.

    The spread comes from R independent sequences (``replicas``). One sequence's frames are correlated by the
    temporal reuse, so their mean can sit 10-15 % off for many frames: a single-sequence test with a fixed
    tolerance would have to be loose, and the reuse radius alone moved it across a 15 % bound."""
    import torch_restcv as trc

    body = (FLOOR + LIGHT + POLARIZER.format(params="")
            + PROJECTOR.format(params='<float name="fov" value="45"/>', irradiance=BITMAP.format(png=_png(tmp_path))))
    scene = load_scene(_scene(tmp_path, body))
    depth = 2 if method.endswith("_di") else None     # the DI methods render direct light only
    ref = trc.render_reference(scene, trc.RenderConfig(method="pt", width=IMG, height=IMG, seed=1, aovs=[],
                                                       max_depth=depth), spp=1024, passes=4).color.numpy()
    R = 64   # standard error of the mean: 0.5 % (DI methods), 1.5 % (path methods), so 4 SE is a 2-6 % bias
    r = trc.Renderer(scene, trc.RenderConfig(method=method, width=IMG, height=IMG, seed=2, aovs=[], max_depth=depth,
                                             replicas=R))
    frames = np.stack([r.render_frame().color.numpy() for _ in range(6)])   # (6, R, H, W, 3)
    assert np.isfinite(frames).all()
    per_sequence = frames[2:].mean(axis=(0, 2, 3, 4))                     # frames 2-5 of each sequence, (R,)
    se = per_sequence.std(ddof=1) / np.sqrt(R)
    z = (per_sequence.mean() - ref.mean()) / se
    assert se > 0 and abs(z) < 4, f"{method}: mean {per_sequence.mean():.5f} vs pt {ref.mean():.5f}, z = {z:.2f}"


# ---- Perspective sensors with a principal point offset (Blender exports write it) --------------------
PPO_CASES = [  # (width, height, fov_axis, offset x, offset y)
    (40, 24, "x", 0.1, -0.05),
    (24, 40, "y", -0.2, 0.15),
    (32, 32, "diagonal", 0.0, -0.0),
]


@pytest.mark.parametrize("case", range(len(PPO_CASES)))
def test_principal_point_offset_rays_match_mitsuba(mi, tmp_path, case):
    """Rays of a ``perspective`` sensor with ``principal_point_offset_x`` / ``_y`` equal Mitsuba's
    ``sample_ray``; projecting the rays' points back to the film gives the film positions again (the
    reprojection and motion vectors of the reuse methods)."""
    from torch_restcv.scene.camera import generate_rays, project_to_film

    W, H, axis, px, py = PPO_CASES[case]
    path = tmp_path / "ppo.xml"
    path.write_text(f'''<scene version="3.0.0"><shape type="rectangle"/>
    <sensor type="perspective"><float name="fov" value="50"/><string name="fov_axis" value="{axis}"/>
        <float name="principal_point_offset_x" value="{px}"/><float name="principal_point_offset_y" value="{py}"/>
        <float name="near_clip" value="0.05"/>
        <transform name="to_world"><lookat origin="1, 2, 3" target="0, 0.5, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="{W}"/><integer name="height" value="{H}"/></film>
    </sensor></scene>''')
    sensor = mi.load_file(str(path)).sensors()[0]
    cam = load_scene(path).camera
    assert cam.principal_point == (px, py)
    rng = np.random.default_rng(case)
    uv = rng.random((64, 2))
    o_mi, d_mi = [], []
    for u in uv.tolist():
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.ScalarPoint2f(*u), mi.ScalarPoint2f(0.5, 0.5))
        o_mi.append(np.array(ray.o))
        d_mi.append(np.array(ray.d))
    xy = torch.from_numpy(uv).float() * torch.tensor([float(W), float(H)])
    o, d = generate_rays(cam, xy, W, H)
    np.testing.assert_allclose(o.double().numpy(), np.array(o_mi), atol=2e-5)
    np.testing.assert_allclose(d.double().numpy(), np.array(d_mi), atol=2e-5)
    back, front = project_to_film(cam, o + 2.0 * d, W, H)
    assert bool(front.all())
    np.testing.assert_allclose(back.numpy(), xy.numpy(), atol=2e-3)


def test_principal_point_offset_only_on_perspective(tmp_path):
    """Mitsuba's thinlens and orthographic sensors have no principal point offset (an unused parameter)."""
    path = tmp_path / "thin.xml"
    path.write_text('''<scene version="3.0.0"><shape type="rectangle"/><sensor type="thinlens">
        <float name="aperture_radius" value="0.1"/><float name="principal_point_offset_x" value="0.1"/></sensor></scene>''')
    with pytest.raises(SceneError, match="principal_point_offset_x"):
        load_scene(path)


# ---- Scenes without shapes (Mitsuba loads them: its test stubs, environment-only scenes) -------------
@pytest.mark.parametrize("sky", ["", '<emitter type="constant"><rgb name="radiance" value="0.3, 0.5, 0.7"/></emitter>'])
def test_scene_without_shapes(mi, tmp_path, sky):
    """A scene without shapes loads, as in Mitsuba: ``pt`` renders what Mitsuba renders (black, or the
    constant environment); the reuse methods refuse it with a ConfigError naming why."""
    import torch_restcv as trc

    path = tmp_path / "empty.xml"
    path.write_text(f'<scene version="3.0.0"><integrator type="path"/>{sky}<sensor type="perspective">'
                    '<film type="hdrfilm"><integer name="width" value="6"/><integer name="height" value="4"/>'
                    '</film></sensor></scene>')
    ref = np.array(mi.render(mi.load_file(str(path)), spp=4), dtype=np.float64)[..., :3]
    scene = load_scene(path)
    ours = trc.Renderer(scene, trc.RenderConfig(method="pt", spp=2)).render_frame().color.numpy()
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    for method in ("restir_di", "restir_pt", "restcv"):
        with pytest.raises(trc.ConfigError, match="no shapes"):
            trc.Renderer(scene, trc.RenderConfig(method=method))


# ---- rawconstant textures (Mitsuba's test scenes use one as a constant normal map) ---------------------
@pytest.mark.parametrize("normal", ["0.5, 0.5, 1.0", "0.75, 0.4, 0.85"])
def test_rawconstant_normal_map_matches_mitsuba(mi, tmp_path, normal):
    """A ``normalmap`` whose normals are a ``rawconstant`` vector (the identity (0.5, 0.5, 1) and a tilted
    one) under a rough plastic floor: it is the 1 x 1 raw bitmap of that value; our ``pt`` against
    Mitsuba's render."""
    floor = ('<shape type="rectangle"><bsdf type="normalmap"><texture type="rawconstant" name="normalmap">'
             f'<vector name="value" value="{normal}"/></texture><bsdf type="roughplastic">'
             '<rgb name="diffuse_reflectance" value="0.5, 0.3, 0.2"/><float name="alpha" value="0.3"/></bsdf></bsdf>'
             '<transform name="to_world"><scale value="2"/><rotate x="1" angle="-90"/></transform></shape>')
    path = _scene(tmp_path, floor + LIGHT.replace('<translate y="1.8"/>', '<rotate z="1" angle="25"/><translate x="0.4" y="1.2"/>'))
    spec = load_scene(path).materials[0]["normalmap"]
    assert spec["data"].shape == (1, 1, 3) and spec["raw"]
    _against_mitsuba(mi, path, f"rawconstant normal {normal}")


def test_rawconstant_errors(tmp_path):
    floor = ('<shape type="rectangle"><bsdf type="normalmap"><texture type="rawconstant" name="normalmap">'
             '<string name="value" value="up"/></texture><bsdf type="diffuse"/></bsdf></shape>')
    with pytest.raises(SceneError, match="rawconstant 'value'"):
        load_scene(_scene(tmp_path, floor))


# ---- A one-channel mesh attribute as a blend weight / opacity (Mitsuba's eval_1) ---------------------
def _face_attr_ply(path: Path, n: int = 5) -> Path:
    """An n x n vertex grid in z = 0 with a one-channel face attribute ``k_x`` (-> ``face_k``) and a
    face colour ``f_r f_g f_b`` (-> ``face_f_color``); ASCII PLY."""
    rng = np.random.default_rng(5)
    V, F = grid_mesh(n)
    k, col = rng.random(len(F)), rng.random((len(F), 3))
    lines = ["ply", "format ascii 1.0", f"element vertex {len(V)}", "property float x", "property float y",
             "property float z", f"element face {len(F)}", "property list uchar int vertex_indices",
             "property float k_x", "property float f_r", "property float f_g", "property float f_b", "end_header"]
    lines += [" ".join(f"{x:.6f}" for x in v) for v in V]
    lines += [f"3 {a} {b} {c} {k[i]:.6f} " + " ".join(f"{x:.6f}" for x in col[i]) for i, (a, b, c) in enumerate(F)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("kind", ["blendbsdf", "mask"])
def test_mesh_attribute_weight_matches_mitsuba(mi, tmp_path, kind):
    """A ``blendbsdf`` weight / ``mask`` opacity read from a one-channel face attribute: the BSDF value
    at hits on the grid equals Mitsuba's (its ``eval_1`` of the attribute)."""
    import torch_restcv as trc
    from torch_restcv.accel import EmbreeIntersector
    from torch_restcv.materials import MaterialTable
    from torch_restcv.tracing.surface import SceneGeometry

    ply = _face_attr_ply(tmp_path / "grid.ply")
    red = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.1, 0.1]}}
    blue = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.1, 0.2, 0.9]}}
    attr = {"type": "mesh_attribute", "name": "face_k"}
    bsdf = ({"type": "blendbsdf", "weight": attr, "a": red, "b": blue} if kind == "blendbsdf"
            else {"type": "mask", "opacity": attr, "bsdf": red})
    scene_d = {"type": "scene", "grid": {"type": "ply", "filename": str(ply), "bsdf": bsdf}}
    rng = np.random.default_rng(9)
    n = 200
    o = np.concatenate([rng.uniform(-0.95, 0.95, (n, 2)), np.full((n, 1), 2.0)], axis=1)
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    scene = trc.load_scene(scene_d)
    geo = SceneGeometry(scene, "cpu")
    hit = EmbreeIntersector(geo.vertices).intersect(torch.from_numpy(o).float(), torch.from_numpy(d).float())
    assert bool(hit.valid.all())
    table = MaterialTable(scene.materials)
    ours_bsdf = table.at(geo.interaction(hit), in_range=True)
    wo = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float32).expand(n, 3)
    wi = torch.tensor([[0.3, 0.2, 0.9327379]], dtype=torch.float32).expand(n, 3)
    ours = ours_bsdf.eval_pdf(wo, wi)[0].numpy()
    mscene = mi.load_dict(scene_d)
    shape = mscene.shapes()[0]
    ref = np.zeros((n, 3))
    for j in range(n):
        msi = mscene.ray_intersect(mi.Ray3f(mi.Point3f(*o[j]), mi.Vector3f(*d[j])))
        msi.wi = mi.Vector3f(0.0, 0.0, 1.0)
        ref[j] = np.array(shape.bsdf().eval(mi.BSDFContext(), msi, mi.Vector3f(0.3, 0.2, 0.9327379)))
    assert np.ptp(ref[:, 0]) > 0.05                       # the weight does vary over the faces
    np.testing.assert_allclose(ours, ref, rtol=1e-4, atol=1e-5)


def test_mesh_attribute_weight_needs_one_channel(tmp_path):
    ply = _face_attr_ply(tmp_path / "grid.ply")
    bsdf = {"type": "blendbsdf", "weight": {"type": "mesh_attribute", "name": "face_f_color"},
            "a": {"type": "diffuse"}, "b": {"type": "conductor"}}
    with pytest.raises(SceneError, match="one-channel attribute"):
        load_scene({"type": "scene", "grid": {"type": "ply", "filename": str(ply), "bsdf": bsdf}})
