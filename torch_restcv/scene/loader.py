"""``load_scene``: every scene source becomes a Mitsuba-style dict, and one builder turns dicts into a Scene.

    load_scene("scene.xml", resx=64)   # Mitsuba 3 XML (``$name`` parameters like mi.load_file)
    load_scene("scene.yaml")           # our YAML format (torch_restcv.scene.yaml_scene)
    load_scene("model.glb")            # .obj .ply .glb .gltf .stl .off via trimesh
    load_scene({"type": "scene", ...}) # a dict in mi.load_dict format, to_world as a (4, 4) nested list

Supported dict subset (anything else is a SceneError, or a warning naming the key where it can safely be
ignored):

====================  ==============================================================================
shapes                ``ply``, ``obj`` (``filename``, ``face_normals``, ``flip_tex_coords``), ``serialized``
                      (``filename``, ``shape_index``, ``face_normals``; :mod:`.serialized`), ``sphere``
                      (``center``, ``radius``), ``cylinder`` (``p0``, ``p1``, ``radius``; open, no caps),
                      ``rectangle``, ``cube``, ``disk``; all with ``to_world``,
                      ``flip_normals``, one BSDF (default: diffuse 0.5, like Mitsuba) and optionally an
                      ``area`` emitter (``radiance``). ``mesh`` (ours): inline ``vertices``/``faces``
                      [``normals``, ``uvs``] arrays. Analytic shapes are tessellated (``meshes``).
                      ``shapegroup`` + ``instance`` (a ref to the group, ``to_world``): flattened into
                      copies of the group's shapes under ``M_instance @ M_shape``.
bsdfs                 any Mitsuba BSDF dict; refs are resolved, ``spectrum`` values become ``rgb`` as in
                      Mitsuba's RGB variants (:mod:`.spectra`), bitmaps are decoded (``textures``),
                      ``checkerboard`` passes through; ``torch_restcv.materials`` validates them.
emitters              ``area`` (in a shape, or at the top level and attached by ``ref``) -> per-triangle
                      ``emission``; a ``bitmap`` / ``checkerboard`` ``radiance`` -> ``emission_texture(s)``
                      (:mod:`torch_restcv.materials.emission`); ``constant`` -> ``env_radiance``;
                      ``envmap`` (``filename`` or an (H, W, 3) ``data`` array, ``scale``, ``to_world``; one
                      per scene, as in Mitsuba) -> ``Scene.envmap``;
                      ``point`` (``intensity``, ``position`` | ``to_world``), ``spot`` (``intensity``,
                      ``cutoff_angle``, ``beam_width``, ``to_world``, ``texture``), ``directional`` (``irradiance``,
                      ``direction`` | ``to_world``) -> ``Scene.delta_lights``.
sensor                ``perspective``: ``fov`` | ``focal_length``, ``fov_axis``, ``to_world``, ``near_clip``;
                      ``thinlens``: the same + ``aperture_radius``, ``focus_distance``; ``orthographic``:
                      ``to_world`` (its scale is the view extent), ``near_clip`` (:mod:`.camera`); film
                      ``width``/``height`` (default 768 x 576, as Mitsuba; films of add-on types too),
                      sampler ``sample_count`` -> spp;
                      film and sampler nested or referenced by id.
integrator            ``max_depth`` (Mitsuba meaning) -> ``Scene.max_depth``; ``path`` / ``volpath``'s
                      ``rr_depth`` and ``hide_emitters`` -> ``Scene.media`` in scenes with media (else
                      ignored with a warning).
media                 ``homogeneous`` / ``heterogeneous`` media as a shape's ``interior`` / ``exterior`` and
                      the sensor's medium (nested or by ref; ``torch_restcv.media.parse``) -> ``Scene.media``;
                      unused ones (and unused films, samplers, filters, shapegroups) are ignored with a
                      warning. Unused BSDFs and textures are silent. A volume inside a BSDF is an error.
====================  ==============================================================================

Warnings name the element and are issued at the user's file and line (XML) or at the user's call.
Plugin names are case-sensitive, as in Mitsuba 3 (which rejects ``Rectangle`` too); the error suggests
the lower-case name.

Without a sensor, the camera frames the scene's bounding box (45 degrees along x, looking down +z from
in front of it, as Mitsuba 2 did).
"""
from __future__ import annotations

import copy
import math
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from ..errors import SceneError
from ..materials import registry as _bsdf_registry
from . import meshes as M
from .mitsuba import Location
from .scene import CAMERA_TYPES, Camera, Scene
from .serialized import read_serialized
from .spectra import SPECTRAL_ONLY_PLUGINS, SPECTRUM_PLUGINS, rgb_triple, spectrum_plugin_to_rgb, spectrum_value_to_rgb
from .textures import resolve_bitmap
from ..sampling.delta_lights import DIRECTIONAL, POINT, PROJECTOR, SPOT, DeltaLights, spot_angles
from ..sampling.environment import EnvironmentMap, load_envmap, make_envmap
from ..sampling.warps import coordinate_system

__all__ = ["load_scene", "build_scene", "MESH_EXTENSIONS"]

MESH_EXTENSIONS = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")

SHAPE_TYPES = {"ply", "obj", "serialized", "sphere", "cylinder", "rectangle", "cube", "disk", "mesh", "instance"}
_UNSUPPORTED_SHAPES = {"bsplinecurve", "linearcurve", "sdfgrid", "ellipsoids", "ellipsoidsmesh",
                       "merge", "blender"}
#: Every Mitsuba BSDF type we know, supported or not: the materials registry's set (the kinds' declared
#: types, the wrappers, Mitsuba's unsupported plugins), which it keeps up to date as kinds register.
BSDF_TYPES = _bsdf_registry.MITSUBA_TYPES
EMITTER_TYPES = {"area", "constant", "envmap", "point", "spot", "directional", "projector", "directionalarea"}
SENSOR_TYPES = {"perspective", "thinlens", "orthographic", "radiancemeter", "irradiancemeter", "batch", "distant"}
INTEGRATOR_TYPES = {"path", "volpath", "volpathmis", "direct", "aov", "ptracer", "prb", "prb_basic", "depth",
                    "direct_projective", "prb_projective", "moment", "stokes"}
TEXTURE_TYPES = {"bitmap", "checkerboard", "mesh_attribute", "rawconstant", "volume", "rgb", "spectrum"} | SPECTRUM_PLUGINS \
    | SPECTRAL_ONLY_PLUGINS
FILM_TYPES = {"hdrfilm", "specfilm"}
#: Film parameters we read; a film of another type (a Mitsuba add-on's, e.g. ``transient_hdr_film``) is
#: read for these alone, with one warning (see :func:`_is_film_key`).
_FILM_CROP = ("crop_offset_x", "crop_offset_y", "crop_width", "crop_height")
SAMPLER_TYPES = {"independent", "stratified", "multijitter", "orthogonal", "ldsampler"}
RFILTER_TYPES = {"box", "tent", "gaussian", "mitchell", "catmullrom", "lanczos"}
#: participating media: an error only where a shape or the sensor uses one
MEDIUM_TYPES = {"homogeneous", "heterogeneous", "isotropic", "hg", "rayleigh", "blendphase", "tabphase", "sggx",
                "gridvolume", "constvolume"}
_KNOWN_TYPES = (SHAPE_TYPES | _UNSUPPORTED_SHAPES | {"shapegroup"} | BSDF_TYPES | EMITTER_TYPES | SENSOR_TYPES
                | INTEGRATOR_TYPES | TEXTURE_TYPES | FILM_TYPES | SAMPLER_TYPES | RFILTER_TYPES | MEDIUM_TYPES)
_FOV_AXES = ("x", "y", "diagonal", "smaller", "larger")
_SHAPE_KEYS = {
    "common": {"type", "id", "to_world", "flip_normals"},
    "ply": {"filename", "face_normals", "flip_tex_coords"},
    "serialized": {"filename", "shape_index", "face_normals"},
    "instance": set(),
    "obj": {"filename", "face_normals", "flip_tex_coords"},
    "sphere": {"center", "radius"},
    "cylinder": {"p0", "p1", "radius"},
    "rectangle": set(), "cube": set(), "disk": set(),
    "mesh": {"vertices", "faces", "normals", "uvs", "face_normals", "name"},
}
DEFAULT_BSDF = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}
# Mitsuba 3 gives an emitting shape without a BSDF a black diffuse one (it reflects nothing).
DEFAULT_EMITTER_BSDF = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}


def _is_film_key(key: str) -> bool:
    """A sensor child (or a top-level object) in the role of a film: Mitsuba knows a film of a plugin it
    loaded by the plugin's kind; a dict only says so by its key, which the XML converter derives from
    the ``<film>`` tag (``film``, ``film_1`` for a second one, ``film_000`` at the top level) and which
    ``mi.load_dict`` users spell ``film`` too."""
    head, _, tail = key.partition("_")
    return head == "film" and (tail == "" or tail.isdigit())


def _film_crop(film: Mapping[str, Any], width: int, height: int, where: str) -> None:
    """Mitsuba's crop window (``crop_offset_x/y``, ``crop_width/height``; default: the whole film) must lie
    inside the film; we render whole films only, so a crop smaller than the film is a SceneError."""
    try:
        ox, oy = int(film.get("crop_offset_x", 0)), int(film.get("crop_offset_y", 0))
        cw, ch = int(film.get("crop_width", width - ox)), int(film.get("crop_height", height - oy))
    except (TypeError, ValueError):
        raise SceneError(f"{where}: film crop parameters must be integers") from None
    if ox < 0 or oy < 0 or cw <= 0 or ch <= 0 or ox + cw > width or oy + ch > height:
        raise SceneError(f"{where}: film crop window {cw} x {ch} at ({ox}, {oy}) does not lie inside the "
                         f"{width} x {height} film")
    if (ox, oy, cw, ch) != (0, 0, width, height):
        raise SceneError(f"{where}: film cropping (a {cw} x {ch} window at ({ox}, {oy}) of the {width} x {height} "
                         "film) is not supported; a crop window covering the whole film is")


def _cylinder_frame(obj: dict, where: str) -> np.ndarray:
    """(4, 4) map of the unit cylinder (z in [0, 1], radius 1) onto Mitsuba's ``p0``, ``p1``, ``radius``:
    translate(p0) x frame(p1 - p0) x scale(radius, radius, |p1 - p0|). The frame is Mitsuba's
    ``Frame3f(p1 - p0)`` (the basis of :func:`~torch_restcv.sampling.warps.coordinate_system`): its x / y
    axes fix where u = phi / 2pi starts, so textures on the cylinder sit where Mitsuba's do."""
    p0 = np.asarray(obj.get("p0", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(-1)
    p1 = np.asarray(obj.get("p1", [0.0, 0.0, 1.0]), dtype=np.float64).reshape(-1)
    r = float(obj.get("radius", 1.0))
    if p0.size != 3 or p1.size != 3 or not (np.isfinite(p0).all() and np.isfinite(p1).all() and np.isfinite(r)):
        raise SceneError(f"{where}: cylinder needs finite 3-vectors p0, p1 and a finite radius")
    d = p1 - p0
    h = float(np.linalg.norm(d))
    if r <= 0 or h <= 0:
        raise SceneError(f"{where}: cylinder needs radius > 0 and p0 != p1, got radius {r}, p0 {p0.tolist()}, p1 {p1.tolist()}")
    z = d / h
    x, y = (v.numpy() for v in coordinate_system(torch.from_numpy(z)))
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x * r, y * r, z * h, p0
    return out


def _user_stacklevel() -> int:
    """``stacklevel`` for ``warnings.warn`` that points at the first caller outside torch_restcv."""
    pkg = str(Path(__file__).resolve().parents[1])
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_code.co_filename.startswith(pkg):
        frame, level = frame.f_back, level + 1
    return level


def _warn(msg: str, loc: Any = None) -> None:
    """Warn about the user's input: at the file and line of ``loc`` (an XML ``Location``) when known,
    else at the user's call into torch_restcv (never at a line of our own source)."""
    file, line = getattr(loc, "file", None), getattr(loc, "line", None)
    if file is not None and line is not None:
        warnings.warn_explicit(msg, UserWarning, str(file), int(line), module="torch_restcv.scene")
    else:
        warnings.warn(msg, UserWarning, stacklevel=_user_stacklevel())


def _did_you_mean(t: Any) -> str:
    """Mitsuba's plugin names are case-sensitive (``Rectangle`` fails there too): suggest the spelling."""
    if isinstance(t, str) and t not in _KNOWN_TYPES and t.lower() in _KNOWN_TYPES:
        return f" (Mitsuba plugin names are lower case: did you mean {t.lower()!r}?)"
    return ""


#: BSDF types the loader rewrites into supported ones before the materials package sees them
#: (``polarizer``: :meth:`_Builder.polarizer`).
_REWRITTEN_BSDFS = ("polarizer",)


def _supported_bsdfs() -> tuple[str, ...]:
    return _bsdf_registry.supported_types()   # the materials package is the one home of what it accepts


def _bsdf_types_message() -> str:
    ok = _supported_bsdfs() + _REWRITTEN_BSDFS
    missing = sorted(BSDF_TYPES - set(ok))
    return f"supported: {', '.join(ok)}" + (f"; Mitsuba types not supported yet: {', '.join(missing)}" if missing else "")


def _suffixed(loc: Any, suffix: str) -> Any:
    """``loc + suffix``, keeping the file and line of an XML ``Location``."""
    if hasattr(loc, "file"):
        return Location(f"{loc}{suffix}", loc.file, loc.line)
    return f"{loc}{suffix}"


def _referenced_ids(obj: Any, out: set[str]) -> set[str]:
    """Every id that a ``{"type": "ref"}`` anywhere under ``obj`` points to (refs live in dict values,
    as in ``mi.load_dict``; arrays such as inline vertices are not walked)."""
    if isinstance(obj, dict):
        if obj.get("type") == "ref" and isinstance(obj.get("id"), str):
            out.add(obj["id"])
        for v in obj.values():
            _referenced_ids(v, out)
    return out


def _matrix(value: Any, where: str, what: str = "to_world") -> np.ndarray:
    """A finite, affine, invertible (4, 4) float64 matrix from a nested list / array / tensor / mi transform."""
    if hasattr(value, "matrix"):  # mi.ScalarTransform4f
        value = value.matrix
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: {what} must be a 4x4 matrix, got {type(value).__name__}") from None
    if m.shape != (4, 4):
        raise SceneError(f"{where}: {what} must be a 4x4 matrix, got shape {m.shape} ({m.size} numbers)")
    if not np.isfinite(m).all():
        raise SceneError(f"{where}: {what} contains NaN/Inf values")
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
        raise SceneError(f"{where}: {what} must be affine (last row 0 0 0 1), got {m[3].tolist()}")
    det = np.linalg.det(m[:3, :3])
    if not np.isfinite(det) or abs(det) <= 1e-12 * max(np.abs(m[:3, :3]).max(), 1e-300) ** 3:
        raise SceneError(f"{where}: {what} is singular (determinant {det:.3g})")
    return m


def _color(value: Any, where: str, what: str, emitter: bool = False) -> np.ndarray:
    """An (3,) float32 colour from rgb / spectrum dicts, numbers or 3-sequences; a ``spectrum`` becomes
    sRGB as Mitsuba's RGB variants convert it (``emitter``: as an emitted radiance; see ``spectra``)."""
    if isinstance(value, dict):
        t = value.get("type")
        if t == "spectrum":
            try:
                value = spectrum_value_to_rgb(value.get("value"), emitter=emitter)
            except ValueError as e:
                raise SceneError(f"{where}: {what}: {e}") from None
        elif t == "rgb":
            value = value.get("value")
        elif t in SPECTRUM_PLUGINS or t in SPECTRAL_ONLY_PLUGINS:
            try:
                value = spectrum_plugin_to_rgb(value)
            except ValueError as e:
                raise SceneError(f"{where}: {what}: {e}") from None
        else:
            raise SceneError(f"{where}: {what}: textured ({t!r}) values are not supported here, use an rgb")
    return rgb_triple(value, where, what)


class _Builder:
    """One pass over a scene dict; see :func:`build_scene`."""

    def __init__(self, scene: Mapping[str, Any], source: str, where: dict[int, str] | None):
        self.d, self.source, self.locs = scene, source, where or {}
        self.registry: dict[str, Any] = {}
        self.tex_cache: dict = {}
        self.materials: list[dict] = []
        self.emission_textures: list[dict] = []   # resolved radiance textures of area emitters
        self.emission_specs: list = []            # their validated TextureSpecs
        self.emission_tex_index: dict[int, int] = {}
        self.material_names: list[str] = []
        self.material_index: dict[Any, int] = {}
        self.warned: set[str] = set()
        # Participating media (torch_restcv.media): one entry per medium object used, each shape's
        # (interior, exterior) indices by id(shape dict), the sensor's medium, volpath parameters.
        self.media: list = []
        self.media_index: dict[int, int] = {}
        self.shape_media: dict[int, tuple[int, int]] = {}
        self.sensor_medium = -1
        self.volpath_params: dict[str, Any] = {}

    # -- messages ------------------------------------------------------------------------------------
    def where(self, obj: Any, key: str) -> str:
        loc = self.locs.get(id(obj))
        if loc:
            return loc
        t = obj.get("type", "?") if isinstance(obj, dict) else "?"
        return f"{self.source}: '{key}' (type {t!r})"

    def warn_once(self, msg: str, loc: Any = None) -> None:
        """Warn once per message, at ``loc`` (the element's location) when it is known."""
        if msg not in self.warned:
            self.warned.add(msg)
            _warn(msg, loc)

    # -- references ----------------------------------------------------------------------------------
    def collect_ids(self, obj: Any) -> None:
        if isinstance(obj, dict):
            if isinstance(obj.get("id"), str) and obj.get("type") != "ref":
                self.registry.setdefault(obj["id"], obj)
            for v in obj.values():
                self.collect_ids(v)

    def deref(self, obj: Any, where: str, stack: tuple = ()) -> tuple[Any, str | None]:
        """Follow ``{"type": "ref", "id": ...}`` chains; returns (target, id or None)."""
        rid = None
        while isinstance(obj, dict) and obj.get("type") == "ref":
            rid = obj.get("id")
            if rid in stack:
                raise SceneError(f"{where}: circular reference through id '{rid}'")
            if rid not in self.registry:
                raise SceneError(f"{self.locs.get(id(obj), where)}: unresolved reference: no object with id '{rid}'")
            stack = stack + (rid,)
            obj = self.registry[rid]
        return obj, rid

    def resolve_value(self, v: Any, where: str, stack: tuple = (), key: str = "") -> Any:
        """Deep copy of a BSDF parameter tree with refs resolved, spectra turned into rgb (as Mitsuba's
        RGB variants do: uniform -> grey, wavelength:value pairs -> integrated sRGB, clamped to [0, 1]
        except for the conductors' ``eta`` / ``k``) and bitmaps decoded. ``key``: the parameter name."""
        if isinstance(v, dict):
            if v.get("type") == "ref":
                target, rid = self.deref(v, where, stack)
                return self.resolve_value(target, where, stack + (rid,), key)
            t = v.get("type")
            loc = self.locs.get(id(v), where)
            if t == "spectrum":
                try:
                    rgb = spectrum_value_to_rgb(v.get("value"), bounded=key not in ("eta", "k"))
                except ValueError as e:
                    raise SceneError(f"{loc}: '{key}': {e}") from None
                return {"type": "rgb", "value": rgb}
            if t == "rgb":
                return {"type": "rgb", "value": _color(v, loc, "rgb").astype(float).tolist()}
            if t in SPECTRUM_PLUGINS or t in SPECTRAL_ONLY_PLUGINS:
                try:
                    rgb = spectrum_plugin_to_rgb(v)
                except ValueError as e:
                    raise SceneError(f"{loc}: '{key}': {e}") from None
                return {"type": "rgb", "value": rgb}
            if t == "bitmap":
                return resolve_bitmap(v, loc, self.tex_cache)
            if t == "rawconstant":
                return resolve_bitmap(_rawconstant_bitmap(v, loc, key), loc)
            if t in MEDIUM_TYPES or t == "volume":
                raise SceneError(f"{loc}: '{key}': participating media / volumes ({t!r}) are not supported")
            if t == "mesh_attribute":
                return _mesh_attribute(v, loc, key)
            return {k: self.resolve_value(x, where, stack, k) for k, x in v.items() if k != "id"}
        if isinstance(v, (list, tuple)):
            return [self.resolve_value(x, where, stack, key) for x in v]
        return copy.deepcopy(v)

    # -- media ---------------------------------------------------------------------------------------
    def medium(self, v: Any, where: str, key: str) -> int:
        """Index into ``self.media`` of the medium ``v`` (nested or a ref; one entry per object)."""
        from ..media.parse import parse_medium

        obj, rid = self.deref(v, where)
        if id(obj) not in self.media_index:
            loc = self.locs.get(id(obj), f"{where}: '{key}'")
            self.media_index[id(obj)] = len(self.media)
            self.media.append(parse_medium(obj, str(rid or obj.get("id") or key), loc, self.deref, self.locs))
        return self.media_index[id(obj)]

    def scene_media(self, shapes: list[tuple[str, dict]]):
        """The scene's :class:`~torch_restcv.media.SceneMedia` (None without media: the volpath
        integrator's own parameters are then ignored with a warning, as before)."""
        if not self.media:
            for k, (loc, _) in self.volpath_params.items():
                self.warn_once(f"{loc}: ignoring integrator parameter '{k}'", loc)
            return None
        from ..media import SceneMedia

        pairs = np.array([self.shape_media.get(id(v), (-1, -1)) for _, v in shapes], dtype=np.int64).reshape(-1, 2)
        declared = np.array([id(v) in self.shape_media for _, v in shapes], dtype=bool)
        rr = self.volpath_params.get("rr_depth", (None, None))[1]
        hide = self.volpath_params.get("hide_emitters", (None, False))[1]
        return SceneMedia(media=self.media, interior=pairs[:, 0], exterior=pairs[:, 1], transition=declared,
                          camera=self.sensor_medium, rr_depth=rr, hide_emitters=bool(hide))

    # -- materials -----------------------------------------------------------------------------------
    def material(self, bsdf: Any, shape_key: str, where: str, emitter: bool = False) -> int:
        if bsdf is None and emitter:
            key, name, obj = "__default_emitter__", "default_emitter", DEFAULT_EMITTER_BSDF
        elif bsdf is None:
            key, name, obj = "__default__", "default", DEFAULT_BSDF
        else:
            obj, rid = self.deref(bsdf, where)
            if not isinstance(obj, dict) or obj.get("type") not in BSDF_TYPES:
                raise SceneError(f"{where}: expected a BSDF, got type {obj.get('type') if isinstance(obj, dict) else obj!r}")
            key = rid if rid is not None else (obj.get("id") or id(obj))
            name = rid or obj.get("id") or f"{shape_key}.bsdf"
            if obj["type"] == "polarizer":
                obj = self.polarizer(obj, self.locs.get(id(obj), where))
            if obj["type"] not in _supported_bsdfs():
                raise SceneError(f"{self.locs.get(id(obj), where)}: BSDF type {obj['type']!r} is not supported "
                                 f"({_bsdf_types_message()})")
        if key not in self.material_index:
            self.material_index[key] = len(self.materials)
            self.materials.append(self.resolve_value(obj, self.locs.get(id(obj), where)))
            self.material_names.append(str(name))
        return self.material_index[key]

    def polarizer(self, obj: dict, where: Any) -> dict:
        """Mitsuba's ``polarizer`` as its RGB variants render it: a null-like surface whose crossing
        (``wo = -wi``, a delta vertex) weighs 0.5 x ``transmittance`` (unpolarised light through a linear
        polariser; ``theta`` and ``polarizing`` only matter in polarised variants). That is exactly a
        ``thindielectric`` of relative index 1 (no reflection, transmission weight = its
        ``specular_transmittance``), which is what it becomes here."""
        extra = set(obj) - {"type", "id", "theta", "transmittance", "polarizing"}
        if extra:
            raise SceneError(f"{where}: unknown parameter(s) {sorted(extra)} for a polarizer (theta, "
                             "transmittance, polarizing)")
        t, _ = self.deref(obj.get("transmittance", 1.0), where)
        if isinstance(t, dict) and t.get("type") not in ("rgb", "spectrum"):
            raise SceneError(f"{where}: transmittance: a textured polarizer transmittance is not supported "
                             f"(a float or an rgb is), got {t.get('type')!r}")
        rgb = np.clip(_color(t, where, "transmittance"), 0.0, 1.0)
        out = {"type": "thindielectric", "int_ior": 1.0, "ext_ior": 1.0,
               "specular_transmittance": {"type": "rgb", "value": (0.5 * rgb).tolist()}}
        if "id" in obj:
            out["id"] = obj["id"]
        return out

    # -- shapes --------------------------------------------------------------------------------------
    def shape(self, key: str, obj: dict) -> tuple[M.Triangles, int, np.ndarray | int, str]:
        """(triangles, material, radiance, name) of a shape; the radiance is an (3,) rgb, or the
        index of its emission texture (:meth:`emission_texture`) when the area emitter is textured."""
        where = self.where(obj, key)
        t = obj["type"]
        allowed = _SHAPE_KEYS["common"] | _SHAPE_KEYS[t]
        bsdf = emitter = None
        for k, v in obj.items():
            if isinstance(v, dict) and k not in allowed and "type" in v:
                target, _ = self.deref(v, where)
                tt = target.get("type") if isinstance(target, dict) else None
                if tt in BSDF_TYPES:
                    if bsdf is not None:
                        raise SceneError(f"{where}: a shape can have only one BSDF ('{k}' is a second one)")
                    bsdf = v
                elif tt in EMITTER_TYPES:
                    if emitter is not None:
                        raise SceneError(f"{where}: a shape can have only one emitter ('{k}' is a second one)")
                    emitter = target
                elif k.startswith("bsdf") or "bsdf" in str(target.get("id", "")).lower():
                    raise SceneError(f"{where}: '{k}': unknown BSDF type {tt!r}{_did_you_mean(tt)} "
                                     f"({_bsdf_types_message()})")
                elif tt in ("homogeneous", "heterogeneous") and k in ("interior", "exterior"):
                    media = list(self.shape_media.get(id(obj), (-1, -1)))
                    media[k == "exterior"] = self.medium(v, where, k)
                    self.shape_media[id(obj)] = (media[0], media[1])
                elif tt in MEDIUM_TYPES:
                    raise SceneError(f"{where}: '{k}': a shape takes media named 'interior' or 'exterior' "
                                     f"(got {tt!r} as '{k}')")
                else:
                    raise SceneError(f"{where}: '{k}' of type {tt!r} cannot be attached to a shape{_did_you_mean(tt)}")
            elif k not in allowed:
                if k in ("interior", "exterior"):
                    raise SceneError(f"{where}: '{k}' must be a medium (homogeneous, heterogeneous), got {v!r}")
                raise SceneError(f"{where}: unknown parameter '{k}' for shape type '{t}' "
                                 f"(allowed: {sorted(allowed - {'type', 'id'})})")
        m = _matrix(obj["to_world"], where) if "to_world" in obj else np.eye(4)
        flip = bool(obj.get("flip_normals", False))
        face_normals = bool(obj.get("face_normals", False))
        analytic = t in ("rectangle", "disk", "sphere", "cylinder")
        if t in ("ply", "obj", "serialized"):
            if "filename" not in obj:
                raise SceneError(f"{where}: missing 'filename'")
            path = Path(str(obj["filename"])).expanduser()
            path = path if path.is_absolute() else (Path.cwd() / path)
            if not path.is_file():
                also = "" if str(path) == str(obj["filename"]) else f" (resolved to {path})"
                raise SceneError(f"{where}: mesh file '{obj['filename']}' does not exist{also}")
            if t == "serialized":
                try:
                    # The file's own face-normal flag is ignored, as Mitsuba 3 does: only the
                    # shape's ``face_normals`` parameter counts.
                    mesh, _ = read_serialized(path, obj.get("shape_index", 0))
                except SceneError as e:
                    raise SceneError(f"{where}: {e}") from None
            elif t == "ply":
                mesh = M.read_ply(path)
                if obj.get("flip_tex_coords", False) and mesh.uvs is not None:
                    mesh.uvs[:, 1] = 1.0 - mesh.uvs[:, 1]
            else:
                mesh = M.read_obj(path, flip_tex_coords=bool(obj.get("flip_tex_coords", True)))
        elif t == "sphere":
            mesh = M.sphere_mesh()
            c = np.asarray(obj.get("center", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(-1)
            r = float(obj.get("radius", 1.0))
            if c.size != 3 or not np.isfinite(c).all() or not np.isfinite(r) or r <= 0:
                raise SceneError(f"{where}: sphere needs a finite 3-vector center and radius > 0, got {c.tolist()}, {r}")
            local = np.eye(4)
            local[:3, :3] *= r
            local[:3, 3] = c
            m = m @ local
        elif t == "cylinder":
            mesh = M.cylinder_mesh()
            m = m @ _cylinder_frame(obj, where)
        elif t == "rectangle":
            mesh = M.rectangle_mesh()
        elif t == "cube":
            mesh = M.cube_mesh()
        elif t == "disk":
            mesh = M.disk_mesh()
        else:  # "mesh": inline arrays (our extension, used by the trimesh loader)
            mesh = _inline_mesh(obj, key, where)
        tris = M.build_triangles(mesh, m, where=where, face_normals=face_normals, flip_normals=flip,
                                 analytic=analytic)
        mat = self.material(bsdf, key, where, emitter=emitter is not None)
        radiance = np.zeros(3, dtype=np.float32)
        if emitter is not None:
            ewhere = self.locs.get(id(emitter), where)
            if emitter["type"] != "area":
                raise SceneError(f"{ewhere}: only 'area' emitters can be attached to shapes, got {emitter['type']!r}")
            extra = set(emitter) - {"type", "id", "radiance"}
            if extra:
                raise SceneError(f"{ewhere}: unknown parameter(s) {sorted(extra)} for an area emitter")
            rad, _ = self.deref(emitter.get("radiance", 1.0), ewhere)
            if isinstance(rad, dict) and rad.get("type") in ("bitmap", "checkerboard"):
                radiance = self.emission_texture(rad, ewhere)
            elif isinstance(rad, dict) and rad.get("type") == "mesh_attribute":
                raise SceneError(f"{ewhere}: radiance: a mesh_attribute texture is not supported on an area "
                                 "emitter (rgb, spectrum, bitmap and checkerboard are)")
            else:
                radiance = _color(rad, ewhere, "radiance", emitter=True)
        name = key
        if "filename" in obj and Path(str(obj["filename"])).stem not in key:
            name = f"{key}:{Path(str(obj['filename'])).name}"  # e.g. "shape_004:Mesh015.ply"
        return tris, mat, radiance, name

    def emission_texture(self, rad: dict, where: str) -> int:
        """Index into ``self.emission_textures`` of a textured area emitter's ``radiance`` (one entry
        per distinct texture object). Bitmaps are decoded as the BSDFs' (sRGB -> linear unless
        ``raw``), checkerboard colours resolved as reflectances (Mitsuba's RGB variants bound them);
        the texels must be finite and >= 0 (an emitted radiance)."""
        key = id(rad)
        if key not in self.emission_tex_index:
            from ..materials.emission import texture_specs

            tex = self.resolve_value(rad, where, key="radiance")
            spec = texture_specs([tex], where)[0]
            if (spec.data < 0).any():
                what = f"texture '{tex['filename']}'" if tex.get("filename") not in (None, "<array>") else "texture"
                raise SceneError(f"{where}: radiance: {what} has negative texels (minimum {spec.data.min():g}); "
                                 "an emitted radiance must be >= 0")
            self.emission_tex_index[key] = len(self.emission_textures)
            self.emission_textures.append(tex)
            self.emission_specs.append(spec)
        return self.emission_tex_index[key]

    # -- instancing --------------------------------------------------------------------------------
    def shapegroup_children(self, key: str, group: dict) -> list[tuple[str, dict]]:
        """The shapes of a ``shapegroup`` (no nesting of groups or instances, as in Mitsuba)."""
        where = self.where(group, key)
        out = []
        for k, v in group.items():
            if k in ("type", "id"):
                continue
            target, _ = self.deref(v, where) if isinstance(v, dict) else (v, None)
            tt = target.get("type") if isinstance(target, dict) else None
            if tt in ("instance", "shapegroup"):
                raise SceneError(f"{where}: '{k}': a shapegroup cannot contain another {tt} (nested instancing)")
            if tt not in SHAPE_TYPES:
                raise SceneError(f"{where}: '{k}': a shapegroup can only contain shapes, got "
                                 f"{tt if tt is not None else v!r}{_did_you_mean(tt)}")
            out.append((k, target))
        if not out:
            raise SceneError(f"{where}: empty shapegroup")
        return out

    def instance(self, key: str, obj: dict) -> list[tuple[str, dict]]:
        """An ``instance`` flattened into copies of its group's shapes: ``to_world = M_instance @ M_shape``."""
        where = self.where(obj, key)
        group = None
        for k, v in obj.items():
            if k in ("type", "id", "to_world"):
                continue
            target, rid = self.deref(v, where) if isinstance(v, dict) else (v, None)
            if isinstance(target, dict) and target.get("type") == "shapegroup" and group is None:
                group, gkey = target, rid or k
            else:
                raise SceneError(f"{where}: unknown parameter '{k}' of an instance (expected one shapegroup "
                                 f"reference and to_world)")
        if group is None:
            raise SceneError(f"{where}: an instance needs a shapegroup (e.g. <ref id=\"my_group\"/>)")
        m = _matrix(obj["to_world"], where) if "to_world" in obj else np.eye(4)
        out = []
        for k, child in self.shapegroup_children(gkey, group):
            cw = self.where(child, k)
            copy_ = dict(child)
            local = _matrix(child["to_world"], cw) if "to_world" in child else np.eye(4)
            copy_["to_world"] = (m @ local).tolist()
            self.locs[id(copy_)] = _suffixed(cw, f" (instance '{key}')")
            out.append((f"{key}.{k}", copy_))
        return out

    # -- sensor / integrator / environment -----------------------------------------------------------
    def camera(self, key: str, obj: dict) -> tuple[Camera, int | None]:
        where = self.where(obj, key)
        kind = obj["type"]
        if kind not in CAMERA_TYPES:
            raise SceneError(f"{where}: sensor type {kind!r} is not supported (supported: {', '.join(CAMERA_TYPES)})")
        # Parameters per type, as Mitsuba's plugins read them; far_clip (only a ray's maxt here),
        # the shutter (no motion blur) and srf (RGB) are read and ignored.
        known = {"type", "id", "to_world", "near_clip"}
        if kind != "orthographic":
            known |= {"fov", "fov_axis", "focal_length"}
        if kind == "perspective":
            known |= {"principal_point_offset_x", "principal_point_offset_y"}
        if kind == "thinlens":
            known |= {"aperture_radius", "focus_distance"}
            if "focus_distance" not in obj:
                known.add("far_clip")   # the focus distance then (Mitsuba's default), not ignored
        ignorable = {"far_clip", "shutter_open", "shutter_close", "srf"} - known
        if kind == "perspective":
            ignorable.add("focus_distance")   # every projective sensor has one; a pinhole does not use it
        film = sampler = None
        for k, v in obj.items():
            if isinstance(v, dict) and "type" in v and k != "to_world":
                # Nested or referenced (<ref id="film"/>) objects are told apart by type, as Mitsuba does
                target, _ = self.deref(v, where)
                tt = target.get("type") if isinstance(target, dict) else None
                if (tt in FILM_TYPES or (_is_film_key(k) and tt not in _KNOWN_TYPES)) and film is None:
                    film = target
                elif tt in SAMPLER_TYPES and sampler is None:
                    sampler = target
                elif tt in ("homogeneous", "heterogeneous") and self.sensor_medium < 0:
                    self.sensor_medium = self.medium(v, where, k)
                elif tt in MEDIUM_TYPES:
                    raise SceneError(f"{where}: '{k}': a sensor takes one medium (homogeneous, heterogeneous), "
                                     f"got {tt!r}")
                else:
                    raise SceneError(f"{where}: '{k}' of type {tt!r} cannot be part of a sensor (expected one film "
                                     f"{sorted(FILM_TYPES)} and one sampler {sorted(SAMPLER_TYPES)})")
            elif k in ignorable:
                self.warn_once(f"{where}: ignoring sensor parameter '{k}'", where)
            elif k not in known:
                raise SceneError(f"{where}: unknown or unsupported parameter '{k}' of a {kind!r} sensor")
        fov, axis = 45.0, "x"   # (orthographic: unused)
        if kind == "orthographic":
            pass
        elif "fov" in obj and "focal_length" in obj:
            raise SceneError(f"{where}: give either 'fov' or 'focal_length', not both")
        elif "fov" in obj:
            fov = float(obj["fov"])
            axis = str(obj.get("fov_axis", "x")).lower()
        else:
            f = str(obj.get("focal_length", "50mm"))
            try:
                fl = float(f[:-2] if f.endswith("mm") else f)
            except ValueError:
                raise SceneError(f"{where}: focal_length must look like '50mm', got {f!r}") from None
            fov, axis = float(np.degrees(2 * np.arctan(np.hypot(36.0, 24.0) / (2 * fl)))), "diagonal"
        if "fov_axis" in obj and str(obj["fov_axis"]).lower() not in _FOV_AXES:
            axis = str(obj["fov_axis"]).lower()
        if axis not in _FOV_AXES:
            raise SceneError(f"{where}: fov_axis must be one of {_FOV_AXES}, got {axis!r}")
        if not 0 < fov < 180:
            raise SceneError(f"{where}: fov must be in (0, 180) degrees, got {fov}")
        m = _matrix(obj["to_world"], where) if "to_world" in obj else np.eye(4)
        # An orthographic sensor's to_world scale is its view extent (_matrix has refused singular ones)
        if kind != "orthographic" and not np.allclose(np.linalg.norm(m[:3, :3], axis=0), 1.0, atol=1e-3):
            raise SceneError(f"{where}: the camera to_world must not scale (column norms "
                             f"{np.linalg.norm(m[:3, :3], axis=0).round(4).tolist()})")
        lens = {}
        if kind == "thinlens":
            # Mitsuba requires the radius; focus_distance defaults to far_clip (1e4).
            if "aperture_radius" not in obj:
                raise SceneError(f"{where}: a 'thinlens' sensor needs 'aperture_radius'")
            for name, default, lo in (("aperture_radius", None, 0.0), ("focus_distance", obj.get("far_clip", 1e4), None)):
                raw = obj.get(name, default)
                try:
                    val = float(raw)
                except (TypeError, ValueError):
                    raise SceneError(f"{where}: {name} must be a number, got {raw!r}") from None
                if not np.isfinite(val) or (val < 0 if lo is not None else val <= 0):
                    raise SceneError(f"{where}: {name} must be a finite distance "
                                     f"{'>= 0' if lo is not None else '> 0'}, got {raw!r}")
                lens[name] = val
        width, height = 768, 576
        if film is not None:
            fw = self.locs.get(id(film), where)
            addon = film["type"] not in FILM_TYPES
            if addon:
                self.warn_once(f"{fw}: film type {film['type']!r} is not one of Mitsuba's built-in films "
                               f"{sorted(FILM_TYPES)}: only its width, height and crop window are used, its other "
                               "parameters are ignored", fw)
            for k, v in film.items():
                if k in ("type", "id", "width", "height", *_FILM_CROP) or addon:
                    continue
                if isinstance(v, dict) and v.get("type") == "ref":
                    v, _ = self.deref(v, fw)
                if isinstance(v, dict) and (k == "rfilter" or v.get("type") in RFILTER_TYPES):
                    # Without an rfilter Mitsuba uses a gaussian; only an explicit request is worth a warning
                    if v.get("type") != "box":
                        self.warn_once(f"{fw}: reconstruction filter {v.get('type')!r} ignored: torch_restcv uses a box filter", fw)
                elif k == "pixel_format":
                    if str(v).lower() not in ("rgb", "rgba"):
                        self.warn_once(f"{fw}: pixel_format {v!r} ignored: frames are linear RGB", fw)
                else:
                    self.warn_once(f"{fw}: ignoring film parameter '{k}'", fw)
            width, height = int(film.get("width", width)), int(film.get("height", height))
            if width <= 0 or height <= 0:
                raise SceneError(f"{fw}: film width/height must be > 0, got {width} x {height}")
            _film_crop(film, width, height, fw)
        spp = None
        if sampler is not None:
            sw = self.locs.get(id(sampler), where)
            for k in sampler:
                if k not in ("type", "id", "sample_count"):
                    self.warn_once(f"{sw}: ignoring sampler parameter '{k}'", sw)
            if sampler.get("type") != "independent":
                self.warn_once(f"{sw}: sampler {sampler.get('type')!r} ignored: torch_restcv uses its own counter-based RNG", sw)
            if "sample_count" in sampler:
                spp = int(sampler["sample_count"])
                if spp <= 0:
                    raise SceneError(f"{sw}: sample_count must be > 0, got {spp}")
        near = float(obj.get("near_clip", 1e-2))
        if not (np.isfinite(near) and near >= 0):
            raise SceneError(f"{where}: near_clip must be a finite distance >= 0, got {obj['near_clip']!r}")
        try:
            pp = tuple(float(obj.get(f"principal_point_offset_{a}", 0.0)) for a in "xy")
        except (TypeError, ValueError):
            raise SceneError(f"{where}: principal_point_offset_x / _y must be floats") from None
        if not all(np.isfinite(pp)):
            raise SceneError(f"{where}: principal_point_offset_x / _y must be finite, got {list(pp)}")
        cam = Camera(to_world=torch.from_numpy(m.copy()), fov=fov, fov_axis=axis, width=width, height=height,
                     near_clip=near, type=kind, principal_point=pp, **lens)
        return cam, spp

    def max_depth(self, key: str, obj: dict) -> int | None:
        where = self.where(obj, key)
        if obj["type"] not in ("path", "volpath"):
            self.warn_once(f"{where}: integrator {obj['type']!r} is rendered as a path tracer", where)
        for k in obj:
            if obj["type"] in ("path", "volpath") and k in ("rr_depth", "hide_emitters"):
                # volpath's own parameters: used by pt in scenes with media (scene_media), else ignored
                v = obj[k]
                ok = isinstance(v, bool) if k == "hide_emitters" else \
                    (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1)
                if not ok:
                    raise SceneError(f"{where}: '{k}' must be {'a boolean' if k == 'hide_emitters' else 'an integer >= 1'}"
                                     f", got {v!r}")
                self.volpath_params[k] = (where, v if k == "hide_emitters" else int(v))
            elif k not in ("type", "id", "max_depth"):
                self.warn_once(f"{where}: ignoring integrator parameter '{k}'", where)
        if "max_depth" not in obj:
            return None
        md = obj["max_depth"]
        if isinstance(md, bool) or not isinstance(md, (int, np.integer)) or md < -1:
            raise SceneError(f"{where}: max_depth must be an integer >= -1 (-1: unbounded), got {md!r}")
        return int(md)

    def environment(self, key: str, obj: dict) -> np.ndarray | EnvironmentMap:
        where = self.where(obj, key)
        t = obj["type"]
        if t == "envmap":
            extra = set(obj) - {"type", "id", "filename", "data", "scale", "to_world", "mis_compensation"}
            if extra:
                raise SceneError(f"{where}: unknown parameter(s) {sorted(extra)} for an envmap emitter")
            if ("filename" in obj) == ("data" in obj):
                raise SceneError(f"{where}: envmap needs exactly one of 'filename' and 'data' ((H, W, 3) array)")
            if obj.get("mis_compensation"):   # changes the variance only, not the expectation
                self.warn_once(f"{where}: envmap 'mis_compensation' ignored", where)
            scale, _ = self.deref(obj.get("scale", 1.0), where)
            if isinstance(scale, bool) or not isinstance(scale, (int, float, np.integer, np.floating)):
                raise SceneError(f"{where}: envmap 'scale' must be a number, got {scale!r}")
            m = _matrix(obj["to_world"], where) if "to_world" in obj else None
            if "data" in obj:
                return make_envmap(obj["data"], float(scale), m, where)
            return load_envmap(str(obj["filename"]), float(scale), m, where)
        if t == "area":
            raise SceneError(f"{where}: an 'area' emitter must be attached to a shape")
        if t != "constant":
            raise SceneError(f"{where}: emitter type {t!r} is not supported (area and constant are)")
        extra = set(obj) - {"type", "id", "radiance"}
        if extra:
            raise SceneError(f"{where}: unknown parameter(s) {sorted(extra)} for a constant emitter")
        rad, _ = self.deref(obj.get("radiance", 1.0), where)
        return _color(rad, where, "radiance", emitter=True)

    def delta_light(self, key: str, obj: dict) -> dict:
        """A ``point`` / ``spot`` / ``directional`` emitter as a dict for :meth:`DeltaLights.from_list`."""
        where = self.where(obj, key)
        t = obj["type"]
        allowed = {"point": {"intensity", "position", "to_world"},
                   "spot": {"intensity", "cutoff_angle", "beam_width", "to_world", "texture"},
                   "directional": {"irradiance", "direction", "to_world"},
                   "projector": {"irradiance", "scale", "fov", "fov_axis", "focal_length", "to_world"}}[t] | {"type", "id"}
        extra = set(obj) - allowed
        if extra:
            raise SceneError(f"{where}: unknown or unsupported parameter(s) {sorted(extra)} for a {t} emitter")
        if "to_world" in obj and ("position" in obj or "direction" in obj):
            raise SceneError(f"{where}: give either 'to_world' or '{'position' if t == 'point' else 'direction'}', not both")
        m = _matrix(obj["to_world"], where) if "to_world" in obj else np.eye(4)

        def vec(name: str) -> np.ndarray:
            v, _ = self.deref(obj[name], where)
            try:
                a = np.array(v, dtype=np.float64).reshape(3)
            except (TypeError, ValueError):
                raise SceneError(f"{where}: '{name}' must be 3 numbers, got {v!r}") from None
            if not np.isfinite(a).all():
                raise SceneError(f"{where}: '{name}' must be finite, got {a.tolist()}")
            return a

        pos = vec("position") if "position" in obj else m[:3, 3]
        axis = vec("direction") if "direction" in obj else m[:3, :3] @ np.array([0.0, 0.0, 1.0])
        n = np.linalg.norm(axis)
        if not n > 0:
            raise SceneError(f"{where}: the light's direction must be non-zero")
        what = "irradiance" if t in ("directional", "projector") else "intensity"
        value, _ = self.deref(obj.get(what, 1.0), where)
        if t == "projector":
            return self.projector(obj, where, m, pos, axis / n, value)
        cutoff = beam = math.pi
        if t == "spot":
            c, _ = self.deref(obj.get("cutoff_angle", 20.0), where)
            b, _ = self.deref(obj.get("beam_width", None), where) if "beam_width" in obj else (None, None)
            try:
                cutoff, beam = spot_angles(float(c), None if b is None else float(b))
            except (TypeError, ValueError):
                raise SceneError(f"{where}: cutoff_angle / beam_width must be numbers in degrees") from None
            if not (0 < cutoff <= math.pi and 0 <= beam):
                raise SceneError(f"{where}: cutoff_angle must be in (0, 180] degrees, got {c!r}")
        kind = {"point": POINT, "spot": SPOT, "directional": DIRECTIONAL}[t]
        out = {"kind": kind, "position": pos.tolist(), "axis": (axis / n).tolist(),
               "value": _color(value, where, what, emitter=True).tolist(), "cutoff": cutoff, "beam": beam,
               "to_local": np.linalg.inv(m[:3, :3]).tolist()}
        if "texture" in obj:
            out["texture"] = self.spot_texture(obj["texture"], where)
        return out

    def projector(self, obj: dict, where: str, m: np.ndarray, pos: np.ndarray, axis: np.ndarray, value: Any) -> dict:
        """Mitsuba's ``projector``: a delta light projecting its ``irradiance`` (a constant, or a bitmap /
        checkerboard image whose aspect ratio shapes the frustum) times ``scale`` over the field of
        view ``fov`` / ``fov_axis`` or ``focal_length`` (Mitsuba's ``parse_fov``, as for sensors)."""
        from ..materials.parse import parse_texture
        from .camera import tan_half_fov

        try:
            scale = float(self.deref(obj.get("scale", 1.0), where)[0])
        except (TypeError, ValueError):
            raise SceneError(f"{where}: 'scale' must be a float, got {obj.get('scale')!r}") from None
        resolved = self.resolve_value(value, where, key="irradiance")
        spec = None
        if isinstance(resolved, dict) and resolved.get("type") in ("bitmap", "checkerboard"):
            spec = parse_texture(resolved, where, key="irradiance")
            if (spec.data < 0).any():
                raise SceneError(f"{where}: irradiance: negative texels (minimum {spec.data.min():g})")
            h, w = spec.data.shape[:2]
            rgb = np.full(3, scale)
        else:
            h = w = 1
            rgb = _color(resolved, where, "irradiance", emitter=True) * scale
        if "fov" in obj and "focal_length" in obj:
            raise SceneError(f"{where}: give either 'fov' or 'focal_length', not both")
        if "focal_length" in obj:
            f = str(obj["focal_length"])
            try:
                fl = float(f[:-2] if f.endswith("mm") else f)
            except ValueError:
                raise SceneError(f"{where}: focal_length must look like '50mm', got {f!r}") from None
            fov, axis_name = float(np.degrees(2 * np.arctan(np.hypot(36.0, 24.0) / (2 * fl)))), "diagonal"
        else:
            try:
                fov = float(self.deref(obj.get("fov", 45.0), where)[0])
            except (TypeError, ValueError):
                raise SceneError(f"{where}: 'fov' must be a float in degrees, got {obj.get('fov')!r}") from None
            axis_name = str(obj.get("fov_axis", "x")).lower()
        if axis_name not in _FOV_AXES:
            raise SceneError(f"{where}: fov_axis must be one of {_FOV_AXES}, got {axis_name!r}")
        if not 0 < fov < 180:
            raise SceneError(f"{where}: fov must be in (0, 180) degrees, got {fov}")
        tx, ty = tan_half_fov(Camera(to_world=torch.eye(4, dtype=torch.float64), fov=fov, fov_axis=axis_name),
                              int(w), int(h))
        out = {"kind": PROJECTOR, "position": pos.tolist(), "axis": axis.tolist(), "value": rgb.tolist(),
               "cutoff": math.pi, "beam": math.pi, "to_local": np.linalg.inv(m[:3, :3]).tolist(),
               "frustum": [0.5 / tx, 0.5 / ty]}
        if spec is not None:
            out["texture"] = spec
        return out

    def spot_texture(self, tex: Any, where: str):
        """A spot's projected ``texture`` as a validated TextureSpec: as in Mitsuba it must vary over
        uv (a bitmap or a checkerboard; a constant belongs in ``intensity``), and as an emitted
        quantity its texels must be >= 0."""
        from ..materials.parse import parse_texture

        resolved = self.resolve_value(tex, where, key="texture")
        if not isinstance(resolved, dict) or resolved.get("type") not in ("bitmap", "checkerboard"):
            got = resolved.get("type") if isinstance(resolved, dict) else resolved
            raise SceneError(f"{where}: texture: a spot's texture must vary over the image (a bitmap or a "
                             f"checkerboard, as in Mitsuba; a constant colour goes in 'intensity'), got {got!r}")
        spec = parse_texture(resolved, where, key="texture")
        if (spec.data < 0).any():
            raise SceneError(f"{where}: texture: negative texels (minimum {spec.data.min():g}); a spot's "
                             "texture scales an emitted intensity and must be >= 0")
        return spec

    # -- whole scene ---------------------------------------------------------------------------------
    def build(self, device) -> Scene:
        d = self.d
        if not isinstance(d, Mapping):
            raise SceneError(f"{self.source}: a scene dict must be a mapping, got {type(d).__name__}")
        if d.get("type") != "scene":
            raise SceneError(f"{self.source}: the root dict needs \"type\": \"scene\", got {d.get('type')!r}")
        entries = [(k, v) for k, v in d.items() if k != "type"]
        for k, v in entries:
            if not isinstance(v, dict) or not isinstance(v.get("type"), str):
                raise SceneError(f"{self.source}: '{k}' must be a dict with a 'type', got {type(v).__name__}")
            self.registry.setdefault(k, v)
        for _, v in entries:
            self.collect_ids(v)
        referenced: set[str] = set()
        for _, v in entries:
            _referenced_ids(v, referenced)
        # Ids that a sensor uses as its film (those of an add-on film type are known only by that role)
        film_ids = {r.get("id") for _, v in entries if v["type"] in SENSOR_TYPES for fk, r in v.items()
                    if _is_film_key(fk) and isinstance(r, dict) and r.get("type") == "ref"}
        shapes, camera, spp, max_depth, env, envmap, deltas = [], None, None, None, None, None, []
        n_sensors = n_integrators = 0
        for k, v in entries:
            t = v["type"]
            loc = self.where(v, k)
            used = k in referenced or v.get("id") in referenced
            if t == "instance":
                shapes += self.instance(k, v)
            elif t in SHAPE_TYPES:
                shapes.append((k, v))
            elif t == "shapegroup":
                self.shapegroup_children(k, v)  # validated even when unused
                if not used:
                    self.warn_once(f"{loc}: shapegroup '{k}' is not used by any instance: ignored", loc)
            elif t in _UNSUPPORTED_SHAPES:
                raise SceneError(f"{loc}: shape type {t!r} is not supported")
            elif t in SENSOR_TYPES:
                n_sensors += 1
                if n_sensors == 1:
                    camera, spp = self.camera(k, v)
                else:
                    self.warn_once(f"{loc}: only the first sensor is used", loc)
            elif t in INTEGRATOR_TYPES:
                n_integrators += 1
                if n_integrators == 1:
                    max_depth = self.max_depth(k, v)
                else:
                    self.warn_once(f"{loc}: only the first integrator is used", loc)
            elif t in ("point", "spot", "directional", "projector"):
                deltas.append(self.delta_light(k, v))
            elif t in EMITTER_TYPES:
                if t == "area" and used:
                    continue  # declared here, attached to shapes through <ref>
                e = self.environment(k, v)
                if isinstance(e, EnvironmentMap) or envmap is not None:
                    if env is not None or envmap is not None:   # Mitsuba: one environment emitter per scene
                        raise SceneError(f"{loc}: only one environment emitter per scene when one is an 'envmap'")
                    envmap = e
                    continue
                env = e if env is None else env + e
            elif t in BSDF_TYPES | TEXTURE_TYPES:
                continue  # used through references; a library of unused materials is normal (Mitsuba is silent)
            elif t in FILM_TYPES | SAMPLER_TYPES | RFILTER_TYPES | MEDIUM_TYPES or (
                    t not in _KNOWN_TYPES and (k in film_ids or v.get("id") in film_ids or _is_film_key(k))):
                # Declared at the top level for references; media are only an error where something uses one
                if not used:
                    self.warn_once(f"{loc}: unused {t!r} object '{k}' (nothing references it): ignored", loc)
            elif t == "ref":
                raise SceneError(f"{self.source}: '{k}': a reference cannot stand at the top level")
            else:
                raise SceneError(f"{loc}: unknown object type {t!r}{_did_you_mean(t)}")
        # One material slot per BSDF actually used, in order of first use; shapes left without
        # triangles (all degenerate) keep their place in shape_names.

        # (A scene without shapes loads, as in Mitsuba: pt renders its environment or black; the
        # reuse methods refuse it, integrators/base.py. The empty rows keep every concatenation valid.)
        verts, norms, uvs = [np.zeros((0, 3, 3), np.float32)], [np.zeros((0, 3, 3), np.float32)], [np.zeros((0, 3, 2), np.float32)]
        mids, sids, etex = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
        emis, names = [np.zeros((0, 3), np.float32)], []
        dropped: list[tuple[str, int]] = []
        with_attrs = []   # (triangles, material, where) of shapes with mesh attributes
        for i, (k, v) in enumerate(shapes):
            tris, mat, rad, name = self.shape(k, v)
            n = tris.vertices.shape[0]
            with_attrs.append((tris if tris.attributes else n, mat, self.where(v, k)))
            verts.append(tris.vertices)
            norms.append(tris.normals)
            uvs.append(tris.uvs)
            mids.append(np.full(n, mat, dtype=np.int64))
            textured = isinstance(rad, int)   # an emission texture's index (the rows are filled below)
            emis.append(np.zeros((n, 3), np.float32) if textured else np.broadcast_to(rad, (n, 3)))
            etex.append(np.full(n, rad if textured else -1, dtype=np.int64))
            sids.append(np.full(n, i, dtype=np.int64))
            names.append(name)
            if tris.n_dropped:
                dropped.append((name, tris.n_dropped))
        if dropped:
            total = sum(n for _, n in dropped)
            head = ", ".join(f"{s}: {n}" for s, n in dropped[:5]) + (", ..." if len(dropped) > 5 else "")
            empty = [nm for nm, v in zip(names, verts[1:]) if v.shape[0] == 0]
            tail = f"; {len(empty)} shape(s) had only degenerate triangles and are left out ({', '.join(empty[:5])})" if empty else ""
            _warn(f"{self.source}: dropped {total} degenerate (zero-area) triangle(s) in {len(dropped)} shape(s) "
                  f"({head}){tail}")
        # Mesh attributes read by mesh_attribute textures (materials are known once every shape is read)
        used_attrs = [_attribute_names(m) for m in self.materials]
        scalar_attrs = [_attribute_names(m, scalar_only=True) for m in self.materials]
        attrs = {a: [_shape_attribute(tris, a, a in used_attrs[mat], where, one_channel=a in scalar_attrs[mat])
                     for tris, mat, where in with_attrs]
                 for a in sorted(set().union(*used_attrs))}
        V = np.concatenate(verts)
        if V.shape[0] == 0 and shapes:
            raise SceneError(f"{self.source}: empty scene: every triangle has zero area")
        if camera is None:
            camera = _default_camera(V if V.shape[0] else np.zeros((1, 3, 3)))
        E = np.concatenate(emis)
        tex_id = np.concatenate(etex) if self.emission_textures else None
        if tex_id is not None:   # textured triangles: the selection weight (materials/emission.py)
            from ..materials.emission import triangle_mean_radiance

            E = np.array(E, dtype=np.float32)
            on = tex_id >= 0
            E[on] = triangle_mean_radiance(self.emission_specs, np.concatenate(uvs), tex_id)[on]
        t = lambda a, dt=torch.float32: torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dt)  # noqa: E731
        camera.to_world = camera.to_world.to(device=device, dtype=torch.float64)
        return Scene(
            vertices=t(V), normals=t(np.concatenate(norms)), uvs=t(np.concatenate(uvs)),
            material_id=t(np.concatenate(mids), torch.int64), emission=t(E),
            shape_id=t(np.concatenate(sids), torch.int64), materials=self.materials, camera=camera,
            material_names=self.material_names, shape_names=names,
            env_radiance=None if env is None else t(env), envmap=envmap,
            delta_lights=DeltaLights.from_list(deltas) if deltas else None, max_depth=max_depth, spp=spp, source=self.source,
            attributes={a: t(np.concatenate(parts)) for a, parts in attrs.items()},
            emission_texture=None if tex_id is None else t(tex_id, torch.int64),
            emission_textures=self.emission_textures, media=self.scene_media(shapes))


def _rawconstant_bitmap(v: dict, loc: Any, key: str) -> dict:
    """Mitsuba's ``rawconstant`` texture (``value``: a float or a 3-vector, returned as given, with no
    colour conversion) as the 1 x 1 raw bitmap that returns the same value everywhere (a normal map's
    constant normal, a constant roughness, ...)."""
    extra = set(v) - {"type", "id", "value"}
    if extra:
        raise SceneError(f"{loc}: '{key}': unknown rawconstant parameter(s) {sorted(extra)} (value)")
    try:
        a = np.array(v.get("value", 1.0), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SceneError(f"{loc}: '{key}': rawconstant 'value' must be a float or 3 floats, got {v.get('value')!r}") from None
    if a.size not in (1, 3) or not np.isfinite(a).all():
        raise SceneError(f"{loc}: '{key}': rawconstant 'value' must be a finite float or 3 floats, got {a.tolist()}")
    return {"type": "bitmap", "data": a.reshape(1, 1, -1).astype(np.float32), "raw": True,
            "filter_type": "nearest", "filename": "<rawconstant>"}


def _mesh_attribute(v: dict, loc: Any, key: str) -> dict:
    """A validated ``mesh_attribute`` texture: ``{"type": "mesh_attribute", "name": str, "scale": float}``.

    As Mitsuba: ``name`` must start with ``vertex_`` or ``face_`` (a PLY attribute, e.g. ``vertex_color``
    from ``r g b`` properties or ``vertex_Col`` from ``Col_x Col_y Col_z``); ``scale`` defaults to 1.
    """
    for k in v:
        if k not in ("type", "name", "scale", "id"):
            raise SceneError(f"{loc}: '{key}': unknown mesh_attribute parameter '{k}' (name, scale)")
    name = v.get("name")
    if not isinstance(name, str) or not name.startswith(("vertex_", "face_")):
        raise SceneError(f"{loc}: '{key}': mesh_attribute 'name' must start with 'vertex_' or 'face_', got {name!r}")
    try:
        scale = float(v.get("scale", 1.0))
    except (TypeError, ValueError):
        raise SceneError(f"{loc}: '{key}': mesh_attribute 'scale' must be a float, got {v.get('scale')!r}") from None
    if not np.isfinite(scale):
        raise SceneError(f"{loc}: '{key}': mesh_attribute 'scale' must be finite")
    return {"type": "mesh_attribute", "name": name, "scale": scale}


#: BSDF parameters read as one float (Mitsuba's ``eval_1``): a mesh_attribute there needs one channel
_SCALAR_PARAMS = ("weight", "opacity")


def _attribute_names(m: Any, scalar_only: bool = False) -> set[str]:
    """Names of the ``mesh_attribute`` textures used anywhere in a resolved BSDF dict (``scalar_only``:
    those used as a float parameter, :data:`_SCALAR_PARAMS`)."""
    if not isinstance(m, dict):
        return set()
    if m.get("type") == "mesh_attribute":
        return set() if scalar_only else {m["name"]}
    out = set()
    for k, x in m.items():
        if scalar_only and k in _SCALAR_PARAMS and isinstance(x, dict) and x.get("type") == "mesh_attribute":
            out.add(x["name"])
        else:
            out |= _attribute_names(x, scalar_only)
    return out


def _shape_attribute(tris: M.Triangles | int, name: str, required: bool, where: str,
                     one_channel: bool = False) -> np.ndarray:
    """(n, 3, 3) per-corner values of attribute ``name`` on one shape's n triangles (``tris``: the
    triangles, or n for a shape without attributes); one channel is broadcast to three, as Mitsuba's
    ``eval`` of a 1D attribute; zeros on shapes whose material does not read it. ``one_channel``: the
    material reads it as a float (a blend weight, an opacity), which needs a one-channel attribute."""
    n = tris if isinstance(tris, int) else tris.vertices.shape[0]
    a = None if isinstance(tris, int) else tris.attributes.get(name)
    if a is None:
        if required:
            have = "none" if isinstance(tris, int) else ", ".join(sorted(tris.attributes))
            raise SceneError(f"{where}: its BSDF reads mesh attribute '{name}', which the shape does not have "
                             f"(attributes: {have})")
        return np.zeros((n, 3, 3), dtype=np.float32)
    if one_channel and required and a.shape[-1] != 1:
        raise SceneError(f"{where}: its BSDF reads mesh attribute '{name}' as a float (a blend weight or an "
                         f"opacity), which needs a one-channel attribute; it has {a.shape[-1]} (Mitsuba's "
                         "eval_attribute_1 rejects it too)")
    if a.shape[-1] != 3:
        a = np.repeat(a[..., :1], 3, axis=-1)
    if not np.isfinite(a).all():
        raise SceneError(f"{where}: mesh attribute '{name}' contains NaN/Inf values")
    return a.astype(np.float32)


def _inline_mesh(obj: dict, key: str, where: str) -> M.MeshData:
    """``{"type": "mesh", "vertices": (V, 3), "faces": (F, 3)[, "normals": (V, 3)][, "uvs": (V, 2)]}``."""
    def arr(name: str, cols: int, dtype) -> np.ndarray | None:
        if obj.get(name) is None:
            return None
        try:
            a = np.asarray(obj[name], dtype=dtype)
            return a.reshape(-1, cols)
        except (TypeError, ValueError):
            raise SceneError(f"{where}: inline mesh '{name}' must be an array of shape (N, {cols})") from None

    vertices, faces = arr("vertices", 3, np.float64), arr("faces", 3, np.int64)
    if vertices is None or faces is None:
        raise SceneError(f"{where}: an inline mesh needs 'vertices' and 'faces'")
    normals, uvs = arr("normals", 3, np.float64), arr("uvs", 2, np.float64)
    for name, a in (("normals", normals), ("uvs", uvs)):
        if a is not None and a.shape[0] != vertices.shape[0]:
            raise SceneError(f"{where}: inline mesh has {vertices.shape[0]} vertices but {a.shape[0]} {name}")
    return M.MeshData(vertices, faces, normals, uvs, name=str(obj.get("name", key)))


def _default_camera(vertices: np.ndarray) -> Camera:
    """Looks down +z at the bounding box from in front of it, 45 degrees along x (Mitsuba 2's default)."""
    lo, hi = vertices.reshape(-1, 3).min(0).astype(np.float64), vertices.reshape(-1, 3).max(0).astype(np.float64)
    c, ext = (lo + hi) / 2, hi - lo
    dist = max(float(ext.max()), 1e-6) / (2 * np.tan(np.radians(45.0 / 2)))
    m = np.eye(4)
    m[:3, 3] = [c[0], c[1], lo[2] - dist]
    return Camera(to_world=torch.from_numpy(m), fov=45.0, fov_axis="x")


def build_scene(scene: Mapping[str, Any], device: torch.device | str = "cpu", source: str = "<dict>",
                where: dict[int, str] | None = None) -> Scene:
    """Build a :class:`Scene` from a Mitsuba-style dict (see module docstring).

    Args:
        where: optional map ``id(obj dict) -> location`` (from the XML/YAML converters) used in messages.
    """
    out = _Builder(scene, source, where).build(device)
    # Validate every material now, so that a bad parameter is reported at load time with the file.
    from ..materials import MaterialTable

    try:
        MaterialTable(out.materials, names=out.material_names, device="cpu")
    except SceneError as e:
        raise SceneError(f"{source}: {e}") from None
    return out


def load_scene(source: str | Path | Mapping[str, Any], device: torch.device | str = "cpu", **params: Any) -> Scene:
    """Load a scene from a file (.xml, .yaml/.yml, .obj .ply .glb .gltf .stl .off) or a Mitsuba-style dict.

    Args:
        source: path or dict (``mi.load_dict`` structure, ``to_world`` as a (4, 4) nested list).
        device: where the Scene's tensors live.
        **params: values for ``$name`` parameters of an XML file (override its ``<default>`` values),
            like ``mi.load_file(path, resx=64)``.
    Returns:
        The :class:`~torch_restcv.scene.scene.Scene`, float32 tensors on ``device``.
    Raises:
        SceneError: the source is missing, malformed or uses unsupported features (the message names
            the file, the element and what was expected).
    """
    if isinstance(source, Mapping):
        if params:
            raise SceneError(f"<dict>: parameters {sorted(params)} only apply to XML files")
        return build_scene(source, device, "<dict>")
    path = Path(source).expanduser()
    if not path.is_file():
        raise SceneError(f"{path}: scene file does not exist")
    ext = path.suffix.lower()
    if ext == ".xml":
        from .mitsuba import parse_xml

        d, where = parse_xml(path, params)
        return build_scene(d, device, str(path), where)
    if params:
        raise SceneError(f"{path}: parameters {sorted(params)} only apply to XML files")
    if ext in (".yaml", ".yml"):
        from .yaml_scene import parse_yaml

        d, where = parse_yaml(path)
        return build_scene(d, device, str(path), where)
    if ext in MESH_EXTENSIONS:
        return build_scene(M.mesh_file_to_dict(path), device, str(path))
    raise SceneError(f"{path}: unsupported scene file type '{ext}' (expected .xml, .yaml, .yml or one of "
                     f"{', '.join(MESH_EXTENSIONS)})")
