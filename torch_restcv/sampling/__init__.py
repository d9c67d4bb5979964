"""Random numbers, warps and light sampling."""
from .rng import Dim, Sampler, hash_uniform
from .warps import (
    coordinate_system,
    square_to_uniform_triangle,
    to_local,
    to_world,
)
from .lights import EmitterSampler, LightSample, AliasTable

__all__ = [
    "Dim", "Sampler", "hash_uniform", "coordinate_system", "square_to_uniform_triangle", "to_local",
    "to_world", "EmitterSampler", "LightSample", "AliasTable",
]
