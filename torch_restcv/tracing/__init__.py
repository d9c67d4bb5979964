"""The tracing layer: surface interactions (:mod:`.surface`) and the bounce engine (:mod:`.bounce`:
NEE, MIS, BSDF sampling and the wavefront loop), below both the shift mappings (:mod:`torch_restcv.shift`)
and the integrators (:mod:`torch_restcv.integrators`), which import it; it imports neither, so no import
runs back up the layers (scene -> accel / sampling / materials -> tracing -> shift -> integrators)."""
from .surface import SceneGeometry, SurfaceInteraction

__all__ = ["SceneGeometry", "SurfaceInteraction"]
