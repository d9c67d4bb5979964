"""Building blocks of ReSTIR DI: light-sample shading (:mod:`.shading`) and screen-space reuse
plumbing (:mod:`.screen`). The integrator itself is :mod:`torch_restcv.integrators.restir_di`."""
from .screen import center_weight, disk_offsets, reproject, similar, spatial_neighbors
from .shading import DISurface, LightEval, evaluate, proxy_lobes, proxy_weights, visibility

__all__ = [
    "DISurface", "LightEval", "evaluate", "proxy_lobes", "proxy_weights", "visibility",
    "center_weight", "disk_offsets", "reproject", "similar", "spatial_neighbors",
]
