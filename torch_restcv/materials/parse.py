"""Validation of Mitsuba-style BSDF dicts into flat per-BSDF records (:class:`Slot`).

Every problem raises :class:`~torch_restcv.errors.SceneError` naming the material (index and
name) and the key path, what was expected and what arrived, e.g.::

    material 3 ('Glass'): int_ior: expected a float > 0 or a known IOR name, got -1

Accepted spectrum values: a float, a list of 3 floats, ``{"type": "rgb", "value": ...}``,
``{"type": "spectrum", "value": float}`` and, for the parameters a BSDF kind lists in its spec's
``textures`` (:mod:`.registry`) only, ``{"type": "bitmap", "data": (H, W, 3), ...}``,
``{"type": "checkerboard", "color0": ..., "color1": ..., "to_uv": ...}`` and ``mesh_attribute``.

Each kind's own parameters are read by its module's ``parse(ctx, d, slot)`` (declared in its
``BSDFS``) with the value parsers here: :func:`spectrum`, :func:`float_param`, :func:`bool_param`,
:func:`choice_param`, :func:`microfacet`, :func:`dielectric_eta`, :func:`dielectric`, :func:`spec_weight`,
:func:`scalar_texture`. This module keeps what is not a kind: the wrappers (``twosided``, ``mask``,
``blendbsdf``: :data:`WRAPPERS`) and the perturbations below.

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
from ._ior import DIELECTRIC_IOR
from ..texture import FILTERS, WRAP_MODES

__all__ = ["Slot", "TextureSpec", "AttributeSpec", "PerturbSpec", "parse_material", "parse_texture", "WRAPPERS",
           "PERTURBATIONS", "spectrum", "float_param", "bool_param", "choice_param", "microfacet", "dielectric_eta",
           "spec_weight", "scalar_texture", "is_real", "dielectric", "DIELECTRIC_PARAMS", "DIELECTRIC_TEXTURES",
           "MICROFACET_PARAMS", "ALPHAS"]

_COMMON = {"type", "id", "name"}
#: BSDFs that wrap others: ``twosided`` (one or two), ``mask`` (one, plus ``opacity``),
#: ``blendbsdf`` (two, plus ``weight``). They are not kinds (:mod:`.registry`): they act on kinds.
WRAPPERS = ("twosided", "mask", "blendbsdf")
#: Shading-normal perturbations (one nested BSDF; outermost, or the only child of a twosided).
PERTURBATIONS = ("normalmap", "bumpmap")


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

    kind: int                        # the kind's code (``MaterialKind``, :mod:`.registry`)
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

    def __init__(self, index: int, name: str | None, path: str = "", who: str | None = None,
                 textures: frozenset = frozenset()):
        self.index, self.name, self.path, self.who = index, name, path, who
        #: the parameters of the BSDF being parsed that take a texture (its spec's ``textures``)
        self.textures = textures

    def child(self, key: str) -> "_Ctx":
        return _Ctx(self.index, self.name, f"{self.path}{key}.", self.who, self.textures)

    def of_bsdf(self, textures: frozenset) -> "_Ctx":
        """The context for one BSDF kind's parameters, of which ``textures`` take a texture."""
        return _Ctx(self.index, self.name, self.path, self.who, frozenset(textures))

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


def is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


# ---- Value parsers ---------------------------------------------------------------------------
def float_param(ctx: _Ctx, d: dict, key: str, default: float, lo: float = -math.inf, lo_open: bool = False) -> float:
    v = d.get(key, default)
    bound = f" {'>' if lo_open else '>='} {lo:g}" if lo > -math.inf else ""
    if not is_real(v) or not math.isfinite(float(v)) or (float(v) <= lo if lo_open else float(v) < lo):
        raise ctx.expected(key, f"a finite float{bound}", v)
    return float(v)


def bool_param(ctx: _Ctx, d: dict, key: str, default: bool) -> bool:
    v = d.get(key, default)
    if not isinstance(v, (bool, np.bool_)):
        raise ctx.expected(key, "a bool", v)
    return bool(v)


def choice_param(ctx: _Ctx, d: dict, key: str, default: str, choices) -> str:
    v = d.get(key, default)
    if not isinstance(v, str) or v.lower() not in choices:
        raise ctx.expected(key, "one of " + ", ".join(repr(c) for c in choices), v)
    return v.lower()


def _ior(ctx: _Ctx, d: dict, key: str, default: str) -> float:
    v = d.get(key, default)
    if isinstance(v, str) and v.lower() in DIELECTRIC_IOR:
        return DIELECTRIC_IOR[v.lower()]
    if is_real(v) and math.isfinite(float(v)) and float(v) > 0:
        return float(v)
    raise ctx.expected(key, "a float > 0 or a known IOR name", v)


def spectrum(ctx: _Ctx, d: dict, key: str, default, nonneg: bool = False) -> Spectrum:
    v = d.get(key, default)
    if isinstance(v, dict):
        t = v.get("type")
        if t in ("bitmap", "checkerboard", "mesh_attribute"):
            if key not in ctx.textures:
                raise ctx.error(key, ("textures are only supported for " + ", ".join(sorted(ctx.textures)))
                                if ctx.textures else "no parameter here takes a texture")
            if t == "mesh_attribute":
                return _mesh_attribute(ctx.child(key), v)
            return _bitmap(ctx.child(key), v) if t == "bitmap" else _checkerboard(ctx.child(key), v)
        if t not in ("rgb", "spectrum") or "value" not in v:
            raise ctx.expected(key, "a float, 3 floats, {'type': 'rgb', 'value': ...}, a bitmap or a checkerboard", v)
        v = v["value"]
    arr = np.asarray(v, dtype=object).ravel() if not is_real(v) else np.asarray([v], dtype=object)
    if arr.size not in (1, 3) or not all(is_real(x) for x in arr):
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
    filt = choice_param(ctx, v, "filter_type", "bilinear", FILTERS)
    wrap = choice_param(ctx, v, "wrap_mode", "repeat", WRAP_MODES)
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
    return AttributeSpec(name, float_param(ctx, v, "scale", 1.0))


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
    c0 = np.asarray(spectrum(ctx, v, "color0", 0.4))
    c1 = np.asarray(spectrum(ctx, v, "color1", 0.2))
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


def scalar_texture(ctx: _Ctx, v: dict) -> TextureSpec:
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
    """``alpha`` / ``alpha_u`` / ``alpha_v``: a float >= 0, or a texture where Mitsuba takes one (the kind
    lists the key in its ``textures``; not roughplastic, whose roughness is a plain float there)."""
    v = d.get(key)
    if isinstance(v, dict) and v.get("type") in ("bitmap", "checkerboard"):
        if key not in ctx.textures:
            raise ctx.error(key, f"{d.get('type')} takes a float roughness, not a texture (as in Mitsuba)")
        spec = scalar_texture(ctx.child(key), v)
        if (spec.data < 0).any():
            raise ctx.expected(key, "texture values >= 0", f"a minimum of {spec.data.min():g}")
        return spec
    return float_param(ctx, d, key, 0.1, lo=0.0)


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


def spec_weight(ctx: _Ctx, diffuse: Spectrum, specular: Spectrum) -> float:
    for key, v in (("diffuse_reflectance", diffuse), ("specular_reflectance", specular)):
        if isinstance(v, AttributeSpec):   # Mitsuba: Texture::mean is not implemented for mesh_attribute
            raise ctx.error(key, "a mesh_attribute texture has no mean, which the plastics' sampling weight "
                                 "needs (Mitsuba rejects it too)")
    d, s = _mean(diffuse), _mean(specular)
    return s / (d + s) if d + s > 0 else 0.5


# ---- BSDF parsers ----------------------------------------------------------------------------
def microfacet(ctx: _Ctx, d: dict, slot: Slot) -> None:
    slot.ggx = choice_param(ctx, d, "distribution", "beckmann", ("beckmann", "ggx")) == "ggx"
    slot.visible = bool_param(ctx, d, "sample_visible", True)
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


#: The parameters of Mitsuba's dielectrics (``dielectric``, ``thindielectric``, ``roughdielectric``: the
#: last adds :data:`MICROFACET_PARAMS`) and those of them that take a texture.
DIELECTRIC_PARAMS = frozenset({"int_ior", "ext_ior", "specular_reflectance", "specular_transmittance"})
DIELECTRIC_TEXTURES = frozenset({"specular_reflectance", "specular_transmittance"})
#: The microfacet parameters read by :func:`microfacet`; ``alpha*`` take a texture where Mitsuba allows it.
MICROFACET_PARAMS = frozenset({"distribution", "alpha", "alpha_u", "alpha_v", "sample_visible"})
ALPHAS = frozenset({"alpha", "alpha_u", "alpha_v"})


def dielectric(ctx: _Ctx, d: dict, slot: Slot, must_differ: bool = False) -> None:
    """A dielectric's :data:`DIELECTRIC_PARAMS` -> ``slot.ior`` (``int_ior / ext_ior``, default bk7 / air),
    ``slot.specular``, ``slot.transmittance``."""
    slot.ior = dielectric_eta(ctx, d, "bk7", must_differ=must_differ)
    slot.specular = spectrum(ctx, d, "specular_reflectance", 1.0)
    slot.transmittance = spectrum(ctx, d, "specular_transmittance", 1.0)


def dielectric_eta(ctx: _Ctx, d: dict, default_int: str, must_differ: bool = False) -> float:
    int_ior = _ior(ctx, d, "int_ior", default_int)
    ext_ior = _ior(ctx, d, "ext_ior", "air")
    if must_differ and int_ior == ext_ior:
        raise ctx.error("int_ior", f"must differ from ext_ior (both {int_ior:g})")
    return int_ior / ext_ior


def _transmissive(d: dict) -> bool:
    """The BSDF dict has a transmission (or null) lobe: Mitsuba's twosided rejects it (a ``mask``'s
    pass-through is one; a kind says so by its lobes or its ``transmits`` test)."""
    from .registry import spec_of_type

    spec = spec_of_type(d.get("type"))
    return d.get("type") == "mask" or (spec is not None and spec.transmits_dict(d))


def _parse_flat(ctx: _Ctx, d: dict) -> Slot:
    """A BSDF kind's dict (no wrapper) -> its :class:`Slot`, by the kind's declaration (:mod:`.registry`):
    its ``params`` are the keys it accepts, its ``textures`` those that take a texture, its ``parse``
    fills the slot."""
    from .registry import spec_of_type

    t = d["type"]
    spec = spec_of_type(t)
    for key in d:
        if key not in spec.params and key not in _COMMON:
            raise ctx.error(key, f"unknown parameter of a '{t}' BSDF")
    slot = Slot(spec.code)
    spec.parse(ctx.of_bsdf(spec.textures), d, slot)
    return slot


def _check_type(ctx: _Ctx, d: Any, key: str = "type") -> str:
    if not isinstance(d, dict):
        raise ctx.expected("bsdf", "a dict", d)
    from .registry import supported_types

    t = d.get("type")
    if t == "principledthin":
        raise ctx.error(key, "Mitsuba's 'principledthin' is not supported (the 'principled' BSDF is)")
    types = supported_types()
    if t not in types:
        raise ctx.expected(key, "a BSDF type (" + ", ".join(types) + ")", t)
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
    as a grey texture); a checkerboard the channel mean of its colours (:func:`scalar_texture`).
    Constants must lie in [0, 1] (Mitsuba rejects rgb reflectances outside it)."""
    what = "a float in [0, 1], an rgb, a bitmap, a checkerboard or a one-channel mesh_attribute"
    if key not in d and default is None:
        raise ctx.error(key, f"missing (expected {what})")
    v = d.get(key, default)
    if isinstance(v, dict) and v.get("type") in ("bitmap", "checkerboard"):
        return scalar_texture(ctx.child(key), v)
    if isinstance(v, dict) and v.get("type") == "mesh_attribute":
        # Mitsuba's eval_1 of a one-channel attribute (the loader rejects three-channel ones, as
        # Mitsuba's eval_attribute_1 does); the lookup takes channel 0, clipped to [0, 1]
        return _mesh_attribute(ctx.child(key), v)
    if isinstance(v, dict) and v.get("type") in ("rgb", "spectrum") and "value" in v:
        vals = np.atleast_1d(np.asarray(v["value"], dtype=object)).ravel()
        if vals.size in (1, 3) and all(is_real(x) for x in vals):
            v = float(np.mean(np.asarray(vals, dtype=np.float64)))
    if not is_real(v) or not 0.0 <= float(v) <= 1.0:
        raise ctx.expected(key, what, v)
    return float(v)


def _parse_sided(ctx: _Ctx, d: dict) -> tuple[Slot, Slot | None]:
    """A flat BSDF or a ``twosided`` one as ``(front, back)`` slots (``back`` None unless two BSDFs)."""
    t = _check_type(ctx, d)
    if t in ("mask", "blendbsdf"):
        raise ctx.error("type", f"a '{t}' BSDF can only be the outermost BSDF (or a mask's child)")
    if t in PERTURBATIONS:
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
        if t in WRAPPERS:
            raise cctx.error("type", f"a '{t}' BSDF cannot be nested in a twosided")
        if t in PERTURBATIONS:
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
    out = PerturbSpec(t, spec, scale=float_param(ctx, d, "scale", 1.0) if t == "bumpmap" else 1.0,
                      flip_invalid=bool_param(ctx, d, "flip_invalid_normals", True),
                      shadowing=bool_param(ctx, d, "use_shadowing_function", True), pre_flip=pre_flip)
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
    if t in PERTURBATIONS:
        perturb, ctx, d = _perturbation(ctx, d, t, pre_flip=False)
        t = _check_type(ctx, d)
        if t in PERTURBATIONS:
            raise ctx.error("type", f"a '{t}' BSDF cannot be nested in another normalmap / bumpmap")
    if t == "twosided":
        d = _front_of_twosided(ctx, d)
    if t == "twosided" and (lone := _lone_child(d)) is not None and lone[1].get("type") in PERTURBATIONS:
        # twosided(perturbation(X)): mirror the back side first, then perturb; X itself is one-sided
        _children(ctx, d, t)
        key, inner = lone
        perturb, ctx, d = _perturbation(ctx.child(key), inner, inner["type"], pre_flip=True)
        t = _check_type(ctx, d)
        if t in WRAPPERS + PERTURBATIONS:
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
        if t in PERTURBATIONS:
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
