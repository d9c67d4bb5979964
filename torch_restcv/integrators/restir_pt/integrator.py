"""ReSTIR PT (Lin et al. 2022) and ReSTCV over it (ALGORITHM.md 2.1-2.5, 3, 4).

``method: restir_pt`` is CV mode Disable; ``decoupled``, ``stcv``, ``restcv`` and ``const_ratio``
are the CV modes of :class:`~torch_restcv.cv.CVMode` (switches: :func:`~torch_restcv.cv.cv_rules`).
With a CV mode the pixel value is ``Le(x_1) + F + extra``: F is the accumulated colour estimate,
initialised with the candidates' full path-traced estimates and updated by the temporal and
spatial CV passes; the centre weight k follows the variance recursion of
:class:`~torch_restcv.cv.CenterWeight` (reset on the first frame of a sequence).

Per frame: candidate paths from the pixel-centre V-buffer (``candidates``), temporal reuse with
Talbot MIS against the previous frame's reservoirs (``temporal``), then ``spatial_rounds``
rounds of pairwise-MIS spatial reuse (``spatial``). The pixel value is
``Le(x_1) + f(y) W + extra`` (extra: the non-resampled environment / unresampled direct light).
With ``direct`` = ``restcv_di`` / ``restir_di`` (the default, ALGORITHM.md 0) the candidates leave path
lengths <= 2 out entirely (``Le(x_1)`` and ``extra``'s length-2 part are then 0) and the Renderer adds
ReSTIR DI's estimate of them: the two parts partition pt's paths, so their sum stays unbiased.

Parameters (``RenderConfig.pt_reuse``, :class:`~torch_restcv.config.PTReuseSettings`):

================== ========= ==============================================================
name               default   meaning
================== ========= ==============================================================
candidates         1         candidate paths per pixel (M of the fresh reservoir)
direct             auto      length-2 light: restcv_di / restir_di (ReSTIR DI, added by the
                             Renderer), reservoir (resampled here) or unresampled;
                             auto = restcv_di for CV modes, restir_di for restir_pt
shift              hybrid    hybrid, reconnection or random_replay
roughness_threshold 0.2      rc-vertex rule: rough when roughness > this
near_field_distance 0.1      rc-vertex rule: reconnection edge at least this long
jacobian_rejection None      reject shifts with max(J, 1/J) > 1 + this
temporal           true      temporal reuse (Talbot MIS)
history            20        M cap of the previous reservoir, in multiples of M_c
spatial            true      spatial reuse (pairwise MIS)
neighbors          3         spatial neighbours (disk pattern)
radius             20        spatial radius in pixels
pattern            disk      disk (R2 sequence, random start) or four_connected
spatial_rounds     1         spatial rounds per frame
normal_threshold   0.5       rejection: N_i . N_j >= this
depth_threshold    0.1       rejection: |d_i - d_j| < this d_i
center_weight      None      CV centre weight k: None = variance recursion (-> 1.6), else fixed
spatial_update_rounds 1      U: CV-only update rounds (stored differences) after each spatial round
================== ========= ==============================================================
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from ...cv import CenterWeight, CVMode, cv_rules
from ...numerics import GuardStats, finite_or_zero
from ...sampling import Sampler
from ...shift import PrimaryHits, RcRule
from .candidates import generate_candidates
from .reservoir import PathReservoir
from .spatial import neighbor_offsets, spatial_reuse, spatial_update
from .temporal import temporal_reuse
from .vbuffer import primary_albedo, primary_hits

__all__ = ["ReSTIRPT", "PTState", "resolve_direct", "DI_DIRECT"]

DI_DIRECT = ("restcv_di", "restir_di")


def resolve_direct(direct: str, mode: CVMode | str) -> str:
    """Where length-2 light (direct light at the primary hit) comes from, ``auto`` resolved.

    ``auto`` follows ALGORITHM.md 0 (the release's demo graph): the CV modes take it from ReSTIR DI
    with the DI control variate (``restcv_di``), ``restir_pt`` from plain ReSTIR DI. ``reservoir``
    keeps it in the path reservoir (the release's ``useDirectLighting=False``).
    """
    if direct != "auto":
        return direct
    return "restir_di" if CVMode(mode) == CVMode.DISABLE else "restcv_di"



@dataclass
class PTState:
    """What ReSTIR PT keeps across frames: last frame's reservoirs, V-buffer and camera."""

    reservoir: PathReservoir
    prim: PrimaryHits
    camera: object
    center: CenterWeight | None = None   # CV modes: the variance recursion of the centre weight k


class ReSTIRPT:
    """ReSTIR PT integrator. ``settings``: a ``PTReuseSettings`` (or any object with its fields);
    ``mode``: a :class:`~torch_restcv.cv.CVMode` (or its method name)."""

    def __init__(self, ctx, settings, max_depth: int, mode: CVMode | str = CVMode.DISABLE):
        self.ctx = ctx
        self.s = settings
        self.mode = CVMode(mode)
        self.rules = cv_rules(self.mode)
        self.max_depth = 1024 if max_depth < 0 else int(max_depth)
        self.rule = RcRule(settings.shift, settings.roughness_threshold, settings.near_field_distance,
                           settings.jacobian_rejection)
        self._offsets = None
        self.direct = resolve_direct(getattr(settings, "direct", "reservoir"), self.mode)

    def render(self, hit_c, o_c: torch.Tensor, d_c: torch.Tensor, camera, state: PTState | None, sampler: Sampler,
               guards: GuardStats, width: int, height: int) -> tuple[torch.Tensor, PTState, dict]:
        """Render one frame. Returns ((P, 3) colour, state for the next frame, info)."""
        ctx, s = self.ctx, self.s
        timings: dict[str, float] = {}
        pipe = getattr(ctx, "pipeline", None)
        if self.direct in DI_DIRECT and pipe is not None and not pipe.path_reuse:
            # scene.features: max_depth <= 2 with direct light from ReSTIR DI. The path reservoir
            # would hold lengths >= 3 only, which cannot exist: no path reuse at all (exactly 0).
            return torch.zeros(d_c.shape[0], 3, device=d_c.device), state, {"temporal_reused": 0, "timings": timings}
        t0 = time.perf_counter()
        prim = primary_hits(ctx, hit_c, o_c, d_c)
        cand = generate_candidates(ctx, prim, sampler, self.max_depth, self.rule, s.candidates,
                                   "none" if self.direct in DI_DIRECT else self.direct, guards)
        res = cand.reservoir
        timings["candidates"] = time.perf_counter() - t0
        info: dict = {"temporal_reused": 0}
        rules = self.rules if self.rules.output_F else None
        center = None
        if rules is not None:
            n_eff = 4 if s.pattern == "four_connected" else int(s.neighbors)
            center = state.center if (state is not None and state.center is not None) else None
            if center is None:
                center = CenterWeight(0.8 * n_eff, s.history, getattr(s, "center_weight", None), rules.track_variance)
            if not (s.temporal and state is not None):
                center.reset()
            albedo = primary_albedo(ctx, prim)
        if s.temporal and state is not None:
            t0 = time.perf_counter()
            cam_pos = camera.to_world[:3, 3].to(prim.p)
            res, used = temporal_reuse(ctx, res, prim, state.reservoir, state.prim, state.camera, cam_pos, width,
                                       height, sampler, self.rule, s.history, s.normal_threshold, s.depth_threshold,
                                       guards, rules, static=pipe is not None and not pipe.reprojection and state.camera is camera)
            if center is not None:
                center.temporal_pass()
            info["temporal_reused"] = int(used.sum())
            timings["temporal"] = time.perf_counter() - t0
        if s.spatial:
            t0 = time.perf_counter()
            if self._offsets is None:
                self._offsets = neighbor_offsets(device=prim.p.device)
            ks = []
            for r in range(int(s.spatial_rounds)):
                k = center.spatial_pass() if center is not None else 1.0
                res, links = spatial_reuse(ctx, res, prim, width, height, sampler, self.rule, s.neighbors, s.radius,
                                           s.pattern, r, s.normal_threshold, s.depth_threshold, self._offsets, guards,
                                           rules, k, albedo if rules is not None else None)
                ks.append(k)
                if int(s.spatial_rounds) > 1:
                    # Several rounds: normalise confidence by the expected number of valid neighbours
                    # (release: M <- M / (0.8 N)), so that M does not grow geometrically with the rounds.
                    res.M = res.M / (0.8 * max(int(s.neighbors), 1))
                if rules is not None and not rules.decoupled:
                    for _ in range(int(getattr(s, "spatial_update_rounds", 1)) - 1):
                        k = center.spatial_pass()
                        res.F = spatial_update(res.F, links, k if rules.center_k else 1.0)
                        ks.append(k)
            if center is not None:
                info["center_weight"] = ks
            timings["spatial"] = time.perf_counter() - t0
        est = res.F if rules is not None else res.estimate()
        color = finite_or_zero(cand.emitted + est + cand.extra, guards, "restir_pt.color")
        info["timings"] = timings
        return color, PTState(reservoir=res, prim=prim, camera=camera, center=center), info
