"""Seeded random test scenes written as Mitsuba 3 XML + binary PLY, so that Mitsuba renders the same file.

A scene is a pure function of its seed (``numpy.random.default_rng(seed)``): the same seed writes the
same bytes. It is either a closed ``room`` (six inward-facing walls, the camera inside) or an ``open``
scene (a ground plane, everything else escapes to black), holding 2-4 low-poly objects and 1-4 area
lights::

    from torch_restcv.testing import generate_scene
    rs = generate_scene(7, "out/scenes")             # -> RandomScene
    scene = trc.load_scene(rs.xml)                   # our loader; mi.load_file(str(rs.xml)) in Mitsuba
    r = trc.Renderer(scene, cfg, animation=rs.animation)

What is randomised (every draw comes from the one generator, in a fixed order):

================  ==================================================================================
objects           icosphere (0-1 subdivisions), box, cylinder, cone, convex hull of random points or a
                  bumpy icosphere; placed by a random ``to_world`` (rotation, mildly non-uniform scale)
shading normals   ``file`` (vertex normals written in the PLY), ``computed`` (none in the file: both
                  renderers compute angle-weighted vertex normals) or ``face`` (``face_normals=true``)
BSDFs             every entry of :data:`BSDFS`, one-sided or wrapped in ``twosided`` where Mitsuba
                  allows it (not around transmissive BSDFs); walls and ground draw from the opaque ones
lights            1-4 emitting quads or icospheres; saturated colours (HSV saturation 0.6-1), sizes
                  and radiance scales log-uniform over 100x (radiance) and 10x (size)
textured lights   opt-in (``textured_emitters=True``; own generator): the quad lights become ``rectangle``
                  shapes whose radiance is a 2-8 texel EXR bitmap (texels: the drawn radiance times
                  0.1-1.9, hue-shifted; bilinear or nearest filtering)
delta lights      opt-in (``delta_lights=True``; drawn from their own generator, so the rest of the
                  scene is the one without them): 1-3 ``point`` / ``spot`` lights inside the scene
                  (a spot aimed near the scene's centre, cutoff 20-60 degrees) and, in open scenes, a
                  ``directional`` light from above; powers log-uniform over 30x
lighting          ``lights=`` one of :data:`LIGHTINGS` (default ``area``): which kinds of emitter light the
                  scene. Without ``area`` the area lights are drawn but not written (the rest of the
                  scene stays the same); ``environment`` is an ``envmap`` (a 16 x 8 EXR sky with one
                  bright sun patch, its own generator) and ``constant`` a constant environment; with
                  either, a room loses its ceiling so that the sky lights it; ``all`` is textured and
                  untextured area lights, the envmap and delta lights together
camera            perspective, ``fov`` 35-70 degrees about x, looking from a random point at the scene
motion            optional: camera keyframes (a small dolly and pan) and one or two moving objects
                  (possibly a light), as an animation dict (:mod:`torch_restcv.scene.animation`)
================  ==================================================================================

The film uses a ``box`` reconstruction filter (Mitsuba's default is gaussian) and the integrator is
``path`` with the drawn ``max_depth``. Mitsuba renders the static file (frame 0); the animation is
for our temporal methods only.

To add a BSDF type: add a function ``rng -> plugin dict`` to :data:`BSDFS` (and its name to
:data:`TRANSMISSIVE` if it transmits, which keeps it out of ``twosided`` and off the walls).
"""
from __future__ import annotations

import colorsys
import dataclasses
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..io.atomic import atomic_write

__all__ = ["BSDFS", "LIGHTINGS", "TRANSMISSIVE", "RandomScene", "generate_scene", "lighting_flags", "random_bsdf",
           "plugin_xml"]

Rng = np.random.Generator

# ---- Lighting table ---------------------------------------------------------------------------------
#: Every combination of emitter kinds the generator writes (``generate_scene(lights=...)``): each
#: reuse method must render each of them (tests/test_random_scenes.py).
LIGHTINGS = ("area", "textured", "delta", "area+delta", "environment", "environment+delta", "constant",
             "constant+delta", "all")


def lighting_flags(lights: str) -> dict[str, bool]:
    """What a :data:`LIGHTINGS` entry writes: ``area`` (the drawn area lights), ``textured`` (their quads
    textured), ``delta`` (point / spot / directional lights), ``envmap`` and ``constant`` (environments)."""
    if lights not in LIGHTINGS:
        raise ValueError(f"generate_scene: lights must be one of {LIGHTINGS}, got {lights!r}")
    parts = set(lights.split("+"))
    every = lights == "all"
    return {"area": every or bool(parts & {"area", "textured"}), "textured": every or "textured" in parts,
            "delta": every or "delta" in parts, "envmap": every or "environment" in parts, "constant": "constant" in parts}


# ---- BSDF table ------------------------------------------------------------------------------------
_CONDUCTORS = ("Au", "Cu", "Ag", "Al", "Cr", "W")


def _albedo(rng: Rng, lo: float = 0.05, hi: float = 0.9) -> list[float]:
    return [round(float(v), 4) for v in rng.uniform(lo, hi, 3)]


def _alpha(rng: Rng) -> float:
    return round(float(math.exp(rng.uniform(math.log(0.05), math.log(0.6)))), 4)


def _conductor_ior(rng: Rng) -> dict[str, Any]:
    """A named conductor, or an explicit (eta, k) pair."""
    if rng.random() < 0.7:
        return {"material": str(rng.choice(_CONDUCTORS))}
    return {"eta": _albedo(rng, 0.2, 1.8), "k": _albedo(rng, 1.5, 4.0)}


def _diffuse(rng: Rng) -> dict:
    return {"type": "diffuse", "reflectance": _albedo(rng)}


def _roughconductor(rng: Rng) -> dict:
    return {"type": "roughconductor", "distribution": str(rng.choice(["ggx", "beckmann"])), "alpha": _alpha(rng),
            **_conductor_ior(rng)}


def _conductor(rng: Rng) -> dict:
    return {"type": "conductor", **_conductor_ior(rng)}


def _roughplastic(rng: Rng) -> dict:
    return {"type": "roughplastic", "distribution": str(rng.choice(["ggx", "beckmann"])), "alpha": _alpha(rng),
            "int_ior": round(float(rng.uniform(1.3, 1.8)), 3), "diffuse_reflectance": _albedo(rng),
            "nonlinear": bool(rng.random() < 0.3)}


def _plastic(rng: Rng) -> dict:
    return {"type": "plastic", "int_ior": round(float(rng.uniform(1.3, 1.8)), 3), "diffuse_reflectance": _albedo(rng),
            "nonlinear": bool(rng.random() < 0.3)}


def _dielectric(rng: Rng) -> dict:
    return {"type": "dielectric", "int_ior": round(float(rng.uniform(1.3, 1.8)), 3)}


#: name -> ``rng -> Mitsuba plugin dict`` (keys as in Mitsuba 3; values float, int, bool, str, RGB list).
BSDFS: dict[str, Callable[[Rng], dict]] = {
    "diffuse": _diffuse,
    "roughconductor": _roughconductor,
    "conductor": _conductor,
    "roughplastic": _roughplastic,
    "plastic": _plastic,
    "dielectric": _dielectric,
}
#: BSDFs with a transmission lobe: Mitsuba's ``twosided`` refuses them, and they are not used for walls.
TRANSMISSIVE = frozenset({"dielectric"})


def random_bsdf(rng: Rng, types: tuple[str, ...] | None = None) -> dict:
    """A random BSDF plugin dict from ``types`` (default: all of :data:`BSDFS`); opaque ones are wrapped
    in ``twosided`` with probability 1/2."""
    names = tuple(BSDFS) if types is None else types
    name = str(names[int(rng.integers(len(names)))])
    bsdf = BSDFS[name](rng)
    if name not in TRANSMISSIVE and rng.random() < 0.5:
        bsdf = {"type": "twosided", "bsdf": bsdf}
    return bsdf


# ---- XML --------------------------------------------------------------------------------------------
def _num(v: float) -> str:
    return f"{float(v):.9g}"


def plugin_xml(tag: str, d: dict, parent: ET.Element | None = None) -> ET.Element:
    """Mitsuba XML element ``<tag type=...>`` of a plugin dict: floats, ints, bools, strings, RGB lists,
    (4, 4) ``to_world`` arrays and nested plugin dicts (whose tag is their key, e.g. ``bsdf``)."""
    el = ET.Element(tag) if parent is None else ET.SubElement(parent, tag)
    el.set("type", d["type"])
    if "id" in d:
        el.set("id", d["id"])
    for k, v in d.items():
        if k in ("type", "id"):
            continue
        if isinstance(v, dict) and v.get("type") in ("bitmap", "checkerboard"):
            plugin_xml("texture", v, el).set("name", k)   # a texture parameter: <texture name="radiance" ...>
        elif isinstance(v, dict):
            plugin_xml(k.split(":")[0], v, el)       # "bsdf:2" style keys allow several children of one tag
        elif k == "to_world":
            t = ET.SubElement(el, "transform", name=k)
            ET.SubElement(t, "matrix", value=" ".join(_num(x) for x in np.asarray(v, float).reshape(-1)))
        elif isinstance(v, bool):
            ET.SubElement(el, "boolean", name=k, value=str(v).lower())
        elif isinstance(v, (int, np.integer)):
            ET.SubElement(el, "integer", name=k, value=str(int(v)))
        elif isinstance(v, (float, np.floating)):
            ET.SubElement(el, "float", name=k, value=_num(v))
        elif isinstance(v, str):
            ET.SubElement(el, "string", name=k, value=v)
        elif isinstance(v, (list, tuple)) and len(v) == 3:
            ET.SubElement(el, "rgb", name=k, value=", ".join(_num(x) for x in v))
        else:
            raise TypeError(f"plugin_xml: {tag}.{k}: cannot write {type(v).__name__} {v!r}")
    return el


# ---- Geometry ---------------------------------------------------------------------------------------
def _rotation(rng: Rng) -> np.ndarray:
    """A uniformly random 3 x 3 rotation (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _affine(lin: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = lin, t
    return m


def _look_at(origin, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Mitsuba's ``lookat``: camera-to-world with local +Z towards the target and +X = up x dir (image left)."""
    o, t = np.asarray(origin, float), np.asarray(target, float)
    d = (t - o) / np.linalg.norm(t - o)
    left = np.cross(np.asarray(up, float), d)
    left /= np.linalg.norm(left)
    return _affine(np.stack([left, np.cross(d, left), d], 1), o)


def _object_mesh(rng: Rng):
    """A low-poly trimesh in the unit ball, and its kind."""
    import trimesh

    kind = str(rng.choice(["icosphere", "box", "cylinder", "cone", "hull", "bumpy"]))
    if kind == "icosphere":
        m = trimesh.creation.icosphere(subdivisions=int(rng.integers(0, 2)), radius=1.0)
    elif kind == "box":
        m = trimesh.creation.box(extents=(1.4, 1.4, 1.4))
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=0.8, height=1.4, sections=int(rng.integers(5, 10)))
    elif kind == "cone":
        m = trimesh.creation.cone(radius=0.9, height=1.5, sections=int(rng.integers(5, 10)))
        m.apply_translation([0.0, 0.0, -0.5])
    elif kind == "hull":
        m = trimesh.convex.convex_hull(rng.normal(size=(int(rng.integers(8, 16)), 3)))
        m.apply_scale(1.0 / np.abs(m.vertices).max())
    else:
        m = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
        m.vertices *= rng.uniform(0.7, 1.0, (len(m.vertices), 1))
    return trimesh.Trimesh(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64), process=False), kind


def _quad(size_x: float, size_y: float):
    """A quad in the local xy plane, normal +z (counter-clockwise winding), as (vertices, faces)."""
    x, y = 0.5 * size_x, 0.5 * size_y
    v = np.array([[-x, -y, 0], [x, -y, 0], [x, y, 0], [-x, y, 0]], float)
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int64)


def _write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, normals: bool) -> None:
    """Binary little-endian PLY via trimesh; ``normals``: also write trimesh's smooth vertex normals."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=normals, include_attributes=False)
    atomic_write(path, lambda p: p.write_bytes(data))


# ---- The scene ----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RandomScene:
    """A generated scene: its files and what was drawn.

    ``xml`` loads in both renderers. ``animation`` (None when static) is the dict form of
    :class:`~torch_restcv.scene.animation.Animation` for ``frames`` frames: its keyframes span frames
    0..``frames``-1 and hold afterwards. ``summary`` lists the shapes with their BSDFs, normals and
    lights (for tables and failure reports).
    """

    seed: int
    xml: Path
    kind: str
    width: int
    height: int
    max_depth: int
    frames: int
    animation: dict | None
    summary: dict

    def digest(self) -> str:
        """SHA-256 over the names and bytes of the scene's files (sorted): what a stored reference was made from."""
        import hashlib

        h = hashlib.sha256()
        for p in sorted(self.xml.parent.iterdir()):
            h.update(p.name.encode())
            h.update(p.read_bytes())
        return h.hexdigest()

    def load(self, frame: int | None = None, device="cpu"):
        """Our :class:`~torch_restcv.scene.Scene` of the file; with ``frame``, posed as the animation has
        it at that frame (camera and moved shapes), e.g. the reference for a sequence's frame."""
        from ..scene.animation import parse_animation
        from ..scene.loader import load_scene

        scene = load_scene(self.xml, device=device)
        if frame is None or self.animation is None:
            return scene
        return parse_animation(self.animation).pose(scene, frame)


def generate_scene(seed: int, out_dir: str | Path, *, width: int = 16, height: int = 16, kind: str | None = None,
                   max_depth: int | None = None, motion: bool | None = None, frames: int = 24,
                   delta_lights: bool = False, textured_emitters: bool = False, lights: str | None = None
                   ) -> RandomScene:
    """Write random scene ``seed`` as ``<out_dir>/scene_<seed>/scene.xml`` + PLY files (atomically).

    Args:
        seed: the scene; the same seed (and arguments) writes the same files.
        width, height: film size.
        kind: ``room`` or ``open`` (default: drawn).
        max_depth: the integrator's ``max_depth`` (default: drawn from 3-4).
        motion: add camera and object motion (default: drawn, probability 1/2).
        frames: length of the motion (keyframes at frames 0 and ``frames`` - 1).
        delta_lights: add point / spot / directional lights (see the module table).
        textured_emitters: texture the quad lights (see the module table).
        lights: the lighting, one of :data:`LIGHTINGS` (see the module table); ``None``: area lights,
            with ``delta_lights`` / ``textured_emitters`` as given (which a given ``lights`` overrides).
    """
    if lights is None:
        flags = {"area": True, "textured": bool(textured_emitters), "delta": bool(delta_lights), "envmap": False,
                 "constant": False}
    else:
        flags = lighting_flags(lights)
    delta_lights, textured_emitters = flags["delta"], flags["textured"]
    sky = flags["envmap"] or flags["constant"]
    rng = np.random.default_rng([0x5CE9E, int(seed)])
    folder = Path(out_dir) / f"scene_{int(seed)}"
    kind = kind or str(rng.choice(["room", "open"]))
    if kind not in ("room", "open"):
        raise ValueError(f"generate_scene: kind must be 'room' or 'open', got {kind!r}")
    depth = int(max_depth if max_depth is not None else rng.integers(3, 5))
    draw_motion = bool(rng.random() < 0.5)       # drawn always, so that ``motion`` changes nothing else
    moving = draw_motion if motion is None else bool(motion)
    opaque = tuple(n for n in BSDFS if n not in TRANSMISSIVE)
    rng_tex = np.random.default_rng([0x5CE9E, int(seed), 2]) if textured_emitters else None
    root = ET.Element("scene", version="3.0.0")
    summary: dict[str, list] = {"shapes": [], "lights": []}

    def add_mesh(name: str, vertices, faces, to_world, bsdf: dict, normals: str, emitter: dict | None = None):
        if emitter is not None and not flags["area"]:
            return                                   # drawn (the same scene otherwise) but not written
        _write_ply(folder / f"{name}.ply", vertices, faces, normals == "file")
        shape = {"type": "ply", "id": name, "filename": f"{name}.ply", "to_world": to_world}
        if normals == "face":
            shape["face_normals"] = True
        shape["bsdf"] = bsdf
        if emitter is not None:
            shape["emitter"] = emitter
        plugin_xml("shape", shape, root)
        summary["lights" if emitter is not None else "shapes"].append(
            {"name": name, "bsdf": bsdf["type"] if bsdf["type"] != "twosided" else "twosided " + bsdf["bsdf"]["type"],
             "normals": normals, **({"radiance": emitter["radiance"]} if emitter else {})})

    # ---- Enclosure: room walls (inward normals) or a ground plane ----
    half = rng.uniform(1.0, 2.0, 3) if kind == "room" else np.array([2.0, 1.0, 2.0])
    floor_y = -half[1]
    if kind == "room":
        hx, hy, hz = half
        walls = {  # name: (rotation taking local +z to the inward normal, centre, quad size)
            "floor": (np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), [0, -hy, 0], (2 * hx, 2 * hz)),
            "ceiling": (np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), [0, hy, 0], (2 * hx, 2 * hz)),
            "back": (np.eye(3), [0, 0, -hz], (2 * hx, 2 * hy)),
            "front": (np.diag([-1.0, 1.0, -1.0]), [0, 0, hz], (2 * hx, 2 * hy)),
            "left": (np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]), [-hx, 0, 0], (2 * hz, 2 * hy)),
            "right": (np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]]), [hx, 0, 0], (2 * hz, 2 * hy)),
        }
        for name, (rot, centre, size) in walls.items():
            v, f = _quad(*size)
            bsdf = random_bsdf(rng, opaque)
            if not (sky and name == "ceiling"):      # under a sky the room is open at the top
                add_mesh(name, v, f, _affine(rot.astype(float), centre), bsdf, "computed")
    else:
        v, f = _quad(12.0, 12.0)
        rot = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)
        add_mesh("ground", v, f, _affine(rot, [0, floor_y, 0]), random_bsdf(rng, opaque), "computed")

    # ---- Objects: low-poly meshes standing on the floor ----
    n_obj = int(rng.integers(2, 5))
    for i in range(n_obj):
        mesh, mkind = _object_mesh(rng)
        size = float(rng.uniform(0.25, 0.5)) * float(min(half[0], half[2]))
        lin = _rotation(rng) @ np.diag(size * rng.uniform(0.75, 1.25, 3))
        lo = (np.asarray(mesh.vertices) @ lin.T)[:, 1].min()
        xz = rng.uniform(-0.6, 0.6, 2) * half[[0, 2]]
        lift = float(rng.uniform(0.0, 0.5)) * half[1]
        t = [xz[0], floor_y - lo + lift, xz[1]]
        normals = str(rng.choice(["file", "computed", "face"]))
        add_mesh(f"object{i}_{mkind}", mesh.vertices, mesh.faces, _affine(lin, t), random_bsdf(rng), normals)

    # ---- Area lights: saturated colours, radiance over 100x, sizes over 10x ----
    n_lights = int(rng.integers(1, 5))
    top = half[1] * (0.98 if kind == "room" else 1.8)
    for i in range(n_lights):
        rgb = np.array(colorsys.hsv_to_rgb(float(rng.random()), float(rng.uniform(0.6, 1.0)), 1.0))
        size = 0.15 * float(min(half[0], half[2])) * 10 ** float(rng.uniform(0.0, 1.0))
        radiance = [round(float(x), 5) for x in rgb * 2.0 * 10 ** float(rng.uniform(0.0, 2.0)) / size]
        emitter = {"type": "area", "radiance": radiance}
        centre = [*(rng.uniform(-0.7, 0.7, 1) * half[0]), top, *(rng.uniform(-0.7, 0.7, 1) * half[2])]
        if rng.random() < 0.7:                   # a quad facing down, tilted by up to 30 degrees
            tilt = _axis_angle(rng.normal(size=3), math.radians(rng.uniform(0, 30)))
            down = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
            aspect = float(rng.uniform(0.5, 1.0))
            if textured_emitters and flags["area"]:   # the same quad as a rectangle ([-1, 1]^2, uv over it) with a bitmap radiance
                name = f"light{i}"
                emitter = {"type": "area", "radiance": _emitter_texture(rng_tex, folder / f"{name}.exr", radiance)}
                to_world = _affine(tilt @ down @ np.diag([0.5 * size, 0.5 * size * aspect, 1.0]), centre)
                plugin_xml("shape", {"type": "rectangle", "id": name, "to_world": to_world,
                                     "bsdf": {"type": "diffuse", "reflectance": 0.0}, "emitter": emitter}, root)
                summary["lights"].append({"name": name, "bsdf": "diffuse", "normals": "face", "radiance": radiance,
                                          "texture": f"{name}.exr"})
            else:
                v, f = _quad(size, size * aspect)
                add_mesh(f"light{i}", v, f, _affine(tilt @ down, centre), {"type": "diffuse", "reflectance": 0.0},
                         "computed", emitter)
        else:                                    # a small floating icosphere, emitting outwards
            import trimesh

            m = trimesh.creation.icosphere(subdivisions=0, radius=1.0)
            centre[1] = floor_y + float(rng.uniform(0.4, 0.8)) * (top - floor_y)
            add_mesh(f"light{i}", np.asarray(m.vertices), np.asarray(m.faces),
                     _affine(np.eye(3) * 0.3 * size, centre), random_bsdf(rng, ("diffuse",)), "face", emitter)

    # ---- Camera ----
    if kind == "room":
        origin = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.5), rng.uniform(0.6, 0.85)]) * half
    else:
        r, az = float(rng.uniform(3.5, 6.0)), float(rng.uniform(-math.pi, math.pi))
        origin = np.array([r * math.sin(az), floor_y + float(rng.uniform(0.8, 3.0)), r * math.cos(az)])
    target = np.array([rng.uniform(-0.3, 0.3), floor_y + 0.4 * half[1], rng.uniform(-0.3, 0.3)]) * [half[0], 1, half[2]]
    fov = round(float(rng.uniform(35.0, 70.0)), 3)
    sensor = {"type": "perspective", "fov": fov, "fov_axis": "x", "to_world": _look_at(origin, target),
              "sampler": {"type": "independent", "sample_count": 16},
              "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "pixel_format": "rgb",
                       "rfilter": {"type": "box"}}}
    integrator = ET.Element("integrator", type="path")
    ET.SubElement(integrator, "integer", name="max_depth", value=str(depth))
    root.insert(0, integrator)
    plugin_xml("sensor", sensor, root)

    # ---- Motion: the camera dollies and pans a little, one or two shapes move ----
    animation = None
    if moving:
        last = max(int(frames) - 1, 1)
        dist = float(np.linalg.norm(target - origin))
        o2 = origin + rng.normal(size=3) * 0.04 * dist
        t2 = target + rng.normal(size=3) * 0.04 * dist
        animation = {"camera": {"keyframes": [
            {"frame": 0, "origin": origin.tolist(), "target": target.tolist(), "fov": fov},
            {"frame": last, "origin": o2.tolist(), "target": t2.tolist(), "fov": fov}]}, "objects": {}}
        movable = [s["name"] for s in summary["shapes"] if s["name"].startswith("object")]
        movable += [s["name"] for s in summary["lights"]]
        for name in rng.choice(movable, size=min(len(movable), int(rng.integers(1, 3))), replace=False):
            animation["objects"][str(name)] = {"keyframes": [
                {"frame": 0},
                {"frame": last, "translate": (rng.normal(size=3) * 0.05 * float(half.min())).tolist(),
                 "rotate": (rng.normal(size=3) * 4.0).round(3).tolist(), "scale": round(float(rng.uniform(0.9, 1.1)), 4)}]}

    n_delta = _add_delta_lights(np.random.default_rng([0x5CE9E, int(seed), 1]), root, kind, half, floor_y, top) \
        if delta_lights else 0

    if flags["envmap"]:
        plugin_xml("emitter", _sky(np.random.default_rng([0x5CE9E, int(seed), 3]), folder / "sky.exr"), root)
    elif flags["constant"]:
        c = np.random.default_rng([0x5CE9E, int(seed), 3]).uniform(0.2, 1.0, 3)
        plugin_xml("emitter", {"type": "constant", "radiance": [round(float(x), 5) for x in c]}, root)

    ET.indent(root)
    xml_bytes = ET.tostring(root, encoding="utf-8", xml_declaration=False) + b"\n"
    atomic_write(folder / "scene.xml", lambda p: p.write_bytes(xml_bytes))
    summary.update(kind=kind, max_depth=depth, motion=moving, lights_n=len(summary["lights"]), delta_lights_n=n_delta,
                   environment="envmap" if flags["envmap"] else "constant" if flags["constant"] else None)
    return RandomScene(seed=int(seed), xml=folder / "scene.xml", kind=kind, width=int(width), height=int(height),
                       max_depth=depth, frames=int(frames), animation=animation, summary=summary)


def _emitter_texture(rng: Rng, path: Path, radiance: list[float]) -> dict:
    """Write a small random EXR around ``radiance`` (plain RGB channels, as Mitsuba reads them) and
    return its bitmap texture dict."""
    from ..io.exr import write_rgb_exr

    h, w = (int(x) for x in rng.integers(2, 9, 2))
    scale = rng.uniform(0.1, 1.9, (h, w, 1)) * rng.uniform(0.7, 1.3, (h, w, 3))
    write_rgb_exr(path, (np.asarray(radiance, float) * scale).astype(np.float32))
    return {"type": "bitmap", "filename": path.name, "filter_type": str(rng.choice(["bilinear", "nearest"]))}


def _sky(rng: Rng, path: Path) -> dict:
    """Write a 16 x 8 lat-long EXR sky (a vertical gradient times a random tint, plus one bright 2 x 2
    texel sun 10-100x the sky) and return its ``envmap`` dict (random ``scale`` and turn about y)."""
    from ..io.exr import write_rgb_exr

    h, w = 8, 16
    up = np.linspace(1.0, 0.2, h)[:, None, None] * rng.uniform(0.3, 1.0, 3)
    img = np.broadcast_to(up, (h, w, 3)).copy()
    y, x = int(rng.integers(1, h // 2)), int(rng.integers(0, w - 1))
    img[y:y + 2, x:x + 2] *= 10 ** float(rng.uniform(1.0, 2.0))
    write_rgb_exr(path, img.astype(np.float32))
    turn = _axis_angle(np.array([0.0, 1.0, 0.0]), float(rng.uniform(0, 2 * math.pi)))
    return {"type": "envmap", "filename": path.name, "scale": round(float(rng.uniform(0.5, 2.0)), 4),
            "to_world": _affine(turn, [0.0, 0.0, 0.0])}


def _add_delta_lights(rng: Rng, root: ET.Element, kind: str, half: np.ndarray, floor_y: float, top: float) -> int:
    """Append 1-3 delta lights to ``root`` (see the module table); returns how many."""
    n = int(rng.integers(1, 4))
    for i in range(n):
        rgb = np.array(colorsys.hsv_to_rgb(float(rng.random()), float(rng.uniform(0.0, 0.6)), 1.0))
        power = 10 ** float(rng.uniform(0.0, 1.5))
        pick = rng.random()
        if kind == "open" and i == 0 and pick < 0.5:   # the sun: from above, tilted by up to 50 degrees
            d = _axis_angle(rng.normal(size=3), math.radians(rng.uniform(0, 50))) @ np.array([0.0, -1.0, 0.0])
            em = {"type": "directional", "irradiance": [round(float(x), 5) for x in rgb * 0.3 * power],
                  "to_world": _look_at(np.zeros(3), d, up=(1.0, 0.0, 0.0) if abs(d[0]) < 0.9 else (0.0, 0.0, 1.0))}
        else:
            pos = [*(rng.uniform(-0.7, 0.7, 1) * half[0]), floor_y + float(rng.uniform(0.5, 0.9)) * (top - floor_y),
                   *(rng.uniform(-0.7, 0.7, 1) * half[2])]
            intensity = [round(float(x), 5) for x in rgb * 0.2 * power * float(half.mean()) ** 2]
            if pick < 0.75:
                em = {"type": "point", "intensity": intensity, "to_world": _affine(np.eye(3), pos)}
            else:
                aim = np.array([*(rng.uniform(-0.3, 0.3, 1) * half[0]), floor_y, *(rng.uniform(-0.3, 0.3, 1) * half[2])])
                cutoff = float(rng.uniform(20.0, 60.0))
                em = {"type": "spot", "intensity": [x * 3.0 for x in intensity], "cutoff_angle": round(cutoff, 3),
                      "beam_width": round(cutoff * float(rng.uniform(0.3, 0.9)), 3),
                      "to_world": _look_at(pos, aim, up=(1.0, 0.0, 0.0))}
        plugin_xml("emitter", em, root)
    return n


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix about ``axis`` (normalised here) by ``angle`` radians."""
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
