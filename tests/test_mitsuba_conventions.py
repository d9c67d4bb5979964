"""Mitsuba 3 conventions the loader and the emitters must follow, checked deterministically against
Mitsuba 3 (scalar_rgb): the cylinder's uv frame, the ``srgb`` spectrum plugin, spectrum plugins by
``<ref>``, and (a documented difference) the emitting side of smooth-shaded emitter meshes.

* A textured area emitter on a ``cylinder`` shows the texture where Mitsuba shows it: Mitsuba's
  cylinder frame is ``Frame3f(p1 - p0)`` (Duff et al.'s basis), which fixes where u = phi / 2pi
  starts; the loader's own completion of the axis turned u by a quarter turn (for the default
  axis), so every texture on a cylinder (emitter or BSDF) was rotated about the axis.
* ``<spectrum type="srgb">`` takes Mitsuba's ``unbounded`` flag and, without it, refuses colours
  outside [0, 1] as Mitsuba does (they loaded silently, a reflectance of 2 made energy).
* A spectrum plugin at the top level with an ``id``, used through ``<ref>``, loads as in Mitsuba
  (was "property <spectrum> cannot appear here").
* Kept on purpose (a strict xfail, docs/scenes.md "Differences from Mitsuba"): Mitsuba's area
  emitter emits on the side of the *shading* normal (``Frame3f::cos_theta(si.wi) > 0`` in the
  shading frame; ``Mesh::sample_position`` returns the interpolated normal too), ours on the winding
  side of the face normal: meshes with vertex normals tilted from the face differ near grazing
  angles, textured or not. Mitsuba also converts its light
  samples to solid angle with the shading normal's cosine, which is not their density; we keep the
  geometric one. Should the project follow Mitsuba here, the test turns green and must lose the mark.
"""
import numpy as np
import pytest
import torch

import torch_restcv as trc
from torch_restcv.accel.embree import EmbreeIntersector
from torch_restcv.errors import SceneError
from torch_restcv.tracing.surface import SceneGeometry
from torch_restcv.testing.mitsuba_ref import mitsuba_emitter_eval, mitsuba_texture
from torch_restcv.testing.scenes import texels


CYLINDERS = {
    "default": {"type": "cylinder"},
    "tilted": {"type": "cylinder", "p0": [0.2, -0.3, 0.1], "p1": [-0.4, 0.8, 0.5], "radius": 0.6},
    "down": {"type": "cylinder", "p0": [0.0, 0.0, 0.5], "p1": [0.1, 0.0, -0.5], "radius": 0.8},
}


@pytest.mark.parametrize("case", list(CYLINDERS))
def test_textured_cylinder_emitter_matches_mitsuba(mi, case):
    """Emitted radiance at ray hits on a cylinder with a bitmap radiance (nearest filter: the texel
    is exact away from texel edges) equals Mitsuba's ``si.emitter(scene).eval(si)``."""
    tex = {"type": "bitmap", "data": texels(), "filter_type": "nearest"}
    shape = CYLINDERS[case]
    ours = trc.load_scene({"type": "scene", "c": {**shape, "emitter": {"type": "area", "radiance": tex}}})
    ms = mi.load_dict({"type": "scene", "c": {**shape, "emitter": {"type": "area", "radiance": mitsuba_texture(mi, tex)}}})
    p0 = np.asarray(shape.get("p0", [0, 0, 0]), float)
    p1 = np.asarray(shape.get("p1", [0, 0, 1]), float)
    rng = np.random.default_rng(4)
    n = 300
    o = rng.normal(size=(n, 3))
    o = 4.0 * o / np.linalg.norm(o, axis=1, keepdims=True) + 0.5 * (p0 + p1)
    tgt = p0 + (p1 - p0) * rng.uniform(0.1, 0.9, (n, 1)) + rng.normal(0, 0.05, (n, 3))
    d = (tgt - o) / np.linalg.norm(tgt - o, axis=1, keepdims=True)
    geo = SceneGeometry(ours, "cpu")
    hit = EmbreeIntersector(geo.vertices, threads=1).intersect(torch.tensor(o, dtype=torch.float32),
                                                                torch.tensor(d, dtype=torch.float32))
    idx = torch.nonzero(hit.valid).flatten()
    si = geo.interaction(type(hit)(t=hit.t[idx], prim=hit.prim[idx], bary=hit.bary[idx], valid=hit.valid[idx]))
    front = (si.ng * torch.tensor(d, dtype=torch.float32)[idx]).sum(-1) < 0
    got = np.zeros((n, 3))
    got[idx.numpy()] = torch.where(front[:, None], si.emission, torch.zeros_like(si.emission)).double().numpy()
    want = mitsuba_emitter_eval(mi, ms, o, d)
    lit = want.max(1) > 0
    assert lit.sum() > 80
    # Texel edges: the tessellation moves a hit by < 1e-4 of the circumference; allow 3 % of the lanes.
    wrong = (np.abs(got - want).max(1) > 1e-4 * np.maximum(want.max(1), 1.0))
    assert wrong.mean() < 0.03, f"{case}: {int(wrong.sum())} of {n} hits see another texel than Mitsuba"


def test_srgb_spectrum_plugin_bounds_as_mitsuba(mi, tmp_path):
    """``srgb`` with ``unbounded`` loads (Mitsuba's value); without it a colour > 1 is a SceneError."""
    from torch_restcv.scene import load_scene

    def scene(body):
        p = tmp_path / "s.xml"
        p.write_text(f'<scene version="3.0.0"><shape type="rectangle"><bsdf type="diffuse">{body}</bsdf></shape></scene>')
        return p

    ok = scene('<spectrum type="srgb" name="reflectance"><rgb name="color" value="1.5, 0.2, 0.1"/>'
               '<boolean name="unbounded" value="true"/></spectrum>')
    ms = mi.load_file(str(ok))
    si = ms.ray_intersect(mi.Ray3f([0.1, 0.1, 1], [0, 0, -1]))
    ref = np.array(si.bsdf().eval(mi.BSDFContext(), si, mi.Vector3f(0, 0, 1))) * np.pi
    ours = load_scene(ok)
    assert np.allclose(ours.materials[int(ours.material_id[0])]["reflectance"]["value"], ref, rtol=1e-5)
    bad = scene('<spectrum type="srgb" name="reflectance"><rgb name="color" value="2, 0.2, 0.1"/></spectrum>')
    with pytest.raises(Exception):
        mi.load_file(str(bad))
    with pytest.raises(SceneError, match=r"\[0, 1\].*unbounded"):
        load_scene(bad)


def test_referenced_spectrum_plugin_matches_mitsuba(mi, tmp_path):
    """``<spectrum type="d65" id=...>`` / ``uniform`` at the top level, referenced as an area emitter's
    radiance, a reflectance and a point light's intensity: Mitsuba's values."""
    from torch_restcv.scene import load_scene

    p = tmp_path / "s.xml"
    p.write_text('<scene version="3.0.0"><spectrum type="d65" id="warm"><rgb name="color" value="0.8, 0.4, 0.2"/>'
                 '<float name="scale" value="2"/></spectrum><spectrum type="uniform" id="grey">'
                 '<float name="value" value="0.3"/></spectrum><shape type="rectangle"><bsdf type="diffuse">'
                 '<ref name="reflectance" id="grey"/></bsdf><emitter type="area"><ref name="radiance" id="warm"/>'
                 '</emitter></shape><emitter type="point"><point name="position" x="0" y="0" z="2"/>'
                 '<ref name="intensity" id="warm"/></emitter></scene>')
    ms = mi.load_file(str(p))
    si = ms.ray_intersect(mi.Ray3f([0.1, 0.1, 1], [0, 0, -1]))
    le = np.array(si.emitter(ms).eval(si))
    refl = np.array(si.bsdf().eval(mi.BSDFContext(), si, mi.Vector3f(0, 0, 1))) * np.pi
    point = [e for e in ms.emitters() if str(e).startswith("PointLight")][0]
    it = mi.Interaction3f()
    it.p = mi.Point3f(0, 0, 0)
    intensity = np.array(point.sample_direction(it, mi.Point2f(0.5, 0.5))[1]) * 4.0   # I / d^2 at d = 2
    ours = load_scene(p)
    assert np.allclose(ours.emission[0].numpy(), le, rtol=1e-5) and le.max() > 1.0
    assert np.allclose(ours.materials[int(ours.material_id[0])]["reflectance"]["value"], refl, rtol=1e-5)
    assert np.allclose(ours.delta_lights.value[0].numpy(), intensity, rtol=1e-4)


@pytest.mark.xfail(strict=True, reason="documented difference (docs/scenes.md): the emitting side is the face "
                   "normal's, Mitsuba's the shading normal's (emitter_hit, NEE's cos_l, the DI light table and the shifts would all change)")
def test_emitting_side_follows_the_shading_normal_as_mitsuba(mi, tmp_path):
    """One emitting triangle (face normal +z) with vertex normals tilted to (0.8, 0, 0.6): rays from
    directions between the two normals' horizons see emission in Mitsuba exactly where the shading
    normal faces them; ours must agree (``emitter_hit``'s Le)."""
    from torch_restcv.tracing.bounce import emitter_hit

    obj = tmp_path / "tilt.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0.8 0 0.6\nf 1//1 2//1 3//1\n")
    d = {"type": "scene", "m": {"type": "obj", "filename": str(obj), "bsdf": {"type": "diffuse"},
                                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}}}
    ms = mi.load_dict(d)
    r = trc.Renderer(trc.load_scene(d), trc.RenderConfig(method="pt", width=4, height=4, aovs=[], threads=1))
    ctx = r.ctx
    # Directions in the xz plane, from above the face (z > 0) towards the point (0.2, 0.2, 0).
    ang = np.radians(np.linspace(5.0, 175.0, 35))
    wo = np.stack([np.cos(ang), np.zeros_like(ang), np.sin(ang)], 1)     # towards the viewer
    p = np.array([0.2, 0.2, 0.0])
    o = p + 2.0 * wo
    want = mitsuba_emitter_eval(mi, ms, o, -wo)[:, 0]
    hit = ctx.intersector.intersect(torch.tensor(o, dtype=torch.float32), torch.tensor(-wo, dtype=torch.float32))
    assert bool(hit.valid.all())
    si = ctx.geometry.interaction(hit)
    n = len(ang)
    ev = emitter_hit(ctx, si, torch.tensor(wo, dtype=torch.float32), torch.tensor(o, dtype=torch.float32),
                     torch.ones(n), torch.ones(n, dtype=torch.bool))
    got = ev.Le[:, 0].double().numpy()
    assert 0 < (want > 0).sum() < n          # Mitsuba: dark where the shading normal faces away
    np.testing.assert_allclose(got, want, atol=1e-5)
