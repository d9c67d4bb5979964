"""The integrator interface and the method registry.

Every ``RenderConfig.method`` names one registered :class:`Integrator`. The Renderer builds it with
:func:`create_integrator` and calls ``integrator.render(frame, state)`` once per frame: ``frame``
(:class:`FrameInputs`) holds the pixel-centre V-buffer, both cameras, last frame's scene context
and the RNG; ``state`` is what the integrator returned last frame (None on the first frame or after
``Renderer.reset``). Integrators keep nothing across frames themselves, so a sequence is a pure
function of (scene, config, seed).

Register next to the definition (as Mitsuba's ``register_integrator``), and give the method its row in
:data:`torch_restcv.methods.METHOD_TABLE`, which names this module: :func:`create_integrator` imports it
on first use::

    @register_integrator("restir_di", "restcv_di")
    class ReSTIRDI(Integrator):
        @classmethod
        def from_config(cls, method, ctx, cfg, max_depth): ...
"""
from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Optional

import torch

from ..accel import Hit
from ..errors import ConfigError
from ..methods import METHODS, method_info
from ..numerics import GuardStats
from ..sampling import Sampler
from .context import RenderContext

__all__ = ["FrameInputs", "FrameOutput", "Integrator", "register_integrator", "create_integrator", "check_camera",
           "INTEGRATORS"]


@dataclass
class FrameInputs:
    """What one frame hands an integrator. P = width x height pixels.

    Attributes:
        hit: closest hits of the pixel-centre camera rays (the V-buffer), P lanes.
        o, d: (P, 3) those rays' origins and unit directions.
        camera: this frame's camera.
        prev_camera: last frame's camera (None: first frame of the sequence, no temporal reuse).
        prev_ctx: last frame's scene context when animated shapes moved since then (its geometry
            and BVH), else None (the current context is also last frame's).
        sampler: this frame's counter-based sampler (seed, frame).
        guards: counters of the numerical guards.
        width, height: film size (with replicas: height = replicas x view_height rows).
        spp: samples per pixel (path tracing; the reuse methods run at 1).
        view_height: rows of one view (``RenderConfig.replicas`` bands of it are stacked; None:
            ``height``). Reuse stays inside a band (:mod:`.screen`).
        primary: the V-buffer of ``hit`` as :func:`~.vbuffer.primary_interaction` built it (``(PrimaryHits,
            SurfaceInteraction, idx)``), where a method of the frame already did (ReSTIR PT hands it to the
            ReSTIR DI of its direct light); None: built by whoever needs it.
    """

    hit: Hit
    o: torch.Tensor
    d: torch.Tensor
    camera: Any
    prev_camera: Any
    prev_ctx: Optional[RenderContext]
    sampler: Sampler
    guards: GuardStats
    width: int
    height: int
    spp: int = 1
    view_height: Optional[int] = None
    primary: Optional[tuple] = None


@dataclass
class FrameOutput:
    """``color`` (P, 3) linear radiance, the ``state`` for the next frame, ``stats`` (frame.stats
    entries, already prefixed, e.g. ``di.temporal_reused``) and ``diagnostics``: the reuse state as the
    passes left it, references only (the Renderer turns the ones asked for into ``config.REUSE_AOVS``):
    ``confidence`` / ``weight`` (P,) of the final reservoirs, ``valid`` (P,) bool primary hits,
    ``reused`` (P,) bool history accepted this frame (None: no temporal pass ran) and
    ``centre_weight`` (the CV merge's k of the frame, None without a control variate)."""

    color: torch.Tensor
    state: Any = None
    stats: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)


class Integrator(ABC):
    """A rendering method. Subclasses set :attr:`vbuffer_only` and implement :meth:`render`."""

    #: One reservoir per pixel on the pixel-centre V-buffer: the Renderer refuses spp > 1 and jitter.
    vbuffer_only: bool = True
    #: Timing stage of the whole :meth:`render` call (``frame.stats["time.<stage>"]``); None: the
    #: integrator times its own stages.
    stage: Optional[str] = None

    def path_reuse(self) -> Optional["Integrator"]:
        """The integrator resampling whole paths in this method (ReSTIR PT), or None."""
        return None

    def direct_reuse(self) -> Optional["Integrator"]:
        """The integrator resampling direct light in this method (ReSTIR DI: the method's own, or the
        one ReSTIR PT adds for path length 2), or None."""
        return None

    def path_state(self, state: Any) -> Any:
        """The path-reuse part of this method's ``state`` (None if it keeps none)."""
        return None

    def direct_state(self, state: Any) -> Any:
        """The direct-light-reuse part of this method's ``state`` (None if it keeps none)."""
        return None

    @classmethod
    @abstractmethod
    def from_config(cls, method: str, ctx: RenderContext, cfg, max_depth: int) -> "Integrator":
        """Build the integrator of ``method`` from a :class:`~torch_restcv.config.RenderConfig`."""

    @abstractmethod
    def render(self, frame: FrameInputs, state: Any) -> FrameOutput:
        """Render one frame from last frame's ``state`` (None: a fresh sequence)."""


#: method name -> integrator class (filled by :func:`register_integrator`).
INTEGRATORS: dict[str, type[Integrator]] = {}


def register_integrator(*methods: str):
    """Class decorator: ``cls`` renders each of ``methods`` (``cls.from_config`` gets the name)."""
    def deco(cls):
        for m in methods:
            if m in INTEGRATORS and INTEGRATORS[m] is not cls:
                raise ValueError(f"register_integrator: method {m!r} is already registered to {INTEGRATORS[m].__name__}")
            INTEGRATORS[m] = cls
        return cls
    return deco


def create_integrator(ctx: RenderContext, cfg, max_depth: int) -> Integrator:
    """The integrator of ``cfg.method``; a method that is not registered raises ConfigError."""
    cls = INTEGRATORS.get(cfg.method)
    if cls is None and cfg.method in METHODS:   # the table names the module that registers it
        importlib.import_module(method_info(cfg.method).module)
        cls = INTEGRATORS.get(cfg.method)
    if cls is None:
        raise ConfigError(f"method: {cfg.method!r} is not available in this version (available: {', '.join(METHODS)})")
    media = ctx.media
    if media is not None and not method_info(cfg.method).renders_media:
        names = ", ".join(f"'{m}'" for m in media.names)
        raise ConfigError(f"method: {cfg.method} does not render participating media, and the scene has "
                          f"{'a medium' if len(media.names) == 1 else 'media'} {names}; use method: pt")
    if cfg.method != "pt" and int(ctx.geometry.vertices.shape[0]) == 0:
        raise ConfigError(f"method: {cfg.method} reuses samples on surfaces, and the scene has no shapes "
                          "(Mitsuba renders it: only its environment, or black); use method: pt")
    integ = cls.from_config(cfg.method, ctx, cfg, max_depth)
    if integ.vbuffer_only and (cfg.spp != 1 or cfg.jitter):
        raise ConfigError(f"spp, jitter: {cfg.method} keeps one reservoir per pixel on the pixel-centre V-buffer, "
                          f"expected spp=1 and jitter=false, got spp={cfg.spp}, jitter={cfg.jitter}")
    return integ


def check_camera(integrator: Integrator, method: str, camera, source: str = "scene") -> None:
    """ConfigError where ``method``'s integrator cannot render ``camera``'s sensor type.

    A V-buffer method (:attr:`Integrator.vbuffer_only`) shades one ray per pixel, the pixel centre's;
    a ``thinlens`` sensor's pixel value is an integral over its aperture as well, which that ray
    (the lens centre's) does not sample, so the image would be a pinhole's (no depth of field).
    """
    if integrator.vbuffer_only and getattr(camera, "type", "perspective") == "thinlens":
        raise ConfigError(f"{source}: sensor type 'thinlens' is not supported by method {method!r}: it shades one "
                          f"pixel-centre ray per pixel and cannot integrate over the lens aperture (depth of "
                          f"field); render it with method 'pt', or use a 'perspective' sensor")
