"""torch_restcv: ReSTIR DI, ReSTIR PT and ReSTCV in PyTorch, with Embree ray queries.

Quick tour::

    import torch_restcv as trc
    scene = trc.load_scene("scene.xml")            # or trc.scenes.cornell_box()
    cfg = trc.RenderConfig(method="pt", width=256, height=256, spp=4)
    frame = trc.Renderer(scene, cfg).render_frame()
    frame.color, frame.aovs["albedo"], frame.stats

The public names are imported on first use (PEP 562 module ``__getattr__``): ``import torch_restcv``
and ``torch_restcv.cli`` do not import torch, so ``torch-restcv --help`` and config validation
errors answer in a fraction of a second; the first ``trc.Renderer`` (or ``trc.load_scene``, ...)
imports the renderer and torch.
"""
from __future__ import annotations

import importlib
import importlib.util

from .errors import ConfigError, NumericalError, SceneError

__version__ = "0.1.0"

# public name -> (submodule, attribute in it; None: the submodule itself)
_LAZY = {
    "load_scene": ("scene", "load_scene"),
    "Scene": ("scene", "Scene"),
    "scenes": ("scene", None),
    "RenderConfig": ("config", "RenderConfig"),
    "METHODS": ("config", "METHODS"),
    "Renderer": ("render", "Renderer"),
    "Frame": ("render", "Frame"),
    "render_reference": ("render", "render_reference"),
    "render_batch": ("batch", "render_batch"),
}

__all__ = [
    "load_scene", "Scene", "scenes", "RenderConfig", "METHODS", "Renderer", "Frame", "render_reference",
    "SceneError", "ConfigError", "NumericalError", "render_batch", "denoise", "diff", "__version__",
]


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
    elif not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        module, attr = name, None  # a subpackage: trc.denoise, trc.diff, trc.io, trc.metrics, ...
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    mod = importlib.import_module(f".{module}", __name__)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
