"""ReSTIR PT (``method: restir_pt``): candidates, temporal and spatial path reuse with shift mappings."""
from .candidates import CandidateOutput, generate_candidates
from .integrator import PTState, ReSTIRPT
from .passes import ReusePass
from .reservoir import PathReservoir, p_hat
from .spatial import SpatialLinks, spatial_reuse, spatial_update
from .temporal import temporal_reuse
from .vbuffer import primary_albedo, primary_hits

__all__ = ["CandidateOutput", "generate_candidates", "PTState", "ReSTIRPT", "PathReservoir", "p_hat",
           "ReusePass", "spatial_reuse", "spatial_update", "SpatialLinks", "temporal_reuse", "primary_hits",
           "primary_albedo"]
