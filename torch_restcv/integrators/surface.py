"""Surface interactions: from Embree hit records to shading-ready tensors.

``SceneGeometry`` holds the scene's per-triangle tensors on the render device (plus the unit winding
normals) and turns a :class:`~torch_restcv.accel.Hit` into a :class:`SurfaceInteraction`.
Positions are re-evaluated from the barycentrics (more accurate than ``o + t d`` in float32).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..accel import Hit
from ..scene.scene import Scene
from ..vecmath import length, max_component, unit

__all__ = ["SceneGeometry", "SurfaceInteraction"]


@dataclass
class SurfaceInteraction:
    """A ray-surface hit. Shapes: (N, 3) vectors, (N, 2) uvs, (N,) scalars.

    Attributes:
        p: hit position.  ng: unit geometric (winding) normal.  ns: unit shading normal.
        uv: texture coordinates.  t: ray distance.  prim: triangle index.  material: material index.
        emission: radiance emitted on the winding side (zero when not an emitter).
    """

    p: torch.Tensor
    ng: torch.Tensor
    ns: torch.Tensor
    uv: torch.Tensor
    t: torch.Tensor
    prim: torch.Tensor
    material: torch.Tensor
    emission: torch.Tensor

    def __getitem__(self, idx) -> "SurfaceInteraction":
        return SurfaceInteraction(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


class SceneGeometry:
    """Per-triangle scene tensors on ``device``.

    Shapes: vertices (T, 3, 3), normals (T, 3, 3), uvs (T, 3, 2), face_normal (T, 3),
    material_id (T,), emission (T, 3).
    """

    def __init__(self, scene: Scene, device: torch.device | str):
        self.vertices = scene.vertices.to(device, torch.float32)
        self.normals = scene.normals.to(device, torch.float32)
        self.uvs = scene.uvs.to(device, torch.float32)
        self.material_id = scene.material_id.to(device, torch.int64)
        self.emission = scene.emission.to(device, torch.float32)
        e1 = self.vertices[:, 1] - self.vertices[:, 0]
        e2 = self.vertices[:, 2] - self.vertices[:, 0]
        cr = torch.cross(e1, e2, dim=-1)
        self.face_normal = unit(cr, 1e-30)
        self.has_emitters = bool((max_component(self.emission) > 0).any())
        # Everything an interaction reads, packed per triangle so that a hit costs one gather:
        # columns [0:9] corners, [9:18] corner normals, [18:24] corner uvs, [24:27] face normal,
        # [27:30] emission.
        t = self.vertices.shape[0]
        self._packed = torch.cat([self.vertices.reshape(t, 9), self.normals.reshape(t, 9), self.uvs.reshape(t, 6),
                                  self.face_normal, self.emission], dim=1).contiguous()

    def interaction(self, hit: Hit) -> SurfaceInteraction:
        """Interaction records for the *valid* hits of ``hit`` (callers filter ``hit.valid`` first)."""
        prim = hit.prim
        g = self._packed.index_select(0, prim.reshape(-1))   # one row gather (cheaper than packed[prim])
        b1, b2 = hit.bary[:, 0:1], hit.bary[:, 1:2]
        b0 = 1.0 - b1 - b2
        p = g[:, 0:3] * b0 + g[:, 3:6] * b1 + g[:, 6:9] * b2
        ns = g[:, 9:12] * b0 + g[:, 12:15] * b1 + g[:, 15:18] * b2
        uv = g[:, 18:20] * b0 + g[:, 20:22] * b1 + g[:, 22:24] * b2
        ng = g[:, 24:27]
        ns_len = length(ns).unsqueeze(-1)
        # Guard: degenerate interpolated normals (opposite corner normals) fall back to the face normal.
        # Blend with a 0/1 factor: both operands are finite, and it avoids a (slow on CPU) where().
        ok = (ns_len > 1e-6).to(ns.dtype)
        ns = ns / ns_len.clamp_min(1e-6) * ok + ng * (1.0 - ok)
        return SurfaceInteraction(p=p, ng=ng, ns=ns, uv=uv, t=hit.t, prim=prim,
                                  material=self.material_id.index_select(0, prim.reshape(-1)), emission=g[:, 27:30])
