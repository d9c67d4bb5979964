"""ReSTIR PT (``method: restir_pt``): candidates, and the path domain of the shared reuse passes (``reuse``)."""
from .candidates import CandidateOutput, generate_candidates
from .integrator import PTState, ReSTIRPT
from ...reservoir import PathReservoir, path_target as p_hat
from .reuse import PathDomain, spatial_reuse
from ..passes import SpatialLinks, spatial_update
from .vbuffer import primary_albedo, primary_hits

__all__ = ["CandidateOutput", "generate_candidates", "PTState", "ReSTIRPT", "PathReservoir", "p_hat",
           "PathDomain", "spatial_reuse", "spatial_update", "SpatialLinks", "primary_hits",
           "primary_albedo"]
