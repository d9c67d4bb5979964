"""torch_restcv: ReSTIR DI, ReSTIR PT and ReSTCV in PyTorch, with Embree ray queries.

Quick tour::

    import torch_restcv as trc
    scene = trc.load_scene("scene.xml")            # or trc.scenes.cornell_box()
    cfg = trc.RenderConfig(method="pt", width=256, height=256, spp=4)
    frame = trc.Renderer(scene, cfg).render_frame()
    frame.color, frame.aovs["albedo"], frame.stats
"""
from . import scene as scenes
from .config import METHODS, RenderConfig
from .errors import ConfigError, NumericalError, SceneError
from .render import Frame, Renderer, render_reference
from .batch import render_batch
from . import denoise  # trc.denoise.oidn(frame), the tiny CNN (pyoidn is imported on first use)
from .scene import Scene, load_scene

__version__ = "0.1.0"

__all__ = [
    "load_scene", "Scene", "scenes", "RenderConfig", "METHODS", "Renderer", "Frame", "render_reference",
    "SceneError", "ConfigError", "NumericalError", "render_batch", "denoise", "__version__",
]
