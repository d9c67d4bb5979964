"""Surface interactions: from Embree hit records to shading-ready tensors.

``SceneGeometry`` holds the scene's per-triangle tensors on the render device (plus the unit winding
normals) and turns a :class:`~torch_restcv.accel.Hit` into a :class:`SurfaceInteraction`.
Positions are re-evaluated from the barycentrics (more accurate than ``o + t d`` in float32).

Scenes with normal or bump maps also get each triangle's ``dp/du``, ``dp/dv`` (Mitsuba's mesh
parameterisation, what ``materials.perturb`` needs); the others do not compute or gather them.

Scenes with textured area emitters (``Scene.emission_texture``) look the emitted radiance up at the
hit's uv (:class:`~torch_restcv.materials.emission.EmissionTextures`) for the hits on those
triangles; every stage that reads emission at a surface point goes through :meth:`SceneGeometry.
interaction` or :meth:`SceneGeometry.emission_at`, so they all see the same radiance.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..accel import Hit
from ..materials.emission import EmissionTextures
from ..sampling.warps import coordinate_system
from ..struct import TensorStruct
from ..scene.features import uses_normal_maps
from ..scene.scene import Scene
from ..vecmath import length, max_component, unit

__all__ = ["SceneGeometry", "SurfaceInteraction"]


@dataclass
class SurfaceInteraction(TensorStruct):
    """A ray-surface hit. Shapes: (N, 3) vectors, (N, 2) uvs, (N,) scalars.

    Attributes:
        p: hit position.  ng: unit geometric (winding) normal.  ns: unit shading normal.
        uv: texture coordinates.  t: ray distance.  prim: triangle index.  material: material index.
        emission: radiance emitted on the winding side (zero when not an emitter).
        dp_du, dp_dv: surface tangents along u and v (:meth:`SceneGeometry.tangents`), or None when
            the geometry has none (scenes without normal / bump maps).
        attributes: ``{name: (N, 3)}`` mesh attributes read by ``mesh_attribute`` textures, interpolated
            with the barycentrics (``face_*`` ones are constant per triangle); None without any.
        bary: (N, 2) barycentrics (b1, b2) of the hit, kept only in scenes with textured emitters (the
            light sampler's density depends on them there), else None.
    """

    p: torch.Tensor
    ng: torch.Tensor
    ns: torch.Tensor
    uv: torch.Tensor
    t: torch.Tensor
    prim: torch.Tensor
    material: torch.Tensor
    emission: torch.Tensor
    dp_du: torch.Tensor | None = None
    dp_dv: torch.Tensor | None = None
    attributes: dict | None = None
    bary: torch.Tensor | None = None


class SceneGeometry:
    """Per-triangle scene tensors on ``device``.

    Shapes: vertices (T, 3, 3), normals (T, 3, 3), uvs (T, 3, 2), face_normal (T, 3),
    material_id (T,), emission (T, 3); with ``has_tangents`` also dp_du, dp_dv (T, 3).
    ``emission_textures``: the scene's :class:`~torch_restcv.materials.emission.EmissionTextures`,
    or None (no textured area emitter: ``emission`` is each triangle's radiance).

    Args:
        tangents: compute ``dp_du`` / ``dp_dv`` (default: when the scene's materials have a
            ``normalmap`` / ``bumpmap``).
    """

    def __init__(self, scene: Scene, device: torch.device | str, tangents: bool | None = None):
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
        self.emission_textures = EmissionTextures.of_scene(scene, device)
        # Everything an interaction reads, packed per triangle so that a hit costs one gather. Corner-major:
        # corner k's block [position (3), shading normal (3), uv (2), each mesh attribute of mesh_attribute
        # textures (3)] for k = 0, 1, 2, so that the barycentric interpolation of all of them is three
        # multiplies and two adds over whole blocks; then the face normal (3), the emission (3) and, with
        # normal maps, dp_du (3) and dp_dv (3).
        self.has_tangents = uses_normal_maps(scene.materials) if tangents is None else bool(tangents)
        self.attribute_names = sorted(getattr(scene, "attributes", {}) or {})
        attrs = [scene.attributes[a].to(device, torch.float32) for a in self.attribute_names]
        cols = [torch.cat([self.vertices[:, k], self.normals[:, k], self.uvs[:, k]] + [a[:, k] for a in attrs], 1)
                for k in range(3)]
        self._corner = cols[0].shape[1]      # width of a corner's block
        cols += [self.face_normal, self.emission]
        if self.has_tangents:
            self.dp_du, self.dp_dv = self.tangents()
            cols += [self.dp_du, self.dp_dv]
        self._packed = torch.cat(cols, dim=1).contiguous()

    def tangents(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-triangle ``(dp/du, dp/dv)`` (T, 3) of the uv parameterisation, as Mitsuba's meshes.

        With corner uvs ``uv_k`` and positions ``p_k``: ``[dp/du, dp/dv] = [p1 - p0, p2 - p0] J^-1``,
        ``J = [uv1 - uv0, uv2 - uv0]`` (the columns), i.e. with ``d0 = uv1 - uv0``, ``d1 = uv2 - uv0``,
        ``det = d0.u d1.v - d0.v d1.u``: ``dp/du = (d1.v dp0 - d0.v dp1) / det`` and ``dp/dv =
        (d0.u dp1 - d1.u dp0) / det``. A degenerate parameterisation (``det = 0``) falls back to
        ``coordinate_system(face normal)``. Meshes without uvs carry the barycentric ones (corner uvs
        (0, 0), (1, 0), (0, 1)), so there ``dp/du = p1 - p0``, ``dp/dv = p2 - p0``, also as Mitsuba.
        """
        v, uv = self.vertices, self.uvs
        dp0, dp1 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        d0, d1 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
        det = (d0[:, 0] * d1[:, 1] - d0[:, 1] * d1[:, 0])[:, None]
        ok = det != 0
        inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
        s, t = coordinate_system(self.face_normal)
        dp_du = torch.where(ok, (d1[:, 1:2] * dp0 - d0[:, 1:2] * dp1) * inv, s)
        dp_dv = torch.where(ok, (d0[:, 0:1] * dp1 - d1[:, 0:1] * dp0) * inv, t)
        return dp_du.contiguous(), dp_dv.contiguous()

    def interaction(self, hit: Hit) -> SurfaceInteraction:
        """Interaction records for the *valid* hits of ``hit`` (callers filter ``hit.valid`` first)."""
        prim = hit.prim
        g = self._packed.index_select(0, prim.reshape(-1))   # one row gather (cheaper than packed[prim])
        b1, b2 = hit.bary[:, 0:1], hit.bary[:, 1:2]
        b0 = 1.0 - b1 - b2
        w = self._corner
        corners = g[:, 0:w] * b0 + g[:, w:2 * w] * b1 + g[:, 2 * w:3 * w] * b2   # (N, w) interpolated block
        p, ns, uv = corners[:, 0:3], corners[:, 3:6], corners[:, 6:8]
        c = 3 * w
        ng, emission = g[:, c:c + 3], g[:, c + 3:c + 6]
        ns_len = length(ns).unsqueeze(-1)
        # Guard: degenerate interpolated normals (opposite corner normals) fall back to the face normal.
        # Blend with a 0/1 factor: both operands are finite, and it avoids a (slow on CPU) where().
        ok = (ns_len > 1e-6).to(ns.dtype)
        ns = ns / ns_len.clamp_min(1e-6) * ok + ng * (1.0 - ok)
        dp_du = dp_dv = attrs = None
        if self.has_tangents:
            dp_du, dp_dv = g[:, c + 6:c + 9], g[:, c + 9:c + 12]
        if self.attribute_names:
            attrs = {name: corners[:, 8 + 3 * k:11 + 3 * k] for k, name in enumerate(self.attribute_names)}
        if self.emission_textures is not None:
            emission = self.emission_textures.eval_uv(prim, uv, emission)
        return SurfaceInteraction(p=p, ng=ng, ns=ns, uv=uv, t=hit.t, prim=prim,
                                  material=self.material_id.index_select(0, prim.reshape(-1)), emission=emission,
                                  dp_du=dp_du, dp_dv=dp_dv, attributes=attrs,
                                  bary=None if self.emission_textures is None else hit.bary)

    def emission_at(self, prim: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
        """Emitted radiance (N, 3) on the winding side at barycentrics ``bary`` = (b1, b2) (N, 2) of
        triangles ``prim`` (N,): what :meth:`interaction` puts in ``SurfaceInteraction.emission``,
        without the rest of the interaction."""
        Le = self.emission.index_select(0, prim.reshape(-1))
        if self.emission_textures is not None:
            Le = self.emission_textures.eval_bary(prim, bary, Le)
        return Le
