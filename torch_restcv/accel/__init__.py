"""Ray queries. Embree (through embreex) answers every one of them."""
from .embree import EmbreeIntersector, Hit, offset_ray_origin

__all__ = ["EmbreeIntersector", "Hit", "offset_ray_origin"]
