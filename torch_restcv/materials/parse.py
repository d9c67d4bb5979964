"""Validation of Mitsuba-style BSDF dicts into flat per-BSDF records (:class:`Slot`).

Every problem raises :class:`~torch_restcv.errors.SceneError` naming the material (index and
name) and the key path, what was expected and what arrived, e.g.::

    material 3 ('Glass'): int_ior: expected a float > 0 or a known IOR name, got -1

Accepted spectrum values: a float, a list of 3 floats, ``{"type": "rgb", "value": ...}``,
``{"type": "spectrum", "value": float}`` and, for ``reflectance`` / ``diffuse_reflectance`` /
``specular_reflectance`` / ``specular_transmittance`` only, ``{"type": "bitmap", "data": (H, W, 3), ...}`` and
``{"type": "checkerboard", "color0": ..., "color1": ..., "to_uv": ...}``.

``normalmap`` / ``bumpmap`` (Mitsuba's shading-normal perturbations, :mod:`.perturb`) wrap the whole
material: they are the outermost BSDF, or the only child of a ``twosided`` (then the nested BSDF is
one-sided and the twosided flip happens before the perturbation, as Mitsuba's nesting order implies).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import SceneError
from ._ior import CONDUCTOR_IOR, DIELECTRIC_IOR
from .fresnel import fresnel_diffuse_reflectance
from .principled import DEFAULTS as _PRINCIPLED_DEFAULTS, PARAMS as _PRINCIPLED_PARAMS, \
    TEXTURABLE as _PRINCIPLED_TEXTURABLE
from .record import MaterialKind
from ..texture import FILTERS, WRAP_MODES

__all__ = ["Slot", "TextureSpec", "AttributeSpec", "PerturbSpec", "parse_material", "parse_texture"]

_TEXTURABLE = ("reflectance", "diffuse_reflectance", "specular_reflectance", "specular_transmittance", "base_color")
#: principled's float sampling rates: Mitsuba key -> column of :data:`.principled.PARAMS`
_PRINCIPLED_RATES = {"diffuse_reflectance_sampling_rate": "diffuse_rate",
                     "main_specular_sampling_rate": "specular_rate", "clearcoat_sampling_rate": "clearcoat_rate"}
_COMMON = {"type", "id", "name"}
_KEYS = {
    "diffuse": {"reflectance"},
    "roughconductor": {"distribution", "alpha", "alpha_u", "alpha_v", "eta", "k", "material",
                       "specular_reflectance", "sample_visible"},
    "conductor": {"eta", "k", "material", "specular_reflectance"},
    "roughplastic": {"distribution", "alpha", "alpha_u", "alpha_v", "int_ior", "ext_ior", "diffuse_reflectance",
                     "specular_reflectance", "nonlinear", "sample_visible"},
    "plastic": {"int_ior", "ext_ior", "diffuse_reflectance", "specular_reflectance", "nonlinear"},
    "dielectric": {"int_ior", "ext_ior", "specular_reflectance", "specular_transmittance"},
    "roughdielectric": {"distribution", "alpha", "alpha_u", "alpha_v", "int_ior", "ext_ior", "specular_reflectance",
                        "specular_transmittance", "sample_visible"},
    "thindielectric": {"int_ior", "ext_ior", "specular_reflectance", "specular_transmittance"},
    "null": set(),
    "pplastic": {"distribution", "alpha", "alpha_u", "alpha_v", "int_ior", "ext_ior", "eta", "diffuse_reflectance",
                 "specular_reflectance", "sample_visible"},
    "principled": {"base_color", "eta", "specular", *_PRINCIPLED_TEXTURABLE, *_PRINCIPLED_RATES},
}
#: BSDFs that wrap others: ``twosided`` (one or two), ``mask`` (one, plus ``opacity``),
#: ``blendbsdf`` (two, plus ``weight``).
_WRAPPERS = ("twosided", "mask", "blendbsdf")
#: Shading-normal perturbations (one nested BSDF; outermost, or the only child of a twosided).
_PERTURBATIONS = ("normalmap", "bumpmap")
_TYPES = tuple(_KEYS) + _WRAPPERS + _PERTURBATIONS
#: Types with a transmission (or null) lobe: not allowed inside ``twosided`` (as in Mitsuba).
_TRANSMISSIVE = ("dielectric", "roughdielectric", "thindielectric", "null", "mask")


@dataclass
class TextureSpec:
    """A validated bitmap: (H, W, 3) float64 ``data``, ``filter_type``, ``wrap_mode``, luminance
    ``mean`` and an optional (3, 3) ``to_uv`` affine matrix."""

    data: np.ndarray
    filter_type: str
    wrap_mode: str
    mean: float
    to_uv: np.ndarray | None = None


@dataclass
class AttributeSpec:
    """A ``mesh_attribute`` texture: ``scale`` times the hit's interpolated mesh attribute ``name``
    (``SurfaceInteraction.attributes``; the loader checks that every shape using it has it)."""

    name: str
    scale: float = 1.0


Spectrum = Any  # tuple[float, float, float] | TextureSpec | AttributeSpec


@dataclass
class PerturbSpec:
    """A validated ``normalmap`` / ``bumpmap`` around a material (see :mod:`.perturb`).

    ``kind``: ``"normalmap"`` or ``"bumpmap"``; ``texture``: the normal map (RGB in [0, 1]) or the
    height map (luminance); ``scale``: the bump map's height scale; ``flip_invalid`` /
    ``shadowing``: Mitsuba's ``flip_invalid_normals`` / ``use_shadowing_function``; ``pre_flip``:
    the perturbation sits inside a ``twosided`` (the back side is mirrored first).
    """

    kind: str
    texture: TextureSpec
    scale: float = 1.0
    flip_invalid: bool = True
    shadowing: bool = True
    pre_flip: bool = False


@dataclass
class Slot:
    """One flat (non-``twosided``) BSDF with all model parameters resolved; see :class:`SurfaceBSDF`."""

    kind: MaterialKind
    twosided: bool = False
    ggx: bool = False
    visible: bool = True
    alpha_u: float = 0.0
    alpha_v: float = 0.0
    eta: tuple = (0.0, 0.0, 0.0)
    k: tuple = (0.0, 0.0, 0.0)
    ior: float = 1.0
    diffuse: Spectrum = (0.0, 0.0, 0.0)
    specular: Spectrum = (1.0, 1.0, 1.0)
    transmittance: Spectrum = (1.0, 1.0, 1.0)
    spec_weight: float = 0.5
    nonlinear: bool = False
    r_int: float = 0.0
    t_avg: float = 1.0
    table_key: tuple | None = None   # (ggx, alpha, eta) of the roughplastic tables
    opacity: Any = 1.0               # float | TextureSpec (luminance): ``mask`` opacity, 1 when unmasked
    blend_w: Any = 0.0               # float | TextureSpec (luminance): ``blendbsdf`` weight of the second BSDF
    principled: tuple | None = None  # ``principled``: the values of :data:`.principled.PARAMS` (float | TextureSpec)


class _Ctx:
    """Error context: ``material <i> ('<name>'): <path>`` (or ``<who>: <path>`` outside a material)."""

    def __init__(self, index: int, name: str | None, path: str = "", who: str | None = None):
        self.index, self.name, self.path, self.who = index, name, path, who

    def child(self, key: str) -> "_Ctx":
        return _Ctx(self.index, self.name, f"{self.path}{key}.", self.who)

    def error(self, key: str, msg: str) -> SceneError:
        who = self.who or f"material {self.index}" + (f" ({self.name!r})" if self.name else "")
        return SceneError(f"{who}: {self.path}{key}: {msg}")

    def expected(self, key: str, what: str, got: Any) -> SceneError:
        return self.error(key, f"expected {what}, got {_fmt(got)}")


def _fmt(v: Any) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k!r}: ..." for k in v) + "}"
    if isinstance(v, np.ndarray):
        return f"array of shape {v.shape}"
    if isinstance(v, numbers.Real) and not isinstance(v, bool):
        return f"{float(v):g}" if isinstance(v, float) else str(v)
    return repr(v)


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


# ---- Value parsers ---------------------------------------------------------------------------
def _float(ctx: _Ctx, d: dict, key: str, default: float, lo: float = -math.inf, lo_open: bool = False) -> float:
    v = d.get(key, default)
    bound = f" {'>' if lo_open else '>='} {lo:g}" if lo > -math.inf else ""
    if not _is_real(v) or not math.isfinite(float(v)) or (float(v) <= lo if lo_open else float(v) < lo):
        raise ctx.expected(key, f"a finite float{bound}", v)
    return float(v)


def _bool(ctx: _Ctx, d: dict, key: str, default: bool) -> bool:
    v = d.get(key, default)
    if not isinstance(v, (bool, np.bool_)):
        raise ctx.expected(key, "a bool", v)
    return bool(v)


def _choice(ctx: _Ctx, d: dict, key: str, default: str, choices) -> str:
    v = d.get(key, default)
    if not isinstance(v, str) or v.lower() not in choices:
        raise ctx.expected(key, "one of " + ", ".join(repr(c) for c in choices), v)
    return v.lower()


def _ior(ctx: _Ctx, d: dict, key: str, default: str) -> float:
    v = d.get(key, default)
    if isinstance(v, str) and v.lower() in DIELECTRIC_IOR:
        return DIELECTRIC_IOR[v.lower()]
    if _is_real(v) and math.isfinite(float(v)) and float(v) > 0:
        return float(v)
    raise ctx.expected(key, "a float > 0 or a known IOR name", v)


def _spectrum(ctx: _Ctx, d: dict, key: str, default, nonneg: bool = False) -> Spectrum:
    v = d.get(key, default)
    if isinstance(v, dict):
        t = v.get("type")
        if t in ("bitmap", "checkerboard", "mesh_attribute"):
            if key not in _TEXTURABLE:
                raise ctx.error(key, "textures are only supported for " + ", ".join(_TEXTURABLE))
            if t == "mesh_attribute":
                return _mesh_attribute(ctx.child(key), v)
            return _bitmap(ctx.child(key), v) if t == "bitmap" else _checkerboard(ctx.child(key), v)
        if t not in ("rgb", "spectrum") or "value" not in v:
            raise ctx.expected(key, "a float, 3 floats, {'type': 'rgb', 'value': ...}, a bitmap or a checkerboard", v)
        v = v["value"]
    arr = np.asarray(v, dtype=object).ravel() if not _is_real(v) else np.asarray([v], dtype=object)
    if arr.size not in (1, 3) or not all(_is_real(x) for x in arr):
        raise ctx.expected(key, "a float or 3 floats", v)
    vals = np.asarray(arr, dtype=np.float64)
    vals = np.repeat(vals, 3) if vals.size == 1 else vals
    if not np.all(np.isfinite(vals)):
        raise ctx.expected(key, "finite values", v)
    if nonneg and np.any(vals < 0):
        raise ctx.expected(key, "values >= 0", v)
    return tuple(float(x) for x in vals)


def _bitmap(ctx: _Ctx, v: dict) -> TextureSpec:
    for k in v:
        if k not in ("type", "data", "filter_type", "wrap_mode", "raw", "filename", "format", "to_uv", "id", "name",
                     "channels"):
            raise ctx.error(k, "unsupported bitmap parameter")
    if "data" not in v:
        raise ctx.error("data", "missing (expected an (H, W, 3) float array)")
    raw = v["data"]
    if hasattr(raw, "detach"):  # torch tensor
        raw = raw.detach().cpu().numpy()
    try:
        data = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise ctx.expected("data", "an (H, W, 3) float array", raw) from None
    ok_shape = data.ndim == 2 or (data.ndim == 3 and data.shape[-1] in (1, 3, 4))
    if not ok_shape or data.size == 0:
        raise ctx.expected("data", "an (H, W, 3) float array", data)
    if not np.all(np.isfinite(data)):
        raise ctx.error("data", "expected finite texel values, got NaN/Inf")
    filt = _choice(ctx, v, "filter_type", "bilinear", FILTERS)
    wrap = _choice(ctx, v, "wrap_mode", "repeat", WRAP_MODES)
    d3 = data[..., None] if data.ndim == 2 else data[..., :3]
    d3 = np.repeat(d3, 3, axis=-1) if d3.shape[-1] == 1 else d3
    mean = float((d3 @ np.asarray([0.212671, 0.715160, 0.072169])).mean())
    return TextureSpec(d3, filt, wrap, mean, _to_uv(ctx, v.get("to_uv")))


def _mesh_attribute(ctx: _Ctx, v: dict) -> AttributeSpec:
    """Mitsuba's ``mesh_attribute`` (``name`` starting with ``vertex_`` / ``face_``, ``scale``)."""
    for k in v:
        if k not in ("type", "name", "scale", "id"):
            raise ctx.error(k, "unsupported mesh_attribute parameter (name, scale)")
    name = v.get("name")
    if not isinstance(name, str) or not name.startswith(("vertex_", "face_")):
        raise ctx.expected("name", "a mesh attribute name starting with 'vertex_' or 'face_'", name)
    return AttributeSpec(name, _float(ctx, v, "scale", 1.0))


def _checkerboard(ctx: _Ctx, v: dict) -> TextureSpec:
    """Mitsuba's ``checkerboard`` (``color0`` default 0.4, ``color1`` default 0.2, ``to_uv``).

    Mitsuba returns ``color0`` where ``frac(u) > 1/2`` equals ``frac(v) > 1/2``, else ``color1``: that is
    exactly a 2 x 2 texture ``[[color0, color1], [color1, color0]]`` with nearest filtering and repeat
    wrapping (texel column ``floor(2u) mod 2``, row ``floor(2v) mod 2``; they differ only on the
    measure-zero lines ``frac = 1/2``), so it runs through the bitmap lookup. Its ``mean`` is Mitsuba's:
    the average of the two colours' channel means.
    """
    for k in v:
        if k not in ("type", "color0", "color1", "to_uv", "id", "name"):
            raise ctx.error(k, "unsupported checkerboard parameter (color0, color1, to_uv)")
    c0 = np.asarray(_spectrum(ctx, v, "color0", 0.4))
    c1 = np.asarray(_spectrum(ctx, v, "color1", 0.2))
    data = np.stack([np.stack([c0, c1]), np.stack([c1, c0])])   # (2, 2, 3): rows v, columns u
    mean = 0.5 * (float(c0.mean()) + float(c1.mean()))
    return TextureSpec(data, "nearest", "repeat", mean, _to_uv(ctx, v.get("to_uv")))


def parse_texture(d: dict, who: str, key: str = "radiance") -> TextureSpec:
    """A ``bitmap`` / ``checkerboard`` dict used outside a BSDF (an area emitter's ``radiance``) as an
    RGB :class:`TextureSpec`, validated as the BSDFs' spectrum textures are; errors read ``<who>: <key>: ...``."""
    ctx = _Ctx(-1, None, who=who)
    t = d.get("type") if isinstance(d, dict) else None
    if t not in ("bitmap", "checkerboard"):
        raise ctx.expected(key, "a bitmap or a checkerboard", d)
    return _bitmap(ctx.child(key), d) if t == "bitmap" else _checkerboard(ctx.child(key), d)


def _scalar_texture(ctx: _Ctx, v: dict) -> TextureSpec:
    """A bitmap or checkerboard used for a float parameter (roughness), as Mitsuba's ``Texture::eval_1``:
    the luminance of an RGB bitmap (the value of a grey one), and for a checkerboard the channel mean of
    its colours -- with color0 / color1 on the *other* squares than ``eval`` puts them (Mitsuba's
    ``eval_1`` tests ``!=`` where ``eval`` tests ``==``; reproduced so that renders agree). The texels
    hold the scalar in all three channels."""
    if v.get("type") == "bitmap":
        spec = _bitmap(ctx, v)
        lum = spec.data @ np.asarray([0.212671, 0.715160, 0.072169])
    else:
        spec = _checkerboard(ctx, v)
        c0, c1 = spec.data[0, 0].mean(), spec.data[0, 1].mean()
        lum = np.asarray([[c1, c0], [c0, c1]])
    spec.data = np.repeat(lum[..., None], 3, axis=-1)
    spec.mean = float(lum.mean()) if v.get("type") == "bitmap" else spec.mean
    return spec


def _roughness(ctx: _Ctx, d: dict, key: str) -> float | TextureSpec:
    """``alpha`` / ``alpha_u`` / ``alpha_v``: a float >= 0, or a texture where Mitsuba takes one (not
    roughplastic, whose roughness is a plain float there)."""
    v = d.get(key)
    if isinstance(v, dict) and v.get("type") in ("bitmap", "checkerboard"):
        if d.get("type") == "roughplastic":
            raise ctx.error(key, "roughplastic takes a float roughness, not a texture (as in Mitsuba)")
        spec = _scalar_texture(ctx.child(key), v)
        if (spec.data < 0).any():
            raise ctx.expected(key, "texture values >= 0", f"a minimum of {spec.data.min():g}")
        return spec
    return _float(ctx, d, key, 0.1, lo=0.0)


def _to_uv(ctx: _Ctx, m: Any) -> np.ndarray | None:
    """Mitsuba's ``to_uv``: a 4x4 matrix whose rows / columns 0, 1, 3 act on (u, v, 1); or 3x3."""
    if m is None:
        return None
    if hasattr(m, "matrix"):  # a Mitsuba / Dr.Jit transform object
        m = m.matrix
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        raise ctx.expected("to_uv", "a 4x4 or 3x3 matrix", m) from None
    if a.shape == (4, 4):
        a = a[np.ix_([0, 1, 3], [0, 1, 3])]
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ctx.expected("to_uv", "a finite 4x4 or 3x3 matrix", m)
    return a


def _mean(s: Spectrum) -> float:
    """Mitsuba's ``Texture::mean``: channel mean for RGB constants, luminance mean for bitmaps."""
    return s.mean if isinstance(s, TextureSpec) else float(np.mean(s))


def _spec_weight(ctx: _Ctx, diffuse: Spectrum, specular: Spectrum) -> float:
    for key, v in (("diffuse_reflectance", diffuse), ("specular_reflectance", specular)):
        if isinstance(v, AttributeSpec):   # Mitsuba: Texture::mean is not implemented for mesh_attribute
            raise ctx.error(key, "a mesh_attribute texture has no mean, which the plastics' sampling weight "
                                 "needs (Mitsuba rejects it too)")
    d, s = _mean(diffuse), _mean(specular)
    return s / (d + s) if d + s > 0 else 0.5


# ---- BSDF parsers ----------------------------------------------------------------------------
def _microfacet(ctx: _Ctx, d: dict, slot: Slot) -> None:
    slot.ggx = _choice(ctx, d, "distribution", "beckmann", ("beckmann", "ggx")) == "ggx"
    slot.visible = _bool(ctx, d, "sample_visible", True)
    has_uv = "alpha_u" in d or "alpha_v" in d
    if has_uv and "alpha" in d:
        raise ctx.error("alpha", "specify either 'alpha' or 'alpha_u'/'alpha_v', not both")
    if has_uv:
        for key in ("alpha_u", "alpha_v"):
            if key not in d:
                raise ctx.error(key, "missing ('alpha_u' and 'alpha_v' must both be given)")
        slot.alpha_u = _roughness(ctx, d, "alpha_u")
        slot.alpha_v = _roughness(ctx, d, "alpha_v")
    else:
        slot.alpha_u = slot.alpha_v = _roughness(ctx, d, "alpha")


def _conductor_ior(ctx: _Ctx, d: dict, slot: Slot) -> None:
    material = d.get("material", "none")
    if not isinstance(material, str):
        raise ctx.expected("material", "a conductor name", material)
    if material != "none" and material not in CONDUCTOR_IOR:
        lower = {m.lower(): m for m in CONDUCTOR_IOR}
        if material.lower() not in lower:
            raise ctx.expected("material", "a known conductor (" + ", ".join(sorted(CONDUCTOR_IOR)[:12]) + ", ...)",
                               material)
        material = lower[material.lower()]
    if material == "none" or "eta" in d:
        if material != "none":
            raise ctx.error("eta", "specify either (eta, k) or material, not both")
        slot.eta = _spectrum(ctx, d, "eta", 0.0, nonneg=True)
        slot.k = _spectrum(ctx, d, "k", 1.0, nonneg=True)
    else:
        if "k" in d:
            raise ctx.error("k", "cannot be combined with material (give eta and k, or material)")
        slot.eta, slot.k = CONDUCTOR_IOR[material]


def _dielectric_eta(ctx: _Ctx, d: dict, default_int: str, must_differ: bool = False) -> float:
    int_ior = _ior(ctx, d, "int_ior", default_int)
    ext_ior = _ior(ctx, d, "ext_ior", "air")
    if must_differ and int_ior == ext_ior:
        raise ctx.error("int_ior", f"must differ from ext_ior (both {int_ior:g})")
    return int_ior / ext_ior


def _principled_flag(d: dict, key: str) -> bool:
    """Mitsuba's ``get_flag``: the parameter is given and is not the float 0 (a texture always counts)."""
    return key in d and not (_is_real(d[key]) and float(d[key]) == 0.0)


def _transmissive(d: dict) -> bool:
    """The BSDF dict has a transmission (or null) lobe: Mitsuba's twosided rejects it."""
    return d.get("type") in _TRANSMISSIVE or (d.get("type") == "principled" and _principled_flag(d, "spec_trans"))


def _principled_scalar(ctx: _Ctx, d: dict, key: str, default: float) -> float | TextureSpec:
    """A principled float parameter: a float, a single-value rgb / spectrum, or a bitmap / checkerboard
    looked up as Mitsuba's ``eval_1``. Weights must lie in [0, 1] (outside, the lobe weights turn
    negative or the anisotropic aspect ratio imaginary); ``roughness`` only needs to be >= 0."""
    hi = math.inf if key == "roughness" else 1.0
    what = "a float >= 0" if hi == math.inf else "a float in [0, 1]"
    v = d.get(key, default)
    if isinstance(v, dict):
        t = v.get("type")
        if t in ("bitmap", "checkerboard"):
            spec = _scalar_texture(ctx.child(key), v)
            if spec.data.min() < 0.0 or spec.data.max() > hi:
                raise ctx.expected(key, "texture values " + ("in [0, 1]" if hi == 1.0 else ">= 0"),
                                   f"values in [{spec.data.min():g}, {spec.data.max():g}]")
            return spec
        if t == "mesh_attribute":
            raise ctx.error(key, "float parameters do not take a mesh_attribute texture (only base_color does)")
        vals = np.atleast_1d(np.asarray(v.get("value"), dtype=object)) if t in ("rgb", "spectrum") else None
        if vals is None or vals.size != 1:
            raise ctx.expected(key, f"{what}, a bitmap or a checkerboard", v)
        v = vals[0]
    if not _is_real(v) or not 0.0 <= float(v) <= hi:
        raise ctx.expected(key, f"{what}, a bitmap or a checkerboard", v)
    return float(v)


def _parse_principled(ctx: _Ctx, d: dict) -> Slot:
    """Mitsuba's ``principled`` (see :mod:`.principled`): ``base_color`` in ``diffuse``, the rest in
    ``principled``. ``eta`` and ``specular`` are exclusive; transmission moves the implausible eta 1
    (specular 0) to 1.001 (1e-3), as Mitsuba's constructor."""
    slot = Slot(MaterialKind.PRINCIPLED, diffuse=_spectrum(ctx, d, "base_color", 0.5, nonneg=True))
    vals = {key: _principled_scalar(ctx, d, key, _PRINCIPLED_DEFAULTS.get(key, 0.0)) for key in _PRINCIPLED_TEXTURABLE}
    has_trans = _principled_flag(d, "spec_trans")
    if "eta" in d and "specular" in d:
        raise ctx.error("eta", "specify either eta or specular, not both (they define the same IOR)")
    if "eta" in d:
        eta = _float(ctx, d, "eta", 1.5, lo=0.0, lo_open=True)
        eta = 1.001 if (has_trans and eta == 1.0) else eta
    else:
        specular = _float(ctx, d, "specular", 0.5, lo=0.0)
        if specular >= 12.5:
            raise ctx.expected("specular", "a float in [0, 12.5) (eta = 2 / (1 - sqrt(0.08 specular)) - 1)", specular)
        specular = 1e-3 if (has_trans and specular == 0.0) else specular
        eta = 2.0 / (1.0 - math.sqrt(0.08 * specular)) - 1.0
    vals["eta"] = eta
    for key, col in _PRINCIPLED_RATES.items():
        vals[col] = _float(ctx, d, key, 1.0, lo=0.0)
    slot.principled = tuple(vals[name] for name in _PRINCIPLED_PARAMS)
    return slot


def _parse_flat(ctx: _Ctx, d: dict) -> Slot:
    t = d["type"]
    for key in d:
        if key not in _KEYS[t] and key not in _COMMON:
            raise ctx.error(key, f"unknown parameter of a '{t}' BSDF")
    if t == "diffuse":
        return Slot(MaterialKind.DIFFUSE, diffuse=_spectrum(ctx, d, "reflectance", 0.5))
    if t in ("roughconductor", "conductor"):
        slot = Slot(MaterialKind.ROUGH_CONDUCTOR if t == "roughconductor" else MaterialKind.CONDUCTOR)
        if t == "roughconductor":
            _microfacet(ctx, d, slot)
        _conductor_ior(ctx, d, slot)
        slot.specular = _spectrum(ctx, d, "specular_reflectance", 1.0)
        return slot
    if t in ("roughplastic", "plastic"):
        rough = t == "roughplastic"
        slot = Slot(MaterialKind.ROUGH_PLASTIC if rough else MaterialKind.PLASTIC)
        slot.ior = _dielectric_eta(ctx, d, "polypropylene", must_differ=rough)
        slot.diffuse = _spectrum(ctx, d, "diffuse_reflectance", 0.5)
        slot.specular = _spectrum(ctx, d, "specular_reflectance", 1.0)
        slot.nonlinear = _bool(ctx, d, "nonlinear", False)
        slot.spec_weight = _spec_weight(ctx, slot.diffuse, slot.specular)
        if rough:
            _microfacet(ctx, d, slot)
            if slot.alpha_u != slot.alpha_v:
                raise ctx.error("alpha_u", "roughplastic does not support anisotropic roughness")
            slot.table_key = (slot.ggx, max(slot.alpha_u, 1e-4), slot.ior)
        else:
            # Hemispherical Fresnel averages of the smooth coating (inside and outside)
            slot.r_int = fresnel_diffuse_reflectance(1.0 / slot.ior)
            slot.t_avg = 1.0 - fresnel_diffuse_reflectance(slot.ior)
        return slot
    if t == "null":
        return Slot(MaterialKind.NULL)
    if t == "principled":
        return _parse_principled(ctx, d)
    if t == "pplastic":
        slot = Slot(MaterialKind.P_PLASTIC)
        if "eta" in d:
            if "int_ior" in d or "ext_ior" in d:
                raise ctx.error("eta", "specify either eta or int_ior / ext_ior, not both")
            slot.ior = _float(ctx, d, "eta", 1.0, lo=0.0, lo_open=True)
        else:
            slot.ior = _dielectric_eta(ctx, d, "polypropylene", must_differ=True)
        slot.diffuse = _spectrum(ctx, d, "diffuse_reflectance", 0.5)
        slot.specular = _spectrum(ctx, d, "specular_reflectance", 1.0)
        slot.spec_weight = _spec_weight(ctx, slot.diffuse, slot.specular)
        _microfacet(ctx, d, slot)
        return slot
    kind = {"dielectric": MaterialKind.DIELECTRIC, "roughdielectric": MaterialKind.ROUGH_DIELECTRIC,
            "thindielectric": MaterialKind.THIN_DIELECTRIC}[t]
    slot = Slot(kind)
    slot.ior = _dielectric_eta(ctx, d, "bk7", must_differ=kind == MaterialKind.ROUGH_DIELECTRIC)
    slot.specular = _spectrum(ctx, d, "specular_reflectance", 1.0)
    slot.transmittance = _spectrum(ctx, d, "specular_transmittance", 1.0)
    if kind == MaterialKind.ROUGH_DIELECTRIC:
        _microfacet(ctx, d, slot)
    return slot


def _check_type(ctx: _Ctx, d: Any, key: str = "type") -> str:
    if not isinstance(d, dict):
        raise ctx.expected("bsdf", "a dict", d)
    t = d.get("type")
    if t == "principledthin":
        raise ctx.error(key, "Mitsuba's 'principledthin' is not supported (the 'principled' BSDF is)")
    if t not in _TYPES:
        raise ctx.expected(key, "a BSDF type (" + ", ".join(_TYPES) + ")", t)
    return t


def _children(ctx: _Ctx, d: dict, t: str, params: tuple = ()) -> list:
    """The nested BSDF dicts ``[(key, dict)]`` of wrapper ``d`` (type ``t``).

    Children are told apart by their role, as Mitsuba's plugins do: the wrapper's own parameters are
    looked up by name (``params``: mask's ``opacity``, blendbsdf's ``weight``), whatever their value
    (a float, an rgb, a bitmap, a checkerboard); every other nested object is a BSDF (checked by
    :func:`_check_type`). Any other plain key is an unknown parameter.
    """
    children = [(k, v) for k, v in d.items()
                if k not in params and k not in _COMMON and isinstance(v, dict) and "type" in v]
    for key, v in children:
        _check_type(ctx.child(key), v)
    nested = dict(children)
    for key in d:
        if key not in _COMMON and key not in params and key not in nested:
            raise ctx.error(key, f"unknown parameter of a '{t}' BSDF")
    return children


def _front_of_twosided(ctx: _Ctx, d: dict) -> dict:
    """A ``twosided`` with every nested ``twosided`` child replaced by that child's front BSDF.

    Mitsuba's twosided mirrors ``wi`` (and ``wo``) into the upper hemisphere before it calls a child
    whose side it has chosen, so a nested twosided only ever sees ``cos(theta_i) > 0``: it always
    answers with its first (front) BSDF, unflipped. Hence ``twosided(twosided(a[, b]))`` is
    ``twosided(a)`` and ``twosided(twosided(a, b), c)`` is ``twosided(a, c)`` (recursively).
    """
    out = {}
    for key, v in d.items():
        cctx = ctx.child(key)
        while isinstance(v, dict) and v.get("type") == "twosided" and key not in _COMMON:
            inner = _children(cctx, v, "twosided")
            if not 1 <= len(inner) <= 2:
                raise cctx.error("bsdf", f"twosided needs one or two nested BSDFs, got {len(inner)}")
            k2, v = inner[0]
            cctx = cctx.child(k2)
        out[key] = v
    return out


def _unit_scalar(ctx: _Ctx, d: dict, key: str, default: float | None) -> Any:
    """``opacity`` (mask) / ``weight`` (blendbsdf): Mitsuba reads them with ``Texture::eval_1``, clipped
    to [0, 1] at lookup. So a float is itself; an ``rgb`` (Mitsuba's ``srgb`` texture, whose ``eval_1`` is
    its ``mean()``) the mean of its three channels, not its luminance; a bitmap its luminance (stored
    as a grey texture); a checkerboard the channel mean of its colours (:func:`_scalar_texture`).
    Constants must lie in [0, 1] (Mitsuba rejects rgb reflectances outside it)."""
    what = "a float in [0, 1], an rgb, a bitmap, a checkerboard or a one-channel mesh_attribute"
    if key not in d and default is None:
        raise ctx.error(key, f"missing (expected {what})")
    v = d.get(key, default)
    if isinstance(v, dict) and v.get("type") in ("bitmap", "checkerboard"):
        return _scalar_texture(ctx.child(key), v)
    if isinstance(v, dict) and v.get("type") == "mesh_attribute":
        # Mitsuba's eval_1 of a one-channel attribute (the loader rejects three-channel ones, as
        # Mitsuba's eval_attribute_1 does); the lookup takes channel 0, clipped to [0, 1]
        return _mesh_attribute(ctx.child(key), v)
    if isinstance(v, dict) and v.get("type") in ("rgb", "spectrum") and "value" in v:
        vals = np.atleast_1d(np.asarray(v["value"], dtype=object)).ravel()
        if vals.size in (1, 3) and all(_is_real(x) for x in vals):
            v = float(np.mean(np.asarray(vals, dtype=np.float64)))
    if not _is_real(v) or not 0.0 <= float(v) <= 1.0:
        raise ctx.expected(key, what, v)
    return float(v)


def _parse_sided(ctx: _Ctx, d: dict) -> tuple[Slot, Slot | None]:
    """A flat BSDF or a ``twosided`` one as ``(front, back)`` slots (``back`` None unless two BSDFs)."""
    t = _check_type(ctx, d)
    if t in ("mask", "blendbsdf"):
        raise ctx.error("type", f"a '{t}' BSDF can only be the outermost BSDF (or a mask's child)")
    if t in _PERTURBATIONS:
        raise ctx.error("type", f"a '{t}' BSDF must be the outermost BSDF or the only child of a twosided")
    if t != "twosided":
        return _parse_flat(ctx, d), None
    children = _children(ctx, _front_of_twosided(ctx, d), t)
    if not 1 <= len(children) <= 2:
        raise ctx.error("bsdf", f"twosided needs one or two nested BSDFs, got {len(children)}")
    slots = []
    for key, child in children:
        cctx = ctx.child(key)
        t = _check_type(cctx, child)
        if t in _WRAPPERS:
            raise cctx.error("type", f"a '{t}' BSDF cannot be nested in a twosided")
        if t in _PERTURBATIONS:
            raise cctx.error("type", f"a '{t}' BSDF must be the outermost BSDF or the only child of a twosided")
        if _transmissive(child):
            raise cctx.error("type", "only materials without transmission can be nested in twosided")
        slot = _parse_flat(cctx, child)
        slot.twosided = True
        slots.append(slot)
    return slots[0], (slots[1] if len(slots) == 2 else None)


def _twosided_blend(ctx: _Ctx, d: dict) -> dict:
    """``twosided(blendbsdf(a, b))`` -> ``blendbsdf(twosided(a), twosided(b))`` (the same BSDF: both
    children are evaluated in the flipped frame); the blend's ``weight`` stays where it is, and a
    twosided child of the blend collapses to its front BSDF (:func:`_front_of_twosided`)."""
    d = _front_of_twosided(ctx, d)
    lone = _lone_child(d)
    if lone is None or lone[1].get("type") != "blendbsdf":
        return d
    key, blend = lone
    bctx = ctx.child(key)
    out = dict(blend)
    for k, v in _children(bctx, blend, "blendbsdf", ("weight",)):
        out[k] = _front_of_twosided(bctx, {"type": "twosided", key: v})
    return out


def _perturbation(ctx: _Ctx, d: dict, t: str, pre_flip: bool) -> tuple[PerturbSpec, _Ctx, dict]:
    """A ``normalmap`` / ``bumpmap`` dict -> ``(spec, context of the nested BSDF, nested BSDF dict)``."""
    tex_keys = [k for k, v in d.items() if isinstance(v, dict) and v.get("type") in
                ("bitmap", "checkerboard", "mesh_attribute", "rgb", "spectrum")]
    children = _children(ctx, d, t, ("scale", "flip_invalid_normals", "use_shadowing_function", *tex_keys))
    children = [(k, v) for k, v in children if k not in tex_keys]
    if len(children) != 1:
        raise ctx.error("bsdf", f"{t} needs exactly one nested BSDF, got {len(children)}")
    if t == "normalmap":
        if "normalmap" not in d:
            raise ctx.error("normalmap", "missing (expected a bitmap of tangent-space normals)")
        if tex_keys != ["normalmap"]:
            other = [k for k in tex_keys if k != "normalmap"]
            raise ctx.error(other[0] if other else "normalmap", "a normalmap takes one texture, named 'normalmap'")
        key = "normalmap"
    else:
        if len(tex_keys) != 1:
            raise ctx.error("texture", f"bumpmap needs exactly one nested height texture, got {len(tex_keys)}")
        key = tex_keys[0]
    tex = d[key]
    if tex.get("type") != "bitmap":
        raise ctx.expected(key, f"a bitmap texture ({t} needs a texture with a gradient / RGB texels)",
                           tex.get("type"))
    spec = _bitmap(ctx.child(key), tex)
    if t == "normalmap":
        raw = np.asarray(tex["data"].detach().cpu().numpy() if hasattr(tex["data"], "detach") else tex["data"])
        channels = tex.get("channels", 1 if raw.ndim == 2 or raw.shape[-1] == 1 else 3)
        if channels != 3:
            where = f" '{tex['filename']}'" if "filename" in tex else ""
            raise ctx.error(key, f"the normal map{where} must have 3 channels (RGB = XYZ), got {channels}")
    else:   # the height is the luminance (Mitsuba's eval_1_grad of an RGB bitmap)
        lum = spec.data @ np.asarray([0.212671, 0.715160, 0.072169])
        spec.data = np.repeat(lum[..., None], 3, axis=-1)
    out = PerturbSpec(t, spec, scale=_float(ctx, d, "scale", 1.0) if t == "bumpmap" else 1.0,
                      flip_invalid=_bool(ctx, d, "flip_invalid_normals", True),
                      shadowing=_bool(ctx, d, "use_shadowing_function", True), pre_flip=pre_flip)
    if t == "normalmap" and "scale" in d:
        raise ctx.error("scale", "unknown parameter of a 'normalmap' BSDF")
    key, child = children[0]
    return out, ctx.child(key), child


def _lone_child(d: dict) -> tuple[str, Any] | None:
    """The single nested BSDF ``(key, dict)`` of a wrapper, or None if it has none or several."""
    children = [(k, v) for k, v in d.items() if k not in _COMMON and isinstance(v, dict) and "type" in v]
    return children[0] if len(children) == 1 else None


def parse_material(index: int, name: str | None, d: Any) -> tuple[Slot, Slot | None, tuple | None, PerturbSpec | None]:
    """Validate material ``index`` and resolve it to ``(front, back, blend, perturb)``.

    ``back`` is None unless ``twosided`` wraps two different BSDFs. A ``twosided`` slot has
    ``twosided=True`` (its frame is flipped when ``wo`` is below the surface). ``blend`` is None
    or the ``(front, back)`` slots of a ``blendbsdf``'s second BSDF, whose weight is the first's
    ``blend_w``. A ``mask`` sets ``opacity`` on the (first) front and back slots. ``perturb`` is
    the material's ``normalmap`` / ``bumpmap`` (:class:`PerturbSpec`) or None.
    """
    ctx = _Ctx(index, name)
    t = _check_type(ctx, d)
    perturb = None
    if t in _PERTURBATIONS:
        perturb, ctx, d = _perturbation(ctx, d, t, pre_flip=False)
        t = _check_type(ctx, d)
        if t in _PERTURBATIONS:
            raise ctx.error("type", f"a '{t}' BSDF cannot be nested in another normalmap / bumpmap")
    if t == "twosided":
        d = _front_of_twosided(ctx, d)
    if t == "twosided" and (lone := _lone_child(d)) is not None and lone[1].get("type") in _PERTURBATIONS:
        # twosided(perturbation(X)): mirror the back side first, then perturb; X itself is one-sided
        _children(ctx, d, t)
        key, inner = lone
        perturb, ctx, d = _perturbation(ctx.child(key), inner, inner["type"], pre_flip=True)
        t = _check_type(ctx, d)
        if t in _WRAPPERS + _PERTURBATIONS:
            raise ctx.error("type", f"a '{t}' BSDF cannot be nested in twosided({inner['type']}(...))")
        if _transmissive(d):
            raise ctx.error("type", "only materials without transmission can be nested in twosided")
        return _parse_flat(ctx, d), None, None, perturb
    if t == "twosided":
        d = _twosided_blend(ctx, d)
        t = d["type"]
    opacity: Any = 1.0
    if t == "mask":
        children = _children(ctx, d, t, ("opacity",))
        if len(children) != 1:
            raise ctx.error("bsdf", f"mask needs exactly one nested BSDF, got {len(children)}")
        opacity = _unit_scalar(ctx, d, "opacity", 0.5)
        key, d = children[0]
        ctx = ctx.child(key)
        t = _check_type(ctx, d)
        if t == "mask":
            raise ctx.error("type", "a mask cannot be nested in another mask")
        if t in _PERTURBATIONS:
            raise ctx.error("type", f"a '{t}' BSDF must be the outermost BSDF or the only child of a twosided")
        if t == "twosided":
            d = _twosided_blend(ctx, d)
            t = d["type"]
    blend = None
    if t == "blendbsdf":
        children = _children(ctx, d, t, ("weight",))
        if len(children) != 2:
            raise ctx.error("bsdf", f"blendbsdf needs exactly two nested BSDFs, got {len(children)}")
        weight = _unit_scalar(ctx, d, "weight", None)
        (k0, c0), (k1, c1) = children
        first = _parse_sided(ctx.child(k0), c0)
        blend = _parse_sided(ctx.child(k1), c1)
        for slot in first:
            if slot is not None:
                slot.blend_w = weight
    else:
        first = _parse_sided(ctx, d)
    for slot in first:
        if slot is not None:
            slot.opacity = opacity
    return first[0], first[1], blend, perturb
