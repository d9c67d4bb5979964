"""Participating media: Mitsuba's ``homogeneous`` and ``heterogeneous`` media and the scene's media.

A medium has an extinction sigma_t and a single-scattering albedo (volumes, :mod:`.volume`), a
``scale`` on sigma_t, a phase function (:mod:`.phase`) and ``sample_emitters`` (emitter sampling at
its scattering vertices). As in Mitsuba 3:

* sigma_t(x) = scale * sigma_t_volume(x), sigma_s(x) = sigma_t(x) * albedo(x) (RGB, per channel);
* ``homogeneous``: both volumes are constants and the medium fills all space along a ray that is
  inside it (from the ray's start to the next surface);
* ``heterogeneous``: the medium exists only inside the world box of its ``sigma_t`` volume
  (Mitsuba's ``intersect_aabb``); its majorant is the constant mu = scale * max(sigma_t volume)
  (over voxels and channels), so that sigma_n = mu - sigma_t >= 0 everywhere.

:class:`SceneMedia` holds a scene's media with each shape's ``interior`` / ``exterior`` medium
(index, -1: vacuum) and the sensor's; :meth:`SceneMedia.on` puts them on the render device with
per-triangle lookups (:class:`MediaContext`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .volume import ConstVolume, GridVolume

__all__ = ["Medium", "SceneMedia", "MediaContext"]


@dataclass
class Medium:
    """One medium (see module docstring). ``g``: HG asymmetry (0 and ``phase = "isotropic"`` for
    the isotropic phase function)."""

    name: str
    kind: str                                  # "homogeneous" | "heterogeneous"
    sigma_t: ConstVolume | GridVolume
    albedo: ConstVolume | GridVolume
    scale: float = 1.0
    phase: str = "isotropic"
    g: float = 0.0
    sample_emitters: bool = True

    @property
    def homogeneous(self) -> bool:
        return self.kind == "homogeneous"

    def to(self, device) -> "Medium":
        return Medium(self.name, self.kind, self.sigma_t.to(device), self.albedo.to(device), self.scale, self.phase,
                      self.g, self.sample_emitters)

    @property
    def majorant(self) -> float:
        """Scalar majorant mu >= sigma_t everywhere (the heterogeneous medium's tracking density)."""
        return float(self.scale * self.sigma_t.max())

    def coefficients(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sigma_t, sigma_s)`` (N, 3) at world points ``p`` (N, 3)."""
        st = self.scale * self.sigma_t.eval(p)
        return st, st * self.albedo.eval(p)

    def segment(self, o: torch.Tensor, d: torch.Tensor, tmax: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(t0, t1)`` (N,): the part of the ray ``o + t d``, 0 <= t <= tmax, where the medium exists
        (t0 >= t1: nowhere). Homogeneous: all of it; heterogeneous: the slab test against the box."""
        if self.homogeneous:
            return torch.zeros_like(tmax), tmax
        lo = torch.as_tensor(self.sigma_t.bbox[0], dtype=o.dtype, device=o.device)
        hi = torch.as_tensor(self.sigma_t.bbox[1], dtype=o.dtype, device=o.device)
        inv = 1.0 / torch.where(d == 0, torch.full_like(d, 1e-30), d)
        ta, tb = (lo - o) * inv, (hi - o) * inv
        near = torch.minimum(ta, tb).amax(-1)
        far = torch.maximum(ta, tb).amin(-1)
        return near.clamp_min(0.0), torch.minimum(far, tmax)


@dataclass
class SceneMedia:
    """A scene's media, as the loader builds them (host side).

    Attributes:
        media: the media, indexed by the other fields.
        interior, exterior: (S,) int64 per shape (``Scene.shape_id``): the medium inside / outside the
            shape (-1: vacuum). A shape with either set is a medium transition: a ray crossing it
            enters ``exterior`` when it leaves along the geometric normal, else ``interior``.
        transition: (S,) bool, the shape declares an interior or an exterior medium.
        camera: the sensor's medium (-1: vacuum).
        rr_depth, hide_emitters: the ``volpath`` integrator's parameters from the file (None / False:
            not given).
    """

    media: list[Medium]
    interior: np.ndarray
    exterior: np.ndarray
    transition: np.ndarray
    camera: int = -1
    rr_depth: int | None = None
    hide_emitters: bool = False
    names: list[str] = field(default_factory=list)

    def __post_init__(self):
        if not self.names:
            self.names = [m.name for m in self.media]

    def on(self, device, shape_id: torch.Tensor, material_id: torch.Tensor, materials: list[dict]) -> "MediaContext":
        """The media on ``device`` with per-triangle lookups for triangles of shapes ``shape_id`` (T,)
        with materials ``material_id`` (T,) into the resolved BSDF dicts ``materials``."""
        return MediaContext(self, device, shape_id, material_id, materials)


class MediaContext:
    """:class:`SceneMedia` on the render device: ``media`` moved there and (T,) per-triangle
    ``tri_interior`` / ``tri_exterior`` (int64), ``tri_transition`` and ``tri_null`` (bool).

    ``tri_null`` marks the index-matched boundaries: triangles whose BSDF is Mitsuba's ``null``.
    The volumetric path tracer crosses them without a path vertex, and so do its shadow rays (the
    same set on both sides keeps emitter sampling and BSDF sampling consistent under MIS). Other
    pass-through lobes (a ``mask``'s, ``thindielectric``'s) stay vertices, as in ``pt``.
    """

    def __init__(self, scene_media: SceneMedia, device, shape_id: torch.Tensor, material_id: torch.Tensor,
                 materials: list[dict]):
        self.scene_media = scene_media
        self.media = [m.to(device) for m in scene_media.media]
        sid = shape_id.to(device, torch.int64)
        as_t = lambda a, dt: torch.as_tensor(np.asarray(a), dtype=dt, device=device)  # noqa: E731
        self.tri_interior = as_t(scene_media.interior, torch.int64).index_select(0, sid)
        self.tri_exterior = as_t(scene_media.exterior, torch.int64).index_select(0, sid)
        self.tri_transition = as_t(scene_media.transition, torch.bool).index_select(0, sid)
        null_mat = as_t([m.get("type") == "null" for m in materials] + [False], torch.bool)
        mid = material_id.to(device, torch.int64)
        self.tri_null = null_mat.index_select(0, torch.where((mid >= 0) & (mid < len(materials)), mid, len(materials)))
        self.camera = int(scene_media.camera)
        self.g = torch.tensor([m.g for m in self.media], dtype=torch.float32, device=device)
        self.isotropic = torch.tensor([m.phase == "isotropic" for m in self.media], dtype=torch.bool, device=device)
        self.sample_emitters = torch.tensor([m.sample_emitters for m in self.media], dtype=torch.bool, device=device)

    @property
    def names(self) -> list[str]:
        return self.scene_media.names

    def crossing(self, prim: torch.Tensor, ng: torch.Tensor, d: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
        """(N,) medium after crossing triangles ``prim`` with geometric normals ``ng`` along ``d``:
        ``exterior`` when d . ng > 0, ``interior`` otherwise (Mitsuba's ``target_medium``) on medium
        transitions; ``current`` elsewhere."""
        out_side = (ng * d).sum(-1) > 0
        target = torch.where(out_side, self.tri_exterior.index_select(0, prim), self.tri_interior.index_select(0, prim))
        return torch.where(self.tri_transition.index_select(0, prim), target, current)
