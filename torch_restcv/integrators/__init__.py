"""Integrators: the path tracer (reference and candidate generation) and the reuse methods.

Each method is an :class:`Integrator` registered under its ``RenderConfig.method`` name
(:data:`INTEGRATORS`); importing this package registers them all.
"""
from .base import INTEGRATORS, FrameInputs, FrameOutput, Integrator, check_camera, create_integrator, register_integrator
from .context import RenderContext
from .path import PathTracer
from ..tracing.surface import SceneGeometry, SurfaceInteraction
from . import pt, restir_di, restir_pt  # noqa: F401  (register pt, restir_di / restcv_di, restir_pt and the CV modes)

__all__ = ["PathTracer", "RenderContext", "SceneGeometry", "SurfaceInteraction", "Integrator", "FrameInputs",
           "FrameOutput", "INTEGRATORS", "register_integrator", "create_integrator",
           "check_camera"]
