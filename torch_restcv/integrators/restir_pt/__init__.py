"""ReSTIR PT (``method: restir_pt``): candidates, temporal and spatial path reuse with shift mappings."""
from .candidates import CandidateOutput, generate_candidates
from .integrator import PTState, ReSTIRPT
from .reservoir import PathReservoir, p_hat
from .spatial import neighbor_offsets, spatial_reuse
from .temporal import temporal_reuse
from .vbuffer import primary_hits, reproject

__all__ = ["CandidateOutput", "generate_candidates", "PTState", "ReSTIRPT", "PathReservoir", "p_hat",
           "neighbor_offsets", "spatial_reuse", "temporal_reuse", "primary_hits", "reproject"]
