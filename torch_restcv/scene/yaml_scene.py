"""Our small YAML scene format, converted to the Mitsuba-style dict that every loader shares.

Example (all keys but ``shapes`` optional)::

    camera: {origin: [0, 0, 4], target: [0, 0, 0], up: [0, 1, 0], fov: 40, fov_axis: x, width: 256, height: 256}
    materials:
      white: {type: diffuse, reflectance: [0.7, 0.7, 0.7]}
      wood:  {type: diffuse, reflectance: {type: bitmap, filename: textures/wood.png}}
    shapes:
      - {type: ply, filename: mesh.ply, material: white,
         transform: {translate: [0, 1, 0], rotate: {axis: [0, 1, 0], angle: 30}, scale: 2}}
      - {type: rectangle, material: white, emitter: {radiance: [10, 10, 10]}, to_world: [[1, 0, 0, 0], ...]}
      - {type: rectangle, emitter: {radiance: {type: bitmap, filename: screen.exr}}, transform: ...}
      - {type: sphere, center: [0, 1, 0], radius: 0.5, material: {type: dielectric, int_ior: 1.5}}
    environment: {radiance: [0.1, 0.1, 0.1]}
    max_depth: 8
    spp: 64

Rules:
  * ``camera``: ``origin``/``target``/``up`` (a look-at) or ``to_world`` (4x4); ``fov`` (degrees, default 45)
    along ``fov_axis`` (default ``x``); ``width``/``height`` (default 256); ``near_clip``. ``type`` is a
    Mitsuba sensor type: ``perspective`` (default), ``thinlens`` (with ``aperture_radius`` and
    ``focus_distance``) or ``orthographic`` (``extent``: the half-width of the view, ``s`` or ``[sx, sy]``,
    a scale after the look-at as in Mitsuba, default 1; no ``fov``). Without a camera, the scene's
    bounding box is framed.
  * Material parameters: a list of 3 numbers is an ``rgb``; numbers and strings are kept; nested dicts
    (textures, the ``bsdf`` of a ``twosided``) are converted the same way. Shapes name a material by key
    or give one inline; without one they get Mitsuba's default diffuse 0.5.
  * ``transform``: a mapping or a list of single-key mappings of ``translate: [x, y, z]``,
    ``rotate: {axis: [x, y, z], angle: deg}``, ``scale: s | [x, y, z]``, ``matrix: 4x4 | 16 numbers``,
    ``lookat: {origin, target, up}``, composed in the order written exactly like XML: each later operation
    is applied after the earlier ones (``{translate: t, rotate: r}`` is ``R @ T``).
  * Relative ``filename`` paths resolve against the YAML file's folder.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import SceneError
from .transforms import look_at, rotate, scale, translate

__all__ = ["parse_yaml", "yaml_to_dict", "yaml_transform"]

_TOP_KEYS = {"camera", "materials", "shapes", "environment", "max_depth", "spp"}
_CAMERA_KEYS = {"origin", "target", "up", "to_world", "fov", "fov_axis", "width", "height", "near_clip", "type",
                "aperture_radius", "focus_distance", "extent"}
#: camera keys of one sensor type only (the loader checks their values)
_CAMERA_TYPE_KEYS = {"thinlens": {"aperture_radius", "focus_distance"}, "orthographic": {"extent"}}
_SHAPE_PASS = {"filename", "flip_normals", "face_normals", "flip_tex_coords", "center", "radius"}


def _num_list(v: Any, n: int, where: str) -> list[float]:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: expected {n} numbers, got {v!r}") from None
    if a.size != n:
        raise SceneError(f"{where}: expected {n} numbers, got {a.size}")
    return a.tolist()


def yaml_transform(spec: Any, where: str) -> np.ndarray:
    """A (4, 4) matrix from a YAML ``transform`` (mapping or list of single-key mappings, see module doc)."""
    if isinstance(spec, dict):
        ops = list(spec.items())
    elif isinstance(spec, list) and all(isinstance(o, dict) and len(o) == 1 for o in spec):
        ops = [next(iter(o.items())) for o in spec]
    else:
        raise SceneError(f"{where}: transform must be a mapping or a list of single-key mappings, got {spec!r}")
    m = np.eye(4)
    for name, arg in ops:
        w = f"{where}.{name}"
        try:
            if name == "translate":
                t = translate(_num_list(arg, 3, w))
            elif name == "scale":
                t = scale(arg if np.isscalar(arg) else _num_list(arg, 3, w))
            elif name == "rotate":
                if isinstance(arg, dict):
                    if set(arg) - {"axis", "angle"} or "angle" not in arg:
                        raise SceneError(f"{w}: expected {{axis: [x, y, z], angle: degrees}}, got {arg!r}")
                    t = rotate(_num_list(arg.get("axis", [0, 0, 1]), 3, w), float(arg["angle"]))
                else:
                    a = _num_list(arg, 4, w)
                    t = rotate(a[:3], a[3])
            elif name == "matrix":
                t = np.asarray(_num_list(arg, 16, w)).reshape(4, 4)
            elif name == "lookat":
                if not isinstance(arg, dict) or not {"origin", "target"} <= set(arg):
                    raise SceneError(f"{w}: expected {{origin, target, up}}, got {arg!r}")
                t = look_at(_num_list(arg["origin"], 3, w), _num_list(arg["target"], 3, w),
                            _num_list(arg.get("up", [0, 1, 0]), 3, w))
            else:
                raise SceneError(f"{w}: unknown transform operation '{name}' "
                                 "(translate, rotate, scale, matrix, lookat)")
        except ValueError as e:
            raise SceneError(f"{w}: {e}") from None
        m = t @ m
    return m


class _YamlConverter:
    def __init__(self, path: Path):
        self.path, self.base = path, path.parent
        self.where: dict[int, str] = {}

    def file(self, v: Any) -> str:
        p = Path(str(v)).expanduser()
        return str(p if p.is_absolute() else (self.base / p).resolve())

    def value(self, v: Any, where: str) -> Any:
        """Material parameter: 3-lists -> rgb, nested dicts converted, filenames resolved."""
        if isinstance(v, dict):
            out = {}
            for k, x in v.items():
                out[k] = self.file(x) if k == "filename" else self.value(x, f"{where}.{k}")
            if "type" not in out:
                raise SceneError(f"{where}: a nested object needs a 'type', got keys {sorted(out)}")
            self.where[id(out)] = where
            return out
        if isinstance(v, list):
            if len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                return {"type": "rgb", "value": [float(x) for x in v]}
            raise SceneError(f"{where}: a list parameter must be 3 numbers (an rgb), got {v!r}")
        return v

    def convert(self, doc: Any) -> dict[str, Any]:
        name = self.path.name
        if not isinstance(doc, dict):
            raise SceneError(f"{name}: the document must be a mapping with a 'shapes' list, got {type(doc).__name__}")
        unknown = set(doc) - _TOP_KEYS
        if unknown:
            raise SceneError(f"{name}: unknown top-level key(s) {sorted(unknown)} (allowed: {sorted(_TOP_KEYS)})")
        out: dict[str, Any] = {"type": "scene"}
        integ: dict[str, Any] = {"type": "path"}
        if "max_depth" in doc:
            integ["max_depth"] = doc["max_depth"]
        out["integrator"] = integ
        self.where[id(integ)] = f"{name}: max_depth"
        if "camera" in doc:
            out["camera"] = self.camera(doc["camera"], doc.get("spp"))
        elif "spp" in doc:
            raise SceneError(f"{name}: spp needs a camera section")
        mats = doc.get("materials") or {}
        if not isinstance(mats, dict):
            raise SceneError(f"{name}: materials must be a mapping name -> material, got {type(mats).__name__}")
        for k, v in mats.items():
            w = f"{name}: materials.{k}"
            if not isinstance(v, dict):
                raise SceneError(f"{w}: a material must be a mapping with a 'type', got {v!r}")
            if k in ("type", "integrator", "camera", "environment") or str(k).startswith("shape["):
                raise SceneError(f"{w}: reserved material name")
            out[str(k)] = self.value(v, w)
        env = doc.get("environment")
        if env is not None:
            rad = env.get("radiance", 1.0) if isinstance(env, dict) else env
            if isinstance(env, dict) and set(env) - {"radiance"}:
                raise SceneError(f"{name}: environment: unknown key(s) {sorted(set(env) - {'radiance'})}")
            e = {"type": "constant", "radiance": self.radiance(rad, f"{name}: environment.radiance")}
            self.where[id(e)] = f"{name}: environment"
            out["environment"] = e
        shapes = doc.get("shapes")
        if not isinstance(shapes, list) or not shapes:
            raise SceneError(f"{name}: 'shapes' must be a non-empty list")
        for i, s in enumerate(shapes):
            key = str(s.get("name", f"shape[{i}]")) if isinstance(s, dict) else f"shape[{i}]"
            if key in out:
                raise SceneError(f"{name}: shapes[{i}]: name '{key}' is already used")
            out[key] = self.shape(s, i, mats)
        return out

    def radiance(self, v: Any, where: str) -> Any:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return {"type": "rgb", "value": [float(v)] * 3}
        return {"type": "rgb", "value": _num_list(v, 3, where)}

    def camera(self, c: Any, spp: Any) -> dict[str, Any]:
        w = f"{self.path.name}: camera"
        if not isinstance(c, dict):
            raise SceneError(f"{w}: must be a mapping, got {c!r}")
        unknown = set(c) - _CAMERA_KEYS
        if unknown:
            raise SceneError(f"{w}: unknown key(s) {sorted(unknown)} (allowed: {sorted(_CAMERA_KEYS)})")
        if "to_world" in c and ("origin" in c or "target" in c):
            raise SceneError(f"{w}: give either to_world or origin/target, not both")
        if "to_world" in c:
            m = np.asarray(_num_list(c["to_world"], 16, f"{w}.to_world")).reshape(4, 4)
        elif "origin" in c and "target" in c:
            try:
                m = look_at(_num_list(c["origin"], 3, f"{w}.origin"), _num_list(c["target"], 3, f"{w}.target"),
                            _num_list(c.get("up", [0, 1, 0]), 3, f"{w}.up"))
            except ValueError as e:
                raise SceneError(f"{w}: {e}") from None
        else:
            raise SceneError(f"{w}: needs origin and target (or to_world)")
        kind = str(c.get("type", "perspective"))
        other = {k for t, keys in _CAMERA_TYPE_KEYS.items() if t != kind for k in keys} & set(c)
        if kind == "orthographic":
            other |= {"fov", "fov_axis"} & set(c)
        if other:
            raise SceneError(f"{w}: {sorted(other)} do not apply to a {kind!r} camera")
        film = {"type": "hdrfilm", "width": int(c.get("width", 256)), "height": int(c.get("height", 256)),
                "rfilter": {"type": "box"}}
        sensor: dict[str, Any] = {"type": kind}
        if kind == "orthographic":
            ext = c.get("extent", 1.0)
            sx, sy = (ext, ext) if isinstance(ext, (int, float)) and not isinstance(ext, bool) else \
                _num_list(ext, 2, f"{w}.extent")
            m = m @ np.diag([float(sx), float(sy), 1.0, 1.0])   # Mitsuba: the scale sets the view extent
        else:
            sensor.update(fov=float(c.get("fov", 45.0)), fov_axis=str(c.get("fov_axis", "x")))
        sensor.update({k: c[k] for k in ("near_clip", "aperture_radius", "focus_distance") if k in c})
        sensor.update(to_world=m.tolist(), film=film)
        if spp is not None:
            sensor["sampler"] = {"type": "independent", "sample_count": spp}
        self.where[id(sensor)] = w
        self.where[id(film)] = w
        return sensor

    def shape(self, s: Any, i: int, mats: dict) -> dict[str, Any]:
        w = f"{self.path.name}: shapes[{i}]"
        if not isinstance(s, dict) or "type" not in s:
            raise SceneError(f"{w}: a shape must be a mapping with a 'type', got {s!r}")
        w = f"{w} ({s['type']})"
        out: dict[str, Any] = {"type": s["type"]}
        self.where[id(out)] = w
        for k, v in s.items():
            if k == "type":
                continue
            if k == "filename":
                out[k] = self.file(v)
            elif k in _SHAPE_PASS:
                out[k] = v
            elif k == "material":
                if isinstance(v, str):
                    if v not in mats:
                        raise SceneError(f"{w}: material '{v}' is not defined in 'materials' "
                                         f"(defined: {sorted(mats)})")
                    out["bsdf"] = {"type": "ref", "id": v}
                else:
                    out["bsdf"] = self.value(v, f"{w}.material")
            elif k == "emitter":
                if not isinstance(v, dict) or set(v) - {"radiance", "type"}:
                    raise SceneError(f"{w}: emitter must be {{radiance: [r, g, b]}}, got {v!r}")
                rad = v.get("radiance", 1.0)   # an rgb, or a texture (bitmap / checkerboard) as a material's
                rad = self.value(rad, f"{w}.emitter.radiance") if isinstance(rad, dict) else \
                    self.radiance(rad, f"{w}.emitter")
                e = {"type": v.get("type", "area"), "radiance": rad}
                self.where[id(e)] = f"{w}.emitter"
                out["emitter"] = e
            elif k == "transform":
                if "to_world" in s:
                    raise SceneError(f"{w}: give either transform or to_world, not both")
                out["to_world"] = yaml_transform(v, f"{w}.transform").tolist()
            elif k == "to_world":
                out["to_world"] = np.asarray(_num_list(v, 16, f"{w}.to_world")).reshape(4, 4).tolist()
            elif k in ("name", "id"):
                continue
            else:
                raise SceneError(f"{w}: unknown key '{k}' (allowed: type, material, emitter, transform, "
                                 f"to_world, {', '.join(sorted(_SHAPE_PASS))})")
        return out


def parse_yaml(path: str | Path) -> tuple[dict[str, Any], dict[int, str]]:
    """Convert a YAML scene file; returns ``(scene_dict, where)`` (see :func:`torch_restcv.scene.mitsuba.parse_xml`)."""
    path = Path(path).expanduser().resolve()
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SceneError(f"{path}: cannot read YAML scene ({e.strerror})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        loc = f"line {mark.line + 1}, col {mark.column + 1}" if mark else "?"
        raise SceneError(f"{path.name}: {loc}: malformed YAML: {e.problem or e.context} ({path})") from None
    except yaml.YAMLError as e:
        raise SceneError(f"{path.name}: malformed YAML: {e} ({path})") from None
    conv = _YamlConverter(path)
    return conv.convert(doc), conv.where


def yaml_to_dict(path: str | Path) -> dict[str, Any]:
    """A YAML scene file as a Mitsuba-style scene dict."""
    return parse_yaml(path)[0]
