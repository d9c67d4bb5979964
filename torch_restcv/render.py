"""The public rendering API: ``Renderer(scene, cfg).render_frame()`` and ``render_reference``.

A :class:`Renderer` owns everything that lives across frames (the Embree BVH, material tables,
emitter sampler, the previous camera for motion vectors, the integrator's state: reservoirs and
V-buffers). Each call to :meth:`Renderer.render_frame` renders the next frame of the sequence with
RNG key (seed, frame): the V-buffer, then ``integrator.render(FrameInputs, state)`` (the method's
registered :class:`~torch_restcv.integrators.Integrator`), then the AOVs.
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from .accel import EmbreeIntersector
from .config import REUSE_AOVS, RenderConfig
from . import host_allocator
from .errors import ConfigError
from .integrators import FrameInputs, RenderContext, SceneGeometry, check_camera, create_integrator
from .methods import METHODS
from .integrators.compiled import Stages
from .integrators.output import resolve_negative
from .integrators.pt import sample_chunks
from .materials import MaterialTable
from .numerics import GuardStats, storage_dtype
from .reservoir import state_bytes_per_pixel
from .sampling import EmitterSampler, Sampler, coordinate_system, to_local
from .sampling.rng import Stream
from .sampling.environment import Environment
from .scene.camera import film_position, generate_rays, project_to_film
from .scene.scene import Camera, Scene
from .profile import KernelCounter
from .syncs import SyncCounter
from .vecmath import put_, take

__all__ = ["Frame", "Renderer", "render_reference", "IMPLEMENTED_METHODS"]

#: Every method a Renderer accepts (the registered integrators).
IMPLEMENTED_METHODS = METHODS


@dataclass
class Frame:
    """One rendered frame. Images are float32, (H, W, C), on the renderer's device.

    Attributes:
        color: (H, W, 3) linear radiance; with ``RenderConfig.replicas`` R > 1 every image has a
            leading replica axis, (R, H, W, C) (:meth:`replica`).
        aovs: ``albedo`` (H, W, 3), ``normal`` (H, W, 3) world-space shading normal, ``depth`` (H, W, 1)
            distance along the primary ray from the near plane to the hit, ``motion`` (H, W, 2) pixels from this frame to the previous
            one. Pixels without a hit hold 0. ``color_raw`` (H, W, 3) when asked: the colour before
            ``RenderConfig.negative``.
        stats: per-stage timings in seconds (``time.*``), ``rays``, ``embree_seconds``, ``nonfinite``
            (per guard site), ``frame``, ``spp``, ``negative`` (negative radiance: integrators/output.py);
            ``kernels.*`` with ``RenderConfig.count_kernels`` (torch_restcv/profile.py).
        variance: (H, W, 3) variance of the mean estimate when known (``render_reference``), else None.
    """

    color: torch.Tensor
    aovs: dict[str, torch.Tensor] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)
    variance: torch.Tensor | None = None

    @property
    def replicas(self) -> int:
        """Number of replicas (``RenderConfig.replicas``): images are (R, H, W, C) when > 1."""
        return self.color.shape[0] if self.color.dim() == 4 else 1

    def replica(self, k: int) -> "Frame":
        """Replica ``k`` as a one-view frame (images (H, W, C); the stats are the whole batch's)."""
        if self.replicas == 1:
            if k != 0:
                raise IndexError(f"replica {k}: the frame has one view")
            return self
        pick = lambda x: None if x is None else x[k]   # noqa: E731
        return Frame(color=self.color[k], aovs={n: a[k] for n, a in self.aovs.items()}, stats=self.stats,
                     variance=pick(self.variance))

    def layers(self) -> dict[str, torch.Tensor]:
        """All image layers by name (for EXR output): color, the AOVs and ``variance`` when present."""
        out = {"color": self.color, **self.aovs}
        if self.variance is not None:
            out["variance"] = self.variance
        return out


class Renderer:
    """Renders frames of ``scene`` with the settings of ``cfg``.

    Args:
        scene: a loaded :class:`~torch_restcv.scene.Scene`.
        cfg: a :class:`~torch_restcv.config.RenderConfig` (or a dict of its fields).
        animation: a :class:`~torch_restcv.scene.animation.Animation` (or its dict / YAML form):
            camera path and keyframed shapes, evaluated at each frame number. None: static.

    Example:
        >>> import torch_restcv as trc
        >>> r = trc.Renderer(trc.scenes.cornell_box(width=16, height=16), trc.RenderConfig(spp=1))
        >>> r.render_frame().color.shape
        torch.Size([16, 16, 3])
    """

    def __init__(self, scene: Scene, cfg: RenderConfig | dict | None = None, animation=None):
        if cfg is None:
            cfg = RenderConfig()
        elif isinstance(cfg, dict):
            from .config import parse_config

            cfg = parse_config(cfg)
        self.cfg = cfg
        host_allocator.apply(cfg.host_allocator)   # process-wide, once (the frame's buffers stay in the heap)
        self.device = torch.device(cfg.device)
        # Reservoirs kept across frames are stored in this dtype (None: float32), see _store_states.
        self._storage = storage_dtype(cfg.precision)
        self.scene = scene
        self.width = int(cfg.width or scene.camera.width)
        self.height = int(cfg.height or scene.camera.height)
        # Independent copies of the view rendered as row bands of one film (integrators/screen.py).
        self.replicas = int(cfg.replicas)
        md = cfg.max_depth if cfg.max_depth is not None else (scene.max_depth if scene.max_depth is not None else 8)
        self.max_depth = int(md)
        t0 = time.perf_counter()
        geometry = SceneGeometry(scene, self.device)
        materials = MaterialTable(scene.materials, names=scene.material_names, device=self.device)
        emitters = EmitterSampler(geometry.vertices, geometry.emission, geometry.emission_textures)
        intersector = EmbreeIntersector(geometry.vertices, threads=cfg.threads)
        env = None if scene.env_radiance is None else scene.env_radiance.to(self.device, torch.float32)
        self.ctx = RenderContext(geometry=geometry, materials=materials, emitters=emitters,
                                 intersector=intersector, env_radiance=env, device=self.device,
                                 environment=Environment.of_scene(scene, self.device, geometry.vertices),
                                 delta_lights=None if scene.delta_lights is None else
                                 scene.delta_lights.to(self.device, geometry.vertices))
        self.ctx.stages = Stages(cfg.compile, self.ctx.timings)   # bounce stages, eager or compiled
        if scene.media is not None:   # participating media: pt renders them (integrators/volpath.py)
            self.ctx.media = scene.media.on(self.device, scene.shape_id, scene.material_id, scene.materials)
        self.build_seconds = time.perf_counter() - t0
        # The method's integrator, and the state it hands from frame to frame (reservoirs, V-buffers).
        self.integrator = create_integrator(self.ctx, cfg, self.max_depth)
        check_camera(self.integrator, cfg.method, scene.camera, scene.source)
        self.state = None
        self.frame_index = 0
        self._prev_camera: Camera | None = None
        self.camera = scene.camera
        # ---- Animation: camera path, keyframed shapes (static scenes: nothing below is used) -------
        from .scene.animation import parse_animation

        self.animation = parse_animation(animation)
        self._base_camera = scene.camera
        self.ctx_prev: RenderContext | None = None   # last frame's context when shapes moved, else None
        self._moved_tri = None                     # (T,) bool: triangles whose shape moved since last frame
        # ---- What this scene needs: the stages it skips (scene/features.py; cfg.specialize) -------
        from .scene.features import Pipeline, SceneFeatures, specialize_context

        self.features = SceneFeatures.of(scene, self.max_depth, self.animation, cfg.aovs)
        self.pipeline = Pipeline.of(self.features, cfg.method, cfg.specialize, cfg.pt_reuse.shift,
                                    cfg.pt_reuse.near_field_distance)
        specialize_context(self.ctx, self.features, self.pipeline)
        if self.animation is not None and self.animation.objects:
            import numpy as np

            self._pivots = self.animation.pivots(scene)   # also checks the shape names
            self._xf = {s: np.eye(4) for s in self._pivots}   # transforms of the geometry in ctx
            self._shape_id = scene.shape_id.to(self.device)
            self._emissive_shapes = set(scene.shape_id[scene.emission.amax(-1) > 0].unique().tolist())

    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the sequence: next frame is frame 0 again, with no temporal history."""
        self.frame_index = 0
        self._prev_camera = None
        self.state = None
        self.ctx_prev = None
        self._moved_tri = None

    # ---- Read-only views of the integrator and its state (tests, scripts/stress.py) -------------
    # The integrator answers (Integrator.path_reuse / direct_reuse / path_state / direct_state): the
    # Renderer knows no integrator class.
    @property
    def _pt(self):
        """The ReSTIR PT integrator (None for other methods)."""
        return self.integrator.path_reuse()

    @property
    def _di(self):
        """The ReSTIR DI integrator: the method's, or the one adding direct light to ReSTIR PT."""
        return self.integrator.direct_reuse()

    @property
    def _pt_state(self):
        """ReSTIR PT's state when it holds path reservoirs, else None."""
        return self.integrator.path_state(self.state)

    @property
    def _di_state(self):
        """ReSTIR DI's state: the method's, or the one kept beside ReSTIR PT's."""
        return self.integrator.direct_state(self.state)

    def set_camera(self, camera: Camera) -> None:
        """Use ``camera`` from the next frame on (the previous one is kept for motion vectors)."""
        check_camera(self.integrator, self.cfg.method, camera, self.scene.source)
        self.camera = camera

    def render_frame(self, frame: int | None = None) -> Frame:
        """Render the next frame of the sequence (or frame ``frame``, which also moves the sequence)."""
        if not self.cfg.count_kernels:
            return self._frame(frame)
        with KernelCounter() as kernels:   # the whole frame: animation, render, resolve, storage
            out = self._frame(frame)
        out.stats.update(kernels.as_dict())
        return out

    def _frame(self, frame: int | None) -> Frame:
        if frame is not None:
            self.frame_index = int(frame)
        anim_s = self._animate(self.frame_index) if self.animation is not None else None
        counter, batches0 = (SyncCounter(), self.ctx.intersector.stats["batches"]) if self.cfg.count_syncs else (None, 0)
        with counter if counter is not None else contextlib.nullcontext():
            out = self._render(self.frame_index, self.cfg.spp)
        if counter is not None:
            out.stats["syncs"] = {**counter.as_dict(), "embree_batches": self.ctx.intersector.stats["batches"] - batches0}
        # Negative radiance of the CV estimators: clamp (default) or keep, once per finished frame.
        out.color, raw, out.stats["negative"] = resolve_negative(out.color, self.cfg.negative)
        if "color_raw" in self.cfg.aovs:
            out.aovs["color_raw"] = raw
        if self._storage is not None:
            self._store_states()
        if self.state is not None:   # the per-pixel state kept for the next frame (docs/methods.md "Compact reservoirs")
            out.stats["reservoir.bytes_per_pixel"] = state_bytes_per_pixel(self.state, self.width * self.height * self.replicas)
        if anim_s is not None:
            out.stats["time.animate"] = anim_s
            out.stats["time.total"] += anim_s
        self._prev_camera = self.camera
        self.frame_index += 1
        return out

    # ------------------------------------------------------------------------------------------
    def _animate(self, frame: int) -> float:
        """Move the camera and the animated shapes to ``frame``; returns the seconds spent.

        Scene tensors and the BVH are rebuilt only when a shape's transform differs from the last
        rendered frame's. That frame's context is then kept as ``self.ctx_prev`` and passed to the
        integrator (``FrameInputs.prev_ctx``: ReSTIR's temporal passes reproject and shift into it,
        docs/algorithm.md 0), else it is None (same geometry).
        The two Embree scenes are double-buffered (the older one is rebuilt) and share one ``stats``.
        """
        import dataclasses

        import numpy as np

        from .scene.animation import apply_transforms

        t0 = time.perf_counter()
        anim, ctx = self.animation, self.ctx
        if anim.camera is not None:
            self.set_camera(anim.camera_at(frame, self._base_camera))
        if not anim.objects:
            return time.perf_counter() - t0
        xf = anim.transforms_at(frame, self.scene, self._pivots)
        changed = [s for s, m in xf.items() if not np.array_equal(m, self._xf[s])]
        spare = self.ctx_prev.intersector if self.ctx_prev is not None else None
        if not changed:
            self.ctx_prev = None
            self._moved_tri = None
            return time.perf_counter() - t0
        prev = ctx.snapshot()
        v, n = apply_transforms(self.scene, xf)
        geometry = SceneGeometry(dataclasses.replace(self.scene, vertices=v, normals=n), self.device)
        if spare is None:
            spare = EmbreeIntersector(geometry.vertices, threads=self.cfg.threads)
            spare.stats = ctx.intersector.stats
        else:
            spare.build(geometry.vertices)
        ctx.geometry, ctx.intersector = geometry, spare
        if any(s in self._emissive_shapes for s in changed):
            ctx.emitters = EmitterSampler(geometry.vertices, geometry.emission, geometry.emission_textures)
        has_prev = self._prev_camera is not None
        self.ctx_prev = prev if has_prev else None
        self._moved_tri = torch.isin(self._shape_id, torch.tensor(changed, device=self.device)) if has_prev else None
        self._xf = xf
        return time.perf_counter() - t0

    def _render(self, frame: int, spp: int) -> Frame:
        ctx, dev = self.ctx, self.device
        ctx.timings.clear()
        ray_count0, embree_s0 = ctx.intersector.stats["rays"], ctx.intersector.stats["seconds"]
        guards = GuardStats(debug=self.cfg.debug_nonfinite, frame=frame)
        W, H, R = self.width, self.height, self.replicas
        sampler = Sampler(self.cfg.seed, frame, self.cfg.replica_seeds,
                          None if self.cfg.replica_seeds is None else W * H)
        npix = W * H * R
        t_start = time.perf_counter()

        # ---- Primary rays (V-buffer at the pixel centres) ------------------------------------
        t0 = time.perf_counter()
        pixel = torch.arange(npix, device=dev, dtype=torch.int64)
        centre = film_position(pixel, W, H, 0.5)
        o_c, d_c = generate_rays(self.camera, centre, W, H)
        hit_c = ctx.intersector.intersect(o_c, d_c)
        ctx.timed("primary", t0)

        # ---- The method's integrator (state kept across frames) -------------------------------
        t0 = time.perf_counter()
        inputs = FrameInputs(hit=hit_c, o=o_c, d=d_c, camera=self.camera, prev_camera=self._prev_camera,
                             prev_ctx=self.ctx_prev, sampler=sampler, guards=guards, width=W, height=H * R, spp=spp,
                             view_height=H)
        out = self.integrator.render(inputs, self.state)
        self.state = out.state
        if self.integrator.stage is not None:
            ctx.timed(self.integrator.stage, t0)
        color = out.color

        # ---- Auxiliary buffers at the primary hit ---------------------------------------------
        t0 = time.perf_counter()
        aovs = self._aovs(hit_c, d_c)
        for name in REUSE_AOVS:      # the reuse state, as the integrator reported it (config checks the method)
            if name in self.cfg.aovs:
                aovs[name] = self._reuse_aov(name, out.diagnostics, npix).reshape(self._image_shape(1))
        ctx.timed("aovs", t0)

        stats: dict[str, Any] = {f"time.{k}": v for k, v in ctx.timings.items()}
        stats["time.total"] = time.perf_counter() - t_start
        stats["rays"] = ctx.intersector.stats["rays"] - ray_count0
        stats["embree_seconds"] = ctx.intersector.stats["seconds"] - embree_s0
        stats["nonfinite"] = guards.as_dict()
        stats["frame"] = frame
        stats["spp"] = spp
        stats.update(ctx.stages.end_frame())
        stats.update(out.stats)
        return Frame(color=color.view(self._image_shape(3)), aovs=aovs, stats=stats)

    def _reuse_aov(self, name: str, diag: dict, npix: int) -> torch.Tensor:
        """(npix,) float32 image of reuse AOV ``name`` from the integrator's ``FrameOutput.diagnostics``."""
        if name in ("confidence", "weight"):
            return diag[name].to(torch.float32)
        if name == "disocclusion":    # hit pixels whose temporal pass took no history (all of them without one)
            valid, reused = diag["valid"], diag["reused"]
            return (valid if reused is None else valid & ~reused).to(torch.float32)
        return torch.full((npix,), float(diag["centre_weight"]), device=self.device)

    def _image_shape(self, c: int) -> tuple[int, ...]:
        """Shape of a frame's image with ``c`` channels: (H, W, c), or (R, H, W, c) with replicas."""
        return (self.height, self.width, c) if self.replicas == 1 else (self.replicas, self.height, self.width, c)

    def sample_chunks(self, sampler: Sampler, o_c: torch.Tensor, d_c: torch.Tensor, hit_c, spp: int):
        """The primary rays of ``spp`` samples per pixel, in chunks of about 2^20 paths (bounded memory).

        Yields ``(o, d, hit, pixel, sample)`` per chunk of k samples: (k P, 3) rays, their hits and
        (k P,) int64 pixel / sample indices (sample-major). Without jitter the pixel-centre V-buffer
        ``o_c, d_c, hit_c`` (P rays) is repeated; with jitter each sample gets its own sub-pixel ray.
        """
        return sample_chunks(self.ctx, self.camera, self.cfg.jitter, sampler, o_c, d_c, hit_c, spp, self.width,
                             self.height, self.replicas)

    def _store_states(self) -> None:
        """Reduced-precision storage (``RenderConfig.precision``) of the reservoirs kept for the next
        frame: cast on store here, upcast to float32 when the next frame indexes them. V-buffers
        (positions, normals for reconnection), M and integer fields stay float32 / integer."""
        if self.state is not None and hasattr(self.state, "store"):
            self.state = self.state.store(self._storage)

    def _aovs(self, hit, d) -> dict[str, torch.Tensor]:
        ctx, dev, W, H = self.ctx, self.device, self.width, self.height
        wanted = set(self.cfg.aovs)
        out: dict[str, torch.Tensor] = {}
        if not wanted:
            return out
        npix = W * H * self.replicas
        valid = hit.valid
        idx = torch.nonzero(valid).flatten()
        from .accel import Hit

        si = ctx.geometry.interaction(Hit(t=take(hit.t, idx), prim=take(hit.prim, idx), bary=take(hit.bary, idx),
                                          valid=take(valid, idx)))
        if "albedo" in wanted:
            s, t = coordinate_system(si.ns)
            wo = to_local(-take(d, idx), s, t, si.ns)
            alb = torch.zeros(npix, 3, device=dev)
            put_(alb, idx, ctx.materials.at(si).albedo(wo))
            out["albedo"] = alb.view(self._image_shape(3))
        if "normal" in wanted:
            nrm = torch.zeros(npix, 3, device=dev)
            put_(nrm, idx, si.ns)
            out["normal"] = nrm.view(self._image_shape(3))
        if "depth" in wanted:
            dep = torch.zeros(npix, 1, device=dev)
            dep[idx, 0] = si.t
            out["depth"] = dep.view(self._image_shape(1))
        if "motion" in wanted:
            mv = torch.zeros(npix, 2, device=dev)
            prev = self._prev_camera
            cam_moved = prev is not None and prev is not self.camera
            obj_moved = prev is not None and self.ctx_prev is not None and self._moved_tri is not None
            if cam_moved or obj_moved:
                p_prev = si.p
                if obj_moved:  # last frame's position of the same surface point (same triangle, barycentrics)
                    on_obj = self._moved_tri[si.prim]
                    sp = self.ctx_prev.geometry.interaction(Hit(t=si.t, prim=si.prim, bary=hit.bary[idx], valid=None))
                    p_prev = torch.where(on_obj.unsqueeze(-1), sp.p, si.p)
                xy_prev, front = project_to_film(prev, p_prev, W, H)
                if not cam_moved:  # static camera: exactly zero on static geometry
                    front = front & on_obj
                pix = idx
                xy_cur = film_position(pix, W, H, 0.5)
                mv[idx] = torch.where(front.unsqueeze(-1), xy_prev - xy_cur, torch.zeros_like(xy_cur))
            out["motion"] = mv.view(self._image_shape(2))
        return out


def render_reference(scene: Scene, cfg: RenderConfig | dict | None = None, spp: int = 4096,
                     batch_spp: int | None = None, passes: int | None = None, progress: bool = False) -> Frame:
    """Converged path-traced image: the mean of independent ``pt`` passes, same conventions as frames.

    The passes use frame keys 2^30 + i (``Stream.REFERENCE_FRAME``, never used by sequences), so a reference is independent of
    any rendered sequence with the same seed. ``frame.variance`` holds the per-pixel variance of the
    returned mean (from the spread between passes), for statistical tests.

    Args:
        spp: total samples per pixel.
        batch_spp: samples per pass (default: enough for ~2^20 paths per pass, at least 16 passes).
        passes: number of passes instead (``batch_spp = spp // passes``); more passes give a better
            variance estimate for heavy-tailed images.
    """
    from numbers import Integral  # (local: this check is the only user)

    for name, n in (("spp", spp), ("batch_spp", batch_spp), ("passes", passes)):
        if n is not None and (isinstance(n, bool) or not isinstance(n, Integral) or n < 1):
            raise ConfigError(f"render_reference: {name} must be a positive integer, got {n!r}")
    if cfg is None:
        cfg = RenderConfig()
    elif isinstance(cfg, dict):
        from .config import parse_config

        cfg = parse_config(cfg)
    if cfg.replicas != 1:
        raise ConfigError(f"render_reference: replicas must be 1 (got {cfg.replicas}); its passes are the independent estimates")
    cfg = cfg.model_copy(update={"method": "pt"})
    r = Renderer(scene, cfg)
    npix = r.width * r.height
    if passes is not None:
        batch_spp = max(1, spp // max(1, int(passes)))
    if batch_spp is None:
        batch_spp = max(1, min(spp // 16 if spp >= 16 else 1, max(1, (1 << 20) // npix)))
    passes = max(1, -(-spp // batch_spp))
    it = range(passes)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="reference", unit="pass")
    mean = m2 = None
    stats: dict[str, Any] = {}
    t0 = time.perf_counter()
    for i in it:
        f = r._render(int(Stream.REFERENCE_FRAME) + i, batch_spp)
        x = f.color.double()
        if mean is None:
            mean, m2 = x.clone(), torch.zeros_like(x)
            first = f
        else:  # Welford's running mean / sum of squared deviations
            delta = x - mean
            mean += delta / (i + 1)
            m2 += delta * (x - mean)
        for k, v in f.stats.items():
            if k.startswith("time.") or k in ("rays", "embree_seconds"):
                stats[k] = stats.get(k, 0.0) + v
    var_of_mean = (m2 / max(passes - 1, 1) / passes) if passes > 1 else torch.full_like(mean, float("nan"))
    stats.update({"spp": passes * batch_spp, "passes": passes, "time.total": time.perf_counter() - t0})
    return Frame(color=mean.float(), aovs=first.aovs, stats=stats, variance=var_of_mean.float())
