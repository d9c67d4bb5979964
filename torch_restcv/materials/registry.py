"""The BSDF registry: every BSDF kind declares its facts once, in its own module (:class:`~.record.BSDFSpec`).

A BSDF module (``diffuse.py``, ``conductor.py``, ...) ends with ``BSDFS = (BSDFSpec(...), ...)``, one
spec per :class:`MaterialKind` it implements (Mitsuba 3's plugin files declare their flags the same
way; pbrt-v4 keeps a BSDF's properties in its class). This module collects them, in the order of
:data:`BUILTIN`, and derives every table that used to be written out by hand:

====================================  =============================================================
derived                               from
====================================  =============================================================
:data:`MaterialKind` codes            registration order (``NONE`` = 0; built-ins 1, 2, ...)
``SurfaceBSDF`` dispatch              ``eval_pdf`` / ``sample`` / ``albedo``
``SurfaceBSDF.is_delta``              ``lobes`` (every lobe a delta)
``SurfaceBSDF.has_transmission``      ``lobes`` (a transmission / null lobe), ``transmission``
``SurfaceBSDF.albedo`` back side      ``albedo_below``
``SurfaceBSDF.roughness``             ``roughness``
``MaterialTable.has_delta / glossy``  ``lobes``
the parser (``parse._parse_flat``)    ``types``, ``params``, ``textures``, ``parse``
twosided's transmissive check         ``lobes``, ``transmits``
``scene.loader.BSDF_TYPES``           ``types`` + the wrappers + :data:`MITSUBA_UNSUPPORTED`
``scene.features.GLOSSY_TYPES`` /     ``lobes`` (+ ``mask`` for the delta set)
``DELTA_TYPES``
the DI proxy weights                  ``proxy`` (``integrators.di.shading.proxy_weights``)
====================================  =============================================================

Adding a BSDF: a module with its kernels and ``BSDFS``, and its name in :data:`BUILTIN` (or
:func:`register` for one defined elsewhere, e.g. in a test). See docs/adding-a-bsdf.md.

The wrappers stay special (``parse.parse_material`` and :mod:`.composite` / :mod:`.perturb`): ``twosided``
(a per-lane flag and a back slot), ``mask`` and ``blendbsdf`` (per-lane weights around any kind) and
``normalmap`` / ``bumpmap`` (a frame change around the whole material) act on other BSDFs instead of
being kinds; only their type names are listed here (:data:`WRAPPERS`, :data:`PERTURBATIONS`).
"""
from __future__ import annotations

import enum
import importlib
from dataclasses import dataclass
from typing import Optional

from .parse import PERTURBATIONS, WRAPPERS
from .record import BSDFSpec

__all__ = ["BSDFSpec", "MaterialKind", "BUILTIN", "WRAPPERS", "PERTURBATIONS", "MITSUBA_UNSUPPORTED",
           "MITSUBA_TYPES", "GLOSSY_TYPES", "DELTA_TYPES", "PROXY_TERMS", "register", "unregister", "specs",
           "spec_of_type", "spec_of_kind", "supported_types", "tables"]

#: The built-in BSDF modules of this package, in kind-code order: each defines ``BSDFS``.
BUILTIN = ("diffuse", "conductor", "plastic", "dielectric", "roughdielectric", "thindielectric", "null",
           "pplastic", "principled")
#: Mitsuba 3 BSDF plugins we know but do not support (the loader names them in its error).
MITSUBA_UNSUPPORTED = ("roughdiffuse", "principledthin", "hair", "measured", "polarizer", "retarder", "circular",
                       "measured_polarized")
#: The DI proxy terms a ``proxy`` may name (their formulas: ``integrators.di.shading.proxy_weights``):
#: ``albedo`` lum(rho); ``coat`` the coating's Fresnel reflectance lum(specular) F(cos_o);
#: ``albedo-coat`` max(lum(rho) - coat, 0).
PROXY_TERMS = ("albedo", "coat", "albedo-coat")


@dataclass(frozen=True)
class Tables:
    """The registry's derived lookups (rebuilt by :func:`register` / :func:`unregister`). Codes are ints."""

    by_code: dict            # code -> BSDFSpec (the dispatch table)
    by_type: dict            # Mitsuba type -> BSDFSpec
    delta_only: tuple        # codes of delta-only kinds
    has_delta: frozenset     # codes of kinds with a delta lobe
    glossy: frozenset        # codes of kinds with a glossy lobe
    transmissive: tuple      # codes whose every lane transmits
    transmission_hooks: tuple   # (code, fn) of kinds where only some lanes transmit
    albedo_below: tuple      # codes whose albedo answers below the surface
    roughness_const: tuple   # (value, codes) per constant roughness value other than 0
    roughness_alpha: tuple   # codes with roughness sqrt(alpha_u alpha_v)
    roughness_hooks: tuple   # (code, fn)
    diffuse_only: frozenset  # codes of purely diffuse kinds
    proxy: dict              # "diffuse" / "specular" -> ((term, codes), ...)


_SPECS: list[BSDFSpec] = []
#: Every Mitsuba BSDF type name the loader knows (supported, wrappers, known-unsupported); kept
#: up to date in place by :func:`register`, so ``scene.loader.BSDF_TYPES`` (this set) sees new ones.
MITSUBA_TYPES: set = set(WRAPPERS) | set(PERTURBATIONS) | set(MITSUBA_UNSUPPORTED)
#: Mitsuba types with a glossy (microfacet) lobe; in place, as :data:`MITSUBA_TYPES`.
GLOSSY_TYPES: set = set()
#: Mitsuba types with a delta lobe, and ``mask`` (its pass-through is one); in place.
DELTA_TYPES: set = {"mask"}
_TABLES: Optional[Tables] = None


def _derive() -> Tables:
    def codes(pred):
        return tuple(s.code for s in _SPECS if pred(s))

    const: dict = {}
    for s in _SPECS:
        if not isinstance(s.roughness, str) and not callable(s.roughness) and float(s.roughness) != 0.0:
            const.setdefault(float(s.roughness), []).append(s.code)
    proxy = {}
    for slot, role in enumerate(("diffuse", "specular")):
        groups: dict = {}
        for s in _SPECS:
            if s.proxy[slot] is not None:
                groups.setdefault(s.proxy[slot], []).append(s.code)
        proxy[role] = tuple((term, tuple(c)) for term, c in groups.items())
    return Tables(
        by_code={s.code: s for s in _SPECS},
        by_type={t: s for s in _SPECS for t in s.types},
        delta_only=codes(lambda s: s.delta_only),
        has_delta=frozenset(codes(lambda s: s.has_delta)),
        glossy=frozenset(codes(lambda s: s.glossy)),
        transmissive=codes(lambda s: s.transmissive and s.transmission is None),
        transmission_hooks=tuple((s.code, s.transmission) for s in _SPECS if s.transmission is not None),
        albedo_below=codes(lambda s: s.albedo_below),
        roughness_const=tuple((v, tuple(c)) for v, c in const.items()),
        roughness_alpha=codes(lambda s: s.roughness == "alpha"),
        roughness_hooks=tuple((s.code, s.roughness) for s in _SPECS if callable(s.roughness)),
        diffuse_only=frozenset(codes(lambda s: s.diffuse_only)),
        proxy=proxy)


def _check(spec: BSDFSpec) -> None:
    taken = {t for s in _SPECS for t in s.types} | set(WRAPPERS) | set(PERTURBATIONS)
    clash = [t for t in spec.types if t in taken]
    if clash or not spec.types:
        raise ValueError(f"BSDFSpec {spec.name}: type name(s) {clash or '(none)'} already taken / missing")
    if any(s.name == spec.name for s in _SPECS) or spec.name == "NONE":
        raise ValueError(f"BSDFSpec {spec.name}: the kind name is taken")
    if not set(spec.textures) <= set(spec.params):
        raise ValueError(f"BSDFSpec {spec.name}: textures {sorted(set(spec.textures) - set(spec.params))} "
                         "are not parameters")
    bad = [p for p in spec.proxy if p is not None and p not in PROXY_TERMS]
    if bad or len(spec.proxy) != 2:
        raise ValueError(f"BSDFSpec {spec.name}: proxy must be two of {PROXY_TERMS} or None, got {spec.proxy}")
    if isinstance(spec.roughness, str) and spec.roughness != "alpha":
        raise ValueError(f"BSDFSpec {spec.name}: roughness must be a float, 'alpha' or a function")


def register(spec: BSDFSpec) -> BSDFSpec:
    """Add a BSDF kind; its code is the next free one. Returns ``spec`` (with ``code`` set).

    Built-in kinds are registered on import (:data:`BUILTIN`); a kind registered later has a code but
    no :class:`MaterialKind` member (that enum names the built-ins). Scenes and material tables
    built afterwards accept its types.
    """
    global _TABLES
    _check(spec)
    spec.code = max((s.code for s in _SPECS), default=0) + 1
    _SPECS.append(spec)
    MITSUBA_TYPES.update(spec.types)
    if spec.glossy:
        GLOSSY_TYPES.update(spec.types)
    if spec.has_delta:
        DELTA_TYPES.update(spec.types)
    _TABLES = _derive()
    return spec


def unregister(spec: BSDFSpec) -> None:
    """Remove a kind added by :func:`register` (tests); built-in kinds cannot be removed."""
    global _TABLES
    if spec.name in MaterialKind.__members__:
        raise ValueError(f"unregister: {spec.name} is a built-in kind")
    _SPECS.remove(spec)
    for t in spec.types:
        if t not in MITSUBA_UNSUPPORTED:
            MITSUBA_TYPES.discard(t)
        GLOSSY_TYPES.discard(t)
        DELTA_TYPES.discard(t)
    _TABLES = _derive()


def tables() -> Tables:
    """The derived lookups of the kinds registered now."""
    return _TABLES


def specs() -> tuple:
    """Every registered :class:`BSDFSpec`, in code order."""
    return tuple(_SPECS)


def spec_of_type(t: str) -> Optional[BSDFSpec]:
    """The spec of Mitsuba type ``t`` (None for wrappers and unknown types)."""
    return _TABLES.by_type.get(t)


def spec_of_kind(code: int) -> Optional[BSDFSpec]:
    return _TABLES.by_code.get(int(code))


def supported_types() -> tuple:
    """Every BSDF type the parser accepts: the kinds' types, then the wrappers and perturbations."""
    return tuple(t for s in _SPECS for t in s.types) + WRAPPERS + PERTURBATIONS


for _module in BUILTIN:
    for _spec in importlib.import_module(f".{_module}", __package__).BSDFS:
        register(_spec)

#: Per-lane BSDF model (after unwrapping ``twosided``), one member per built-in kind, named by its
#: spec; the values are the codes stored in ``SurfaceBSDF.kind``. ``NONE`` (0) is used for lanes whose
#: material id is out of range (e.g. ``-1`` for misses): they evaluate to zero and never produce a
#: valid sample. ``mask`` and ``blendbsdf`` are not kinds: they wrap kinds (``SurfaceBSDF.opacity`` /
#: ``SurfaceBSDF.blend``). Kinds registered later have codes but no member.
MaterialKind = enum.IntEnum("MaterialKind", [("NONE", 0)] + [(s.name, s.code) for s in _SPECS],
                            module=__name__)
MaterialKind.__doc__ = "Per-lane BSDF model: ``NONE`` and one member per built-in kind (see :mod:`.registry`)."
