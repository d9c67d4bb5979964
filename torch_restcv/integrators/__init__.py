"""Integrators: the path tracer (reference and candidate generation) and the reuse methods."""
from .path import PathTracer, RenderContext
from .surface import SceneGeometry, SurfaceInteraction

__all__ = ["PathTracer", "RenderContext", "SceneGeometry", "SurfaceInteraction"]
