"""Animation as plain data: a camera path and keyframed rigid transforms of named shapes.

An :class:`Animation` is a pydantic model, so the same object is the YAML schema of a job's
``animation:`` section and the Python API::

    animation:
      camera: {orbit: {center: [0, 0, 0], radius: 4, height: 0.5, degrees_per_frame: 0.5}}
      # or  camera: {keyframes: [{frame: 0, origin: [..], target: [..], up: [0, 1, 0], fov: 40}, ...]}
      # or  camera: {dolly: {start: [..], end: [..], frames: 30}}      (keeps the scene camera's orientation)
      # or  camera: {matrices: [[[4x4]], ...]}                         (camera-to-world, one per frame)
      objects:
        tall_box: {keyframes: [{frame: 0, translate: [0, 0, 0]}, {frame: 30, translate: [0.2, 0, 0], rotate: [0, 15, 0]}]}

Interpolation is linear in frame number between keyframes and holds the first / last keyframe
outside their range. An object keyframe is ``translate`` (world units), ``rotate`` (Euler angles in
degrees about x, then y, then z) and ``scale`` (uniform or per axis); rotation and scale act about
``pivot`` (default: the centre of the shape's bounding box in the scene as loaded), so the world
transform of a shape at frame f is

    M(f) = T(translate) T(pivot) Rz Ry Rx S T(-pivot)

applied to the shape's triangles (positions with M, shading normals with M^{-T}).
Shapes are named as in ``scene.shape_names`` (``torch-restcv info SCENE`` lists them).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Union

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..errors import ConfigError
from .scene import Camera, Scene
from .transforms import look_at, rotate, scale, translate

__all__ = ["CameraKeyframe", "OrbitPath", "DollyPath", "CameraPath", "ObjectKeyframe", "ObjectAnimation",
           "Animation", "orbit", "dolly", "parse_animation"]

Vec3 = tuple[float, float, float]


def _lerp_weights(times: list[float], t: float) -> tuple[int, int, float]:
    """Indices (a, b) of the keyframes around ``t`` (sorted ``times``) and the weight of b."""
    if t <= times[0]:
        return 0, 0, 0.0
    if t >= times[-1]:
        return len(times) - 1, len(times) - 1, 0.0
    b = int(np.searchsorted(np.asarray(times), t, side="right"))
    a = b - 1
    return a, b, (t - times[a]) / (times[b] - times[a])


def _sorted_frames(v, what: str):
    frames = [k.frame for k in v]
    if not frames:
        raise ValueError(f"{what}: expected at least one keyframe")
    if any(b <= a for a, b in zip(frames, frames[1:])):
        raise ValueError(f"{what}: keyframe frames must be strictly increasing, got {frames}")
    return v


# ---- Camera ------------------------------------------------------------------------------------
class CameraKeyframe(BaseModel):
    model_config = ConfigDict(extra="forbid")

    frame: float = Field(..., description="Frame number of this keyframe.")
    origin: Vec3 = Field(..., description="Camera position.")
    target: Vec3 = Field(..., description="Point looked at.")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="Up vector.")
    fov: Optional[float] = Field(None, gt=0, lt=180, description="Field of view in degrees (default: the scene camera's).")


class OrbitPath(BaseModel):
    model_config = ConfigDict(extra="forbid")

    center: Vec3 = Field(..., description="Point orbited and looked at.")
    radius: float = Field(..., gt=0, description="Orbit radius in the plane orthogonal to `up`.")
    height: float = Field(0.0, description="Camera height above `center` along `up`.")
    degrees_per_frame: float = Field(..., description="Angular speed.")
    start_degrees: float = Field(0.0, description="Angle at frame 0 (0: on the +z side of the centre for up = +y).")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="Orbit axis and camera up vector.")


class DollyPath(BaseModel):
    model_config = ConfigDict(extra="forbid")

    start: Vec3 = Field(..., description="Camera position at frame 0.")
    end: Vec3 = Field(..., description="Camera position at frame `frames - 1` (held afterwards).")
    frames: int = Field(..., gt=0, description="Frames from start to end.")
    target: Optional[Vec3] = Field(None, description="Point looked at (default: keep the scene camera's orientation).")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="Up vector (with `target`).")


class CameraPath(BaseModel):
    """Exactly one of ``keyframes``, ``matrices``, ``orbit``, ``dolly``."""

    model_config = ConfigDict(extra="forbid")

    keyframes: Optional[list[CameraKeyframe]] = Field(None, description="Look-at keyframes, linearly interpolated.")
    matrices: Optional[list[list[list[float]]]] = Field(None, description="Camera-to-world 4x4 per frame (last one held).")
    orbit: Optional[OrbitPath] = Field(None, description="Circle around a point.")
    dolly: Optional[DollyPath] = Field(None, description="Straight line between two positions.")

    @model_validator(mode="after")
    def _one(self):
        given = [k for k in ("keyframes", "matrices", "orbit", "dolly") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"expected exactly one of keyframes, matrices, orbit, dolly, got {given or 'none'}")
        if self.keyframes is not None:
            _sorted_frames(self.keyframes, "keyframes")
        if self.matrices is not None:
            for i, m in enumerate(self.matrices):
                a = np.asarray(m, dtype=np.float64)
                if a.shape != (4, 4) or not np.isfinite(a).all():
                    raise ValueError(f"matrices[{i}]: expected a finite 4x4 matrix, got shape {a.shape}")
        return self

    def matrix_at(self, frame: float, base: Camera) -> tuple[np.ndarray, float]:
        """(4, 4) float64 camera-to-world matrix and fov (degrees) at ``frame``.

        Look-at poses (orbit, keyframes, a dolly with a target) keep an ``orthographic`` base
        camera's view extent (its to_world's axis scales); ``matrices`` are taken as given.
        """
        f = float(frame)
        if self.matrices is not None:
            i = min(max(int(round(f)), 0), len(self.matrices) - 1)
            return np.asarray(self.matrices[i], dtype=np.float64), base.fov
        if self.orbit is not None:
            o = self.orbit
            up = np.asarray(o.up, np.float64)
            up = up / np.linalg.norm(up)
            # A frame (e1, e2) of the orbit plane: e2 = +z projected (or +x if up is along z).
            ref = np.array([0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            e2 = ref - up * (ref @ up)
            e2 /= np.linalg.norm(e2)
            e1 = np.cross(up, e2)
            a = np.deg2rad(o.start_degrees + o.degrees_per_frame * f)
            c = np.asarray(o.center, np.float64)
            origin = c + o.radius * (np.sin(a) * e1 + np.cos(a) * e2) + o.height * up
            return _keep_extent(look_at(origin, c, up), base), base.fov
        if self.dolly is not None:
            d = self.dolly
            s = 1.0 if d.frames <= 1 else min(max(f / (d.frames - 1), 0.0), 1.0)
            origin = (1.0 - s) * np.asarray(d.start, np.float64) + s * np.asarray(d.end, np.float64)
            if d.target is not None:
                return _keep_extent(look_at(origin, d.target, d.up), base), base.fov
            m = base.to_world.detach().cpu().double().numpy().copy()
            m[:3, 3] = origin
            return m, base.fov
        ks = self.keyframes
        a, b, w = _lerp_weights([k.frame for k in ks], f)
        lerp = lambda x, y: (1.0 - w) * np.asarray(x, np.float64) + w * np.asarray(y, np.float64)  # noqa: E731
        fa = ks[a].fov if ks[a].fov is not None else base.fov
        fb = ks[b].fov if ks[b].fov is not None else base.fov
        m = look_at(lerp(ks[a].origin, ks[b].origin), lerp(ks[a].target, ks[b].target), lerp(ks[a].up, ks[b].up))
        return _keep_extent(m, base), float((1.0 - w) * fa + w * fb)


def _keep_extent(m: np.ndarray, base: Camera) -> np.ndarray:
    """Rigid pose ``m`` (4, 4) with ``base``'s axis scales where ``base`` is orthographic (its
    to_world's scale is the view extent, Mitsuba's convention); ``m`` itself otherwise."""
    if getattr(base, "type", "perspective") != "orthographic":
        return m
    scale = np.linalg.norm(base.to_world.detach().cpu().double().numpy()[:3, :3], axis=0)
    return m @ np.diag([*scale, 1.0])


def orbit(center, radius: float, height: float = 0.0, degrees_per_frame: float = 1.0, start_degrees: float = 0.0,
          up=(0.0, 1.0, 0.0)) -> CameraPath:
    """A camera circling ``center`` at ``radius`` (``height`` above it along ``up``), looking at it."""
    return CameraPath(orbit=OrbitPath(center=tuple(center), radius=radius, height=height, up=tuple(up),
                                      degrees_per_frame=degrees_per_frame, start_degrees=start_degrees))


def dolly(start, end, frames: int, target=None, up=(0.0, 1.0, 0.0)) -> CameraPath:
    """A camera moving from ``start`` to ``end`` over ``frames`` frames (orientation kept unless ``target``)."""
    return CameraPath(dolly=DollyPath(start=tuple(start), end=tuple(end), frames=frames,
                                      target=None if target is None else tuple(target), up=tuple(up)))


# ---- Objects -----------------------------------------------------------------------------------
class ObjectKeyframe(BaseModel):
    model_config = ConfigDict(extra="forbid")

    frame: float = Field(..., description="Frame number of this keyframe.")
    translate: Vec3 = Field((0.0, 0.0, 0.0), description="Translation (world units).")
    rotate: Vec3 = Field((0.0, 0.0, 0.0), description="Euler angles in degrees, applied about x, then y, then z.")
    scale: Union[float, Vec3] = Field(1.0, description="Uniform or per-axis scale.")

    @field_validator("scale")
    @classmethod
    def _nonzero(cls, v):
        vals = (v,) if isinstance(v, (int, float)) else v
        if any(x == 0 for x in vals):
            raise ValueError(f"expected non-zero scale factors, got {v}")
        return v


class ObjectAnimation(BaseModel):
    model_config = ConfigDict(extra="forbid")

    keyframes: list[ObjectKeyframe] = Field(..., description="Keyframes, linearly interpolated per component.")
    pivot: Optional[Vec3] = Field(None, description="Centre of rotation / scale (default: the shape's bounding-box centre).")

    @field_validator("keyframes")
    @classmethod
    def _sorted(cls, v):
        return _sorted_frames(v, "keyframes")

    def matrix_at(self, frame: float, pivot: np.ndarray) -> np.ndarray:
        """(4, 4) float64 world transform of the shape at ``frame``."""
        ks = self.keyframes
        a, b, w = _lerp_weights([k.frame for k in ks], float(frame))
        lerp = lambda x, y: (1.0 - w) * np.asarray(x, np.float64) + w * np.asarray(y, np.float64)  # noqa: E731
        t, r = lerp(ks[a].translate, ks[b].translate), lerp(ks[a].rotate, ks[b].rotate)
        s = lerp(np.broadcast_to(ks[a].scale, (3,)), np.broadcast_to(ks[b].scale, (3,)))
        rot = rotate([0, 0, 1], r[2]) @ rotate([0, 1, 0], r[1]) @ rotate([1, 0, 0], r[0])
        return translate(t) @ translate(pivot) @ rot @ scale(s) @ translate(-pivot)


# ---- Animation ---------------------------------------------------------------------------------
class Animation(BaseModel):
    """A camera path and per-shape keyframes. Frames are the renderer's frame numbers.

    Example:
        >>> import torch_restcv as trc
        >>> from torch_restcv.scene.animation import Animation
        >>> scene = trc.scenes.cornell_box(width=8, height=8)
        >>> anim = Animation(objects={"tall_box": {"keyframes": [{"frame": 0}, {"frame": 10, "translate": [0.1, 0, 0]}]}})
        >>> v, n = anim.vertices_at(5, scene)
        >>> float((v - scene.vertices)[scene.shape_id == scene.shape_names.index("tall_box"), :, 0].mean())
        0.05000...
    """

    model_config = ConfigDict(extra="forbid")

    camera: Optional[CameraPath] = Field(None, description="Camera path (default: the scene camera, static).")
    objects: dict[str, ObjectAnimation] = Field(default_factory=dict, description="Keyframes per shape name.")

    @property
    def moves_objects(self) -> bool:
        return bool(self.objects)

    def check(self, scene: Scene, source: str = "animation") -> None:
        """Raise :class:`ConfigError` when an object name is not a shape of ``scene``."""
        for name in self.objects:
            if name not in scene.shape_names:
                avail = ", ".join(scene.shape_names[:30]) + (" ..." if len(scene.shape_names) > 30 else "")
                raise ConfigError(f"{source}: objects.{name}: no shape of that name in {scene.source} "
                                  f"(shapes: {avail})")

    def camera_at(self, frame: float, base_camera: Camera) -> Camera:
        """The camera at ``frame``: ``base_camera`` (same object) without a path, else a moved copy."""
        if self.camera is None:
            return base_camera
        m, fov = self.camera.matrix_at(frame, base_camera)
        return dataclasses.replace(base_camera, to_world=torch.as_tensor(m, dtype=torch.float64,
                                                                         device=base_camera.to_world.device), fov=fov)

    def pivots(self, scene: Scene) -> dict[int, np.ndarray]:
        """Shape index -> pivot (3,) float64 of every animated shape."""
        self.check(scene)
        out = {}
        for name, obj in self.objects.items():
            s = scene.shape_names.index(name)
            if obj.pivot is not None:
                out[s] = np.asarray(obj.pivot, np.float64)
            else:
                v = scene.vertices[scene.shape_id == s].reshape(-1, 3).double()
                out[s] = ((v.amin(0) + v.amax(0)) * 0.5).cpu().numpy() if v.numel() else np.zeros(3)
        return out

    def transforms_at(self, frame: float, scene: Scene, pivots: dict[int, np.ndarray] | None = None) -> dict[int, np.ndarray]:
        """Shape index -> (4, 4) float64 world transform at ``frame`` (animated shapes only)."""
        pivots = pivots if pivots is not None else self.pivots(scene)
        return {scene.shape_names.index(name): obj.matrix_at(frame, pivots[scene.shape_names.index(name)])
                for name, obj in self.objects.items()}

    def vertices_at(self, frame: float, scene: Scene, transforms: dict[int, np.ndarray] | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(T, 3, 3) vertices and (T, 3, 3) unit shading normals of ``scene`` at ``frame``.

        Only the triangles of animated shapes change (``scene.shape_id`` selects them); the others are
        copied unchanged. Both tensors are float32 on the scene's device.
        """
        transforms = transforms if transforms is not None else self.transforms_at(frame, scene)
        return apply_transforms(scene, transforms)

    def pose(self, scene: Scene, frame: float) -> Scene:
        """``scene`` as the animation has it at ``frame``: its camera and moved shapes (e.g. the
        converged reference of a sequence's frame)."""
        if self.camera is not None:
            scene = dataclasses.replace(scene, camera=self.camera_at(frame, scene.camera))
        if self.objects:
            v, n = self.vertices_at(frame, scene)
            scene = dataclasses.replace(scene, vertices=v, normals=n)
        return scene


def apply_transforms(scene: Scene, transforms: dict[int, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
    """Scene vertices / normals with ``transforms`` (shape index -> (4, 4)) applied to their shapes' triangles."""
    v = scene.vertices.to(torch.float32).clone()
    n = scene.normals.to(torch.float32).clone()
    for s, m in transforms.items():
        sel = torch.nonzero(scene.shape_id == s).flatten()
        if sel.numel() == 0:
            continue
        mt = torch.as_tensor(m, dtype=torch.float64, device=v.device)
        # Transform in float64: positions with M, normals with M^{-T}, renormalised.
        vs = scene.vertices[sel].to(torch.float64)
        v[sel] = (vs @ mt[:3, :3].T + mt[:3, 3]).to(torch.float32)
        ns = scene.normals[sel].to(torch.float64) @ torch.linalg.inv(mt[:3, :3])
        n[sel] = (ns / torch.linalg.norm(ns, dim=-1, keepdim=True).clamp_min(1e-30)).to(torch.float32)
    return v, n


def parse_animation(data: "Animation | dict | None", source: str = "animation") -> Animation | None:
    """An :class:`Animation` from a dict (YAML form); errors are :class:`ConfigError` naming the field."""
    if data is None or isinstance(data, Animation):
        return data
    from pydantic import ValidationError

    try:
        return Animation.model_validate(data)
    except ValidationError as e:
        msgs = "; ".join(f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors())
        raise ConfigError(f"{source}: {msgs}") from None
