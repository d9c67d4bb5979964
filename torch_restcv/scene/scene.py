"""The in-memory scene: flat per-triangle tensors, a camera and material descriptions.

Every loader (Mitsuba XML, trimesh formats, our YAML, plain dicts) produces a :class:`Scene`.
The integrators only ever see this representation.

Conventions (match Mitsuba 3):
  * The camera looks down its local +Z, local +Y is up and local +X is image *left*.
  * Triangles emit on the side of their winding normal ``(v1 - v0) x (v2 - v0)``.
  * Materials are Mitsuba-style plain dicts (``{"type": "diffuse", "reflectance": {...}}``),
    already resolved (no ``ref``), with bitmaps decoded into ``{"type": "bitmap", "data": (H, W, 3)}``
    linear float32 arrays. ``torch_restcv.materials`` turns them into batched tensors.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["Camera", "Scene", "CAMERA_TYPES"]

#: The sensor types a :class:`Camera` models (Mitsuba 3 plugin names).
CAMERA_TYPES = ("perspective", "thinlens", "orthographic")


@dataclass
class Camera:
    """A Mitsuba 3 projective sensor: ``perspective`` (pinhole), ``thinlens`` or ``orthographic``.

    Attributes:
        to_world: (4, 4) float64 camera-to-world matrix, Mitsuba convention (+Z forward, +X left).
            Rigid for ``perspective`` and ``thinlens``; for ``orthographic`` its scale sets the view
            extent (camera space [-1, 1] x [-1/aspect, 1/aspect] on the film, as Mitsuba).
        type: ``perspective``, ``thinlens`` or ``orthographic`` (:data:`CAMERA_TYPES`).
        fov: field of view in degrees along ``fov_axis`` (perspective, thin lens).
        fov_axis: one of ``x``, ``y``, ``diagonal``, ``smaller``, ``larger`` (Mitsuba's meaning).
        width, height: film resolution in pixels.
        near_clip: distance from the camera to the near plane, where primary rays start
            (Mitsuba's default 0.01). Keeps a camera placed on a surface from hitting it at t = 0.
            For ``orthographic`` it is in camera space (scaled by ``to_world``'s z axis, as Mitsuba).
        aperture_radius: ``thinlens``: radius of the lens aperture in scene units.
        focus_distance: ``thinlens``: distance from the lens plane to the plane in focus (Mitsuba's
            default is ``far_clip``, 1e4).
        principal_point: ``perspective``: Mitsuba's ``principal_point_offset_x`` / ``_y``, the shift of
            the principal point in units of the film's width / height: film position (s, t) (in [0, 1])
            takes the pinhole ray of (s + x, t + y).
    """

    to_world: torch.Tensor
    fov: float = 45.0
    fov_axis: str = "x"
    width: int = 256
    height: int = 256
    near_clip: float = 1e-2
    type: str = "perspective"
    aperture_radius: float = 0.0
    focus_distance: float = 1e4
    principal_point: tuple[float, float] = (0.0, 0.0)

    def with_resolution(self, width: int, height: int) -> "Camera":
        return dataclasses.replace(self, width=int(width), height=int(height))


@dataclass
class Scene:
    """Triangle scene as flat tensors, one row per triangle.

    Shapes (T triangles, M materials):
        vertices:    (T, 3, 3) float32 world-space corner positions.
        normals:     (T, 3, 3) float32 per-corner unit shading normals (the file's vertex normals, else
                     recomputed smooth normals as Mitsuba does; the face normal with ``face_normals``).
        uvs:         (T, 3, 2) float32 per-corner texture coordinates; where the mesh has none the corners
                     are (0, 0), (1, 0), (0, 1), so interpolation gives the barycentrics, like Mitsuba.
        material_id: (T,) int64 index into ``materials``.
        emission:    (T, 3) float32 emitted radiance of area emitters (zero rows: not emissive); on a
                     triangle with an emission texture, the estimated mean of the texture over the
                     triangle (its light-selection weight; :mod:`torch_restcv.materials.emission`).
        shape_id:    (T,) int64 index of the shape (mesh instance) a triangle came from.
        attributes:  ``{name: (T, 3, 3) float32}`` per-corner mesh attributes read by ``mesh_attribute``
                     textures (only those; zero on shapes whose material does not read them).
        emission_texture: (T,) int64 index into ``emission_textures`` of triangles whose area emitter's
                     ``radiance`` is a texture (-1: the ``emission`` row is the radiance), or None
                     when no emitter is textured.

    Attributes:
        materials: M Mitsuba-style BSDF dicts (resolved, see module docstring).
        material_names: M names (the XML ``id`` or a generated one).
        shape_names: one name per shape.
        camera: the scene's sensor.
        env_radiance: (3,) float32 radiance of a ``constant`` environment emitter, or None.
        envmap: the ``envmap`` emitter (:class:`~torch_restcv.sampling.environment.EnvironmentMap`), or None.
        delta_lights: ``point`` / ``spot`` / ``directional`` emitters (:class:`~torch_restcv.sampling.delta_lights.DeltaLights`), or None.
        max_depth: the integrator's ``max_depth`` from the file (Mitsuba meaning), or None.
        spp: the sampler's ``sample_count`` from the file, or None.
        source: where the scene came from (a path or ``"<dict>"``), used in error messages.
        emission_textures: resolved ``bitmap`` / ``checkerboard`` dicts of textured area emitters
            (as the materials' textures, see module docstring), indexed by ``emission_texture``.
        media: participating media (:class:`~torch_restcv.media.SceneMedia`: the media, each shape's
            interior / exterior, the sensor's), or None: a scene without media.
    """

    vertices: torch.Tensor
    normals: torch.Tensor
    uvs: torch.Tensor
    material_id: torch.Tensor
    emission: torch.Tensor
    shape_id: torch.Tensor
    materials: list[dict[str, Any]]
    camera: Camera
    material_names: list[str] = field(default_factory=list)
    shape_names: list[str] = field(default_factory=list)
    env_radiance: torch.Tensor | None = None
    envmap: Any = None      # sampling.environment.EnvironmentMap
    delta_lights: Any = None    # sampling.delta_lights.DeltaLights (point / spot / directional)
    max_depth: int | None = None
    spp: int | None = None
    source: str = "<dict>"
    attributes: dict[str, torch.Tensor] = field(default_factory=dict)
    emission_texture: torch.Tensor | None = None
    emission_textures: list[dict[str, Any]] = field(default_factory=list)
    media: Any = None           # media.SceneMedia, or None

    @property
    def num_triangles(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def to(self, device: torch.device | str) -> "Scene":
        """Return a copy with every tensor on ``device``."""
        changes = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                changes[f.name] = v.to(device)
        changes["camera"] = dataclasses.replace(self.camera, to_world=self.camera.to_world.to(device))
        changes["attributes"] = {k: v.to(device) for k, v in self.attributes.items()}
        return dataclasses.replace(self, **changes)

    def features(self):
        """What this scene needs: :class:`~torch_restcv.scene.features.SceneFeatures` (the one home)."""
        from .features import SceneFeatures

        return SceneFeatures.of(self)
