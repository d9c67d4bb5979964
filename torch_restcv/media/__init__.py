"""Participating media for ``method: pt`` (Mitsuba 3's ``homogeneous`` / ``heterogeneous`` media,
``constvolume`` / ``gridvolume`` volumes, ``isotropic`` / ``hg`` phase functions; the path tracer is
:mod:`torch_restcv.integrators.volpath`). Scenes without media import nothing of this package."""
from .grid import VolumeGridData, read_vol, write_vol
from .medium import MediaContext, Medium, SceneMedia
from .phase import phase_pdf, sample_phase
from .tracking import free_flight, transmittance
from .volume import ConstVolume, GridVolume

__all__ = ["VolumeGridData", "read_vol", "write_vol", "MediaContext", "Medium", "SceneMedia", "phase_pdf",
           "sample_phase", "free_flight", "transmittance", "ConstVolume", "GridVolume"]
