"""The rendering methods: one torch-free table that everything else reads.

Each row says what a ``RenderConfig.method`` is: what it reuses, whether it keeps state across frames,
its control-variate mode, which settings block of :class:`~torch_restcv.config.RenderConfig` tunes it,
and the module whose import registers its integrator (:func:`~torch_restcv.integrators.base.register_integrator`).
The config's ``method`` choices, the scene-feature pipeline (which stages a method needs), the bench, the
dataset writer and the integrator registry all read this table, so a new method is its integrator module
plus one row here (docs/architecture.md "Adding a reuse method").

Importing this module imports neither torch nor any integrator (the CLI's ``--help`` and config validation
stay cheap).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

__all__ = ["MethodInfo", "METHOD_TABLE", "METHODS", "method_info", "temporal_methods", "path_reuse_methods",
           "direct_reuse_methods"]


@dataclass(frozen=True)
class MethodInfo:
    """One rendering method.

    Attributes:
        name: the ``RenderConfig.method`` value.
        reuses: what it resamples and reuses across pixels and frames: ``none`` (independent samples),
            ``direct`` (light samples at the primary hit, ReSTIR DI) or ``paths`` (whole paths, ReSTIR PT).
        temporal: keeps state from frame to frame (reprojection, temporal reuse); False: frames are
            independent.
        cv_mode: its control variate (docs/algorithm.md 2): ``None`` (plain reuse), ``di`` (the DI variant of
            the supplement), or the path CV modes ``decoupled``, ``stcv``, ``restcv``, ``const_ratio``.
        settings: the RenderConfig field holding its settings (``di``, ``pt_reuse``; None: the top-level
            fields only).
        module: the module that defines and registers its integrator (imported on first use).
        summary: one line for help texts and tables.
        renders_media: renders scenes with participating media (the others refuse them with a ConfigError).
    """

    name: str
    reuses: Literal["none", "direct", "paths"]
    temporal: bool
    cv_mode: Optional[str]
    settings: Optional[str]
    module: str
    summary: str
    renders_media: bool = False


METHOD_TABLE: tuple[MethodInfo, ...] = (
    MethodInfo("pt", "none", False, None, None, "torch_restcv.integrators.pt",
               "unidirectional path tracing with NEE and MIS (the reference; volumetric with media)", renders_media=True),
    MethodInfo("restir_di", "direct", True, None, "di", "torch_restcv.integrators.restir_di",
               "ReSTIR DI: spatio-temporal resampling of light samples (direct light only)"),
    MethodInfo("restcv_di", "direct", True, "di", "di", "torch_restcv.integrators.restir_di",
               "ReSTIR DI with the DI control variate (direct light only)"),
    MethodInfo("restir_pt", "paths", True, None, "pt_reuse", "torch_restcv.integrators.restir_pt.integrator",
               "ReSTIR PT: GRIS over whole paths, hybrid shift, pairwise MIS"),
    MethodInfo("decoupled", "paths", True, "decoupled", "pt_reuse", "torch_restcv.integrators.restir_pt.integrator",
               "ReSTIR PT whose output is the MIS-weighted contributions of all reused samples"),
    MethodInfo("stcv", "paths", True, "stcv", "pt_reuse", "torch_restcv.integrators.restir_pt.integrator",
               "the spatio-temporal control variate alone: no resampling, each reservoir keeps its fresh sample"),
    MethodInfo("restcv", "paths", True, "restcv", "pt_reuse", "torch_restcv.integrators.restir_pt.integrator",
               "ReSTCV: spatio-temporal control variates with ReSTIR PT"),
    MethodInfo("const_ratio", "paths", True, "const_ratio", "pt_reuse", "torch_restcv.integrators.restir_pt.integrator",
               "ReSTCV with ratio r_ij = 1 in the first spatial round (the release's ConstRatio rule)"),
)

#: Every method name, in table order (the ``RenderConfig.method`` choices).
METHODS: tuple[str, ...] = tuple(m.name for m in METHOD_TABLE)

_BY_NAME = {m.name: m for m in METHOD_TABLE}


def method_info(name: str) -> MethodInfo:
    """The row of method ``name``; KeyError naming the known methods otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown method {name!r} (known: {', '.join(METHODS)})") from None


def temporal_methods() -> frozenset[str]:
    """Methods that keep state across frames (they need reprojection in animated scenes)."""
    return frozenset(m.name for m in METHOD_TABLE if m.temporal)


def path_reuse_methods() -> frozenset[str]:
    """Methods that resample whole paths (ReSTIR PT and its CV modes)."""
    return frozenset(m.name for m in METHOD_TABLE if m.reuses == "paths")


def direct_reuse_methods() -> frozenset[str]:
    """Methods that resample direct light only (ReSTIR DI and its CV variant; compared with pt at max_depth 2)."""
    return frozenset(m.name for m in METHOD_TABLE if m.reuses == "direct")
