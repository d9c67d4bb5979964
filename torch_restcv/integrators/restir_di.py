"""ReSTIR DI (``method: restir_di``) and ReSTIR DI with the DI control variate (``method: restcv_di``).

Direct illumination at the pixel-centre primary hit, with spatio-temporal reservoir reuse
(Bitterli et al. 2020; the unbiased pairwise-MIS variant of Lin et al. 2022 / docs/algorithm.md 5).
**Indirect light is not part of these methods**: a frame holds the emission seen directly plus the
direct light at the primary hit, i.e. the same integral as ``pt`` with ``max_depth = 2`` (and a
``max_depth`` of 0 or 1 gives black / emission only, as there).

Per frame, for every pixel (batched; Python loops only over neighbours). The temporal and spatial
passes are the shared ones of :mod:`~torch_restcv.integrators.passes`; :class:`DIDomain` supplies
what is DI's (the light sample, its identity shift with the area Jacobian, p̂ V as the target,
streaming selection, the M-weighted CV merge):

1. **Initial candidates**: ``light_candidates`` (8) power-proportional light samples (environment
   directions and delta lights too, see below) and one BSDF sample, combined by the balance
   heuristic into RIS with a target p̂ that ignores visibility; then the visibility of the chosen
   candidate is traced (occluded: W = 0), and M = 1.
   BSDF samples of delta lobes (and BSDF rays escaping to a constant environment) cannot be light
   points; they are added directly, unweighted, exactly as ``pt`` does.
2. **Temporal reuse**: the primary hit is reprojected with the previous camera, the previous
   pixel's reservoir is accepted if its normal and depth agree (n.n >= 0.5, |Δd| < 0.1 d), its M is
   capped at ``history`` x M, and the two reservoirs are combined with Talbot (balance) MIS whose
   targets include visibility: V of the previous sample at the current point and V of the current
   sample at the previous point are both traced (the scene is static, so the current BVH is last
   frame's), which keeps the result unbiased.
3. **Spatial reuse**: ``neighbors`` (5) pixels within ``radius`` (30 px) from an R2 disk sequence
   with a random per-pixel start, the same rejection, pairwise MIS against the canonical sample,
   both cross visibilities traced.
4. **Shading** with the true BSDF: ``L = Le + W f(y) Le(y) G`` (the selected sample is visible).

Environment maps (a samplable ``envmap``; ``environment_candidates``) are light samples like the
area emitters: a light candidate is an environment direction with ``pt``'s NEE probability p_env
(1/2, or 1 without area emitters; ``Environment.sample``, density p_env p_env(w) in solid angle) and
an emitter point otherwise (density (1 - p_env) p_area), and a BSDF candidate of a non-delta lobe
that escapes is an environment candidate, resampled with the same balance heuristic
``(K + 1) p̂ / (K p_light + p_bsdf)`` instead of being added unresampled. The reservoir stores a
direction as ``tri = ENV_TRI`` and ``dir`` (:mod:`.di.shading`); at another pixel (temporal,
spatial, pairwise MIS, the CV's cross terms) its target is ``p̂(f(x', w) Le(w))`` with the same w
(Jacobian 1 in solid angle, also under animated meshes) and its visibility a ray towards w without
end. Measured with ``scripts/di_environment.py`` (64 x 64, sky with a bright sun + one area light,
relMSE per frame against ``pt`` at max_depth 2): restir_di 0.060 instead of 3.74 with the sky by BSDF
sampling alone (restcv_di 0.029 instead of 3.74) at 1.23x (1.16x) the frame time, i.e. 51x (112x)
lower relMSE at equal time; with the sky alone 0.057 (restcv_di 0.025) instead of 4.07 at 2.7x the
frame time (there the BSDF-only variant has no light candidate at all). Scenes without a
samplable environment (none, or ``constant``) keep the two-field payload and never enter this code.

Delta lights (point / spot / directional; ``delta_candidates``) are light samples too: a light
candidate is a delta light with probability p_delta (1/2 beside area emitters or environment
candidates, whose densities are then scaled by 1 - p_delta; 1 when they are the only lights), the
light k chosen among them proportionally to power (``DeltaLights.power``), a discrete density
p_delta P(k) with no MIS partner (a BSDF sample never reaches a delta light: its BSDF density is 0,
the candidate's weight ``(K + 1) p̂ / (K p_delta P(k))``). The reservoir stores the light index
(``tri = DELTA_TRI`` and ``light``, :mod:`.di.shading`); at another pixel its target is
``p̂(f(x', w_k) Li_k(x'))`` with that light's own geometry (1/d^2 and the spot's falloff, or a
direction), the Jacobian is 1 (the sample space is the discrete light choice, also under animated
meshes), and its visibility the segment to the light (a ray without end for a directional light).
In ``restcv_di`` the proxy integral of F then includes the delta part, ``Σ_k B̂_d(w_k) Li_k V``,
estimated by the same steps. Measured with ``scripts/di_delta.py`` (64 x 64, relMSE per frame against
``pt`` at max_depth 2): with eight point lights of powers a factor 2 apart and a dim area light,
restir_di 0.038 instead of 0.68 with one unresampled delta-light sample per pixel (restcv_di 0.043
instead of 0.68) at 1.14x (1.12x) the frame time, i.e. 15x lower relMSE at equal time; with a
point, a spot, a directional and an area light 0.038 (restcv_di 0.036) instead of 0.37 at 1.13x
(1.15x). With ``delta_candidates`` off, one delta-light NEE sample per pixel (``pt``'s,
:meth:`ReSTIRDI._delta_direct`) is added to the frame beside the reservoirs' estimate, unresampled;
scenes without delta lights keep the payload without ``light`` and never enter this code.

``restcv_di`` adds the DI control variate (supplement section 2.2, docs/algorithm.md 5): every
reservoir carries F, an estimate of the proxy integral ∫ B̂_d G V Le (B̂_d the albedo-normalised
diffuse proxy lobe, full-spectrum Le), built from the final selected candidate only:

* initial ``F = W g(y)``;
* temporal ``F ← [M_p (F_p − W_p g_p(y_p) + m_p W_p V g_i(y_p) + m_c W_c g_i(y_c)) + M_c F_c] / (M_p + M_c)``
  (the previous residual plus a two-sample Talbot estimate of the current integral);
* spatial ``F ← [Σ_j M_j (F_j + D̂_ij) + c M_i F_i] / (Σ_j M_j + c M_i)`` with the pairwise
  difference estimator ``D̂_ij = m_j W_j (V_i g_i(y_j) − g_j(y_j)) + m̄_ij W_i (g_i(y_i) − V_j g_j(y_i))``
  and the centre weight c of supplement eq. (7) for 0.8 x ``neighbors``;
* shading ``L = Le + ρ mix (F − W g(y)) + W f(y) Le(y) G``: ⟨D⟩ = ⟨Ḋ⟩ + ⟨D − Ḋ⟩ with
  Ḋ = (ρ / ρ̂) B̂_d V Le, ρ̂ = 1 / mix (the lobes are albedo-normalised). Every step has expectation
  equal to the proxy integral, so ``restcv_di`` is unbiased too; on Lambertian surfaces the
  residual vanishes and the pixel is ρ F, averaged over about 20 frames and 6 pixels.

Where we differ from the release (docs/algorithm.md 0: "where the release is biased, do better"):

* the visibility of the current sample at the previous frame's point is traced (the release assumes
  1); the geometry is static, so the current BVH is exact for the previous frame;
* reprojection takes the pixel containing the reprojected hit (no U[0,1)^2 jitter), so a static
  camera reuses exactly its own pixel;
* spatial reuse sums the confidences of all accepted neighbours (M = M_i + Σ_j M_j, empty ones
  included, so that M depends on geometry only); the next temporal cap bounds it;
* the CV coefficient is the paper's (ρ / ρ̂) B̂_d (diffuse lobe only, eq. 12), not the release's ρ
  times the full lerp; ρ = ``bsdf.albedo(wo)``, and CV is off (coefficient 0) on delta-only BSDFs.
* 8 light candidates instead of the release's 32 (which its light tiles make cheap on a GPU): here a
  candidate costs about as much as everything else per pixel, while the reuse makes the frame's error
  nearly independent of their number. Measured with ``scripts/di_candidates.py`` (64 x 64, 8 sequences
  of 10 frames, static camera; relMSE per frame against ``pt`` at max_depth 2; CPU time): 8 instead of
  32 gives +2 % relMSE at 0.63 x the frame time in the Cornell box (diffuse and glossy) and in
  veach-mis (15,360 emissive triangles), i.e. 0.64 - 0.66 x the relMSE at equal time.

Variance. With one light colour and the luminance target, ``W f Le G`` of a diffuse pixel only
carries the noise of the RIS normalisation, which ReSTIR already averages over the history; the
CV then gains little (its temporal step gives the fresh sample about twice the weight of ReSTIR's
implicit average, and the spatial difference estimators add the variance of g_i - g_j). Its gain
is on *colour* noise: with differently coloured lights the single selected sample makes one-sample
DI as noisy as path tracing, while F accumulates the full-spectrum light (about 4-7x lower relMSE
in ``tests/test_restir_di.py``).

Frame statistics: ``time.di.*`` per stage, ``di.temporal_reused`` (fraction of hit pixels whose
history was accepted) and ``di.spatial_neighbors`` (accepted neighbours per hit pixel).

Parameters (``RenderConfig.di``):

======================  =========  ====================================================================
name                    default    meaning
======================  =========  ====================================================================
light_candidates        8          light samples per pixel in the initial RIS (the release: 32, see above)
bsdf_candidate          True       add one BSDF sample to the initial RIS
environment_candidates  True       environment directions as candidates (samplable envmap only; False:
                                   the sky by BSDF sampling alone, unresampled)
delta_candidates        True       delta lights as candidates (False: one unresampled NEE sample per pixel)
target                  auto       p̂: ``luminance`` of f Le G, or the paper's scalar ``proxy``; ``auto``:
                                   proxy with the control variate (``restcv_di``), luminance without
temporal                True       temporal reuse
spatial                 True       spatial reuse
history                 20         temporal M cap, in multiples of the current M
neighbors               5          spatial neighbours
radius                  30         spatial radius in pixels
pattern                 disk       neighbours: ``disk`` (R2 sequence, random start), ``four_connected``
                                   or ``reciprocal`` (XOR-mask pairs, shifts shared by both ends)
normal_threshold        0.5        rejection: minimum n_i . n_j
depth_threshold         0.1        rejection: maximum relative depth difference
center_weight           None       ``restcv_di`` centre weight c (None: eq. 7)
======================  =========  ====================================================================
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import torch

from ..accel import offset_ray_origin
from ..accel.ops import intersect
from ..config import DISettings
from ..cv import center_weight_closed_form
from ..numerics import GuardStats, finite_or_zero, finite_rows, safe_div, saturate_f32
from ..reservoir import Reservoir, clean_weight, contribution_weight, finalize_gris, finalize_ris, resample, select_candidate, \
    select_rows, update, update_rows_
from ..sampling import Dim, Sampler, to_world
from ..sampling.delta_lights import DIRECTIONAL
from ..sampling.lights import AliasTable
from .passes import CVMerge, Shifted, history_roulette, merge_terms, nominal_neighbors, pair_weights, spatial_pass, \
    swapped_ends, temporal_mis, temporal_pass
from .screen import disk_offsets
from .base import FrameInputs, FrameOutput, Integrator, register_integrator
from ..tracing.bounce import Vertex, delta_light_value, env_select_prob, sample_delta_light, shadow_test
from ..tracing.surface import SurfaceInteraction
from .di.shading import DELTA_TRI, ENV_TRI, DIShading, LightTable, evaluate, evaluate_visible, visibility
from .vbuffer import CompactVBuffer
from ..sampling.environment import split_light_choice
from ..vecmath import dot, max_component, put_, take, unit

__all__ = ["ReSTIRDI", "DIState", "DIDomain"]


@dataclass
class DIState:
    """What a DI sequence keeps between frames (owned by the Renderer).

    Attributes:
        reservoir: final reservoirs of the last frame (N = width x height).
        surface: the last frame's V-buffer shading data (its ``wo`` uses that frame's camera), or None where
            ``compact`` holds it (``di.compact_vbuffer``).
        compact: the last frame's V-buffer as triangle and barycentrics, shaded again by :meth:`previous`.
    """

    reservoir: Reservoir
    surface: Optional[DIShading]
    compact: Optional[CompactVBuffer] = None

    def previous(self, ctx, camera, width: int, view_height: int) -> DIShading:
        """The last frame's V-buffer shading: kept, or shaded again from :attr:`compact` in the scene ``ctx``
        that rendered it (last frame's when shapes moved), seen by its ``camera`` (the same functions of the
        same inputs: bit for bit the kept one, but for the ray distance ``t``, which no pass reads)."""
        if self.surface is not None:
            return self.surface
        o, d, hit, primary = self.compact.interaction(ctx, camera, width, view_height)
        return DIShading.from_hits(ctx, hit, o, d, primary)

    def pixels(self) -> int:
        return len(self.surface) if self.surface is not None else len(self.compact)

    def store(self, dtype) -> "DIState":
        """This state with its reservoir in reduced-precision storage (``Reservoir.store``)."""
        self.reservoir = self.reservoir.store(dtype)
        return self


def _y_empty(n: int, device, directions: bool = False, delta: bool = False) -> dict:
    """n empty light samples (``tri`` -1); ``directions``: with the environment field ``dir`` (n, 3);
    ``delta``: with the delta-light field ``light`` (n,) int64 (0 where the sample is no delta light)."""
    y = {"tri": torch.full((n,), -1, dtype=torch.int64, device=device), "bary": torch.zeros(n, 2, device=device)}
    if directions:
        y["dir"] = torch.zeros(n, 3, device=device)
    if delta:
        y["light"] = torch.zeros(n, dtype=torch.int64, device=device)
    return y


def delta_select_prob(ctx, enabled: bool, p_env: float) -> float:
    """Probability with which a DI light candidate is a delta light: 0 when not ``enabled`` or without
    delta lights, 1 when they are the only light candidates (no area emitter, no environment candidate:
    ``p_env`` 0), else 1/2 (the other half goes to the area emitters / environment as without delta
    lights)."""
    dl = ctx.delta_lights
    if not enabled or dl is None or len(dl) == 0:
        return 0.0
    return 0.5 if ctx.emitters.num_emitters > 0 or p_env > 0 else 1.0


@register_integrator("restir_di", "restcv_di")
class ReSTIRDI(Integrator):
    """Spatio-temporal reservoir reuse for direct light (see the module docstring).

    Args:
        ctx: the scene's :class:`~torch_restcv.integrators.RenderContext`.
        settings: ``RenderConfig.di`` (:class:`~torch_restcv.config.DISettings`; None: its defaults).
        control_variate: ``restcv_di`` (True) or ``restir_di`` (False).
        max_depth: Mitsuba's max_depth; 0 black, 1 emission only, anything else direct light.
    """

    stage = "di"

    def direct_reuse(self):
        return self

    def direct_state(self, state):
        return state

    def __init__(self, ctx, settings: Optional[DISettings] = None, control_variate: bool = False, max_depth: int = 2,
                 compact_vbuffer: Optional[bool] = None):
        self.ctx = ctx
        self.opt = settings if settings is not None else DISettings()
        self.cv = bool(control_variate)
        # The kept V-buffer as 12 B per pixel (DIState.compact); None: di.compact_vbuffer.
        self.compact_vbuffer = bool(self.opt.compact_vbuffer if compact_vbuffer is None else compact_vbuffer)
        # The CV's F estimates the integral of g (diffuse proxy lobe x G x Le) with the reservoir's
        # samples, i.e. W g(y) = w_sum g(y) / p̂(y): unbounded where p̂ is a narrow glossy lobe and g is
        # not (Beckmann alpha 0.07: p̂ down to 1e-20 under g ~ 0.1). The proxy target contains g's lobe,
        # so g / p̂ stays bounded; `auto` takes it with the CV (the luminance target left restcv_di 2x too
        # bright on glossy-adjacent pixels of random scene 2, |z| 6.8 at 1024 sequences), luminance without.
        self.target = self.opt.target if self.opt.target != "auto" else ("proxy" if self.cv else "luminance")
        self.max_depth = int(max_depth)
        self.table = disk_offsets(8192, ctx.device)
        self._light_tables: list[LightTable] = []
        # Environment candidates: the probability p_env of a light candidate being an environment
        # direction (``pt``'s NEE mixture); 0 without a samplable environment (nothing of it runs).
        self.p_env = env_select_prob(ctx, bool(self.opt.environment_candidates))
        self.env = ctx.environment if self.p_env > 0 else None
        # Delta candidates: the probability p_delta of a light candidate being a delta light, chosen
        # among them proportionally to power (0 without delta lights: the payload has no "light").
        self.p_delta = delta_select_prob(ctx, bool(self.opt.delta_candidates), self.p_env)
        self.delta = ctx.delta_lights if self.p_delta > 0 else None
        if self.delta is not None:
            power = self.delta.power()
            self.delta_choice = AliasTable(power if float(power.sum()) > 0 else torch.ones_like(power))
        # Samples whose visibility may be a ray without end (environment directions, directional lights):
        # without them the shadow rays are one segment batch.
        self._far = self.env is not None or (self.delta is not None and bool((self.delta.kind == DIRECTIONAL).any()))
        c = self.opt.center_weight
        # Centre weight of the spatial CV merge: supplement eq. (7) with N = 0.8 x neighbours.
        self.c = float(c) if c is not None else center_weight_closed_form(max(0.8 * nominal_neighbors(self.opt), 0.0))[0]

    @classmethod
    def from_config(cls, method, ctx, cfg, max_depth):
        return cls(ctx, cfg.di, control_variate=method == "restcv_di", max_depth=max_depth)

    # ------------------------------------------------------------------------------------------
    def lights_for(self, geometry) -> LightTable:
        """The :class:`LightTable` of ``geometry`` (cached for the current and the previous geometry)."""
        for t in self._light_tables:
            if t.geometry is geometry:
                return t
        t = LightTable(geometry, self.env, self.delta)
        self._light_tables = [t] + self._light_tables[:1]
        return t

    @property
    def lights(self) -> LightTable:
        """Light table of the current geometry."""
        return self.lights_for(self.ctx.geometry)

    def render(self, frame: FrameInputs, state: Optional[DIState]) -> FrameOutput:
        """One frame at the pixel-centre V-buffer ``frame.hit`` (N = width x height rays, unit
        directions ``frame.d``). No temporal reuse without ``frame.prev_camera`` or ``state``.

        Returns:
            ``FrameOutput(color (N, 3), new DIState, stats)``; stats hold ``di.temporal_reused`` and
            ``di.spatial_neighbors`` (fractions of hit pixels, accepted neighbours per hit pixel) and
            ``di.spatial_shifts`` (light samples shifted to another pixel: 2 per accepted pair, 2 per
            edge with ``pattern: reciprocal``).
        """
        hit, d, sampler, guards = frame.hit, frame.d, frame.sampler, frame.guards
        width, height = frame.width, frame.height
        ctx = self.ctx
        t0 = time.perf_counter()
        surf = DIShading.from_hits(ctx, hit, frame.o, d, frame.primary)
        n = len(surf)
        pix = torch.arange(n, device=d.device, dtype=torch.int64)
        key0 = sampler.key(pix, 0)
        color = surf.emission.clone()
        if ctx.environment is not None:
            color = torch.where(hit.valid[:, None], color, ctx.environment.eval(d.to(torch.float32)).to(color.dtype))
        ctx.timed("di.surface", t0)
        info: dict = {}
        if self.max_depth in (0, 1):
            if self.max_depth == 0:
                color = torch.zeros_like(color)
            res = Reservoir.empty(self._y_empty(n, d.device))
            return FrameOutput(color, self._state(res, surf), info)

        # ---- Initial candidates (RIS) and their visibility ------------------------------------
        t0 = time.perf_counter()
        res, L_direct = self._initial(surf, pix, key0, sampler, guards)
        color = color + L_direct
        ctx.timed("di.initial", t0)
        if self.delta is None and ctx.delta_lights is not None:   # unresampled delta lights
            t0 = time.perf_counter()
            color = color + self._delta_direct(surf, key0, guards)
            ctx.timed("di.delta_lights", t0)

        # ---- Temporal reuse --------------------------------------------------------------------
        used = None
        if self.opt.temporal and state is not None and frame.prev_camera is not None:
            t0 = time.perf_counter()
            res, frac, used = self._temporal(surf, res, state, frame, key0)
            info["di.temporal_reused"] = frac
            ctx.timed("di.temporal", t0)

        # ---- Spatial reuse ---------------------------------------------------------------------
        if self.opt.spatial and self.opt.neighbors > 0:
            t0 = time.perf_counter()
            res, nv = self._spatial(surf, res, sampler, key0, width, height, guards, frame.view_height, info)
            info["di.spatial_neighbors"] = nv
            ctx.timed("di.spatial", t0)

        # ---- Shading with the true BSDF ------------------------------------------------------
        t0 = time.perf_counter()
        ev = ctx.stages.di_evaluate(surf, res.y, self.lights, self.target, need_g=self.cv)
        L = res.W[:, None] * ev.c
        if self.cv:
            L = L + surf.cv_scale * (res.F - res.W[:, None] * ev.g)
        color = color + finite_or_zero(L, guards, "di.shade")
        ctx.timed("di.shade", t0)
        diag = {"confidence": res.M, "weight": res.W, "valid": surf.valid, "reused": used,
                "centre_weight": (float(self.c) if self.opt.spatial else 1.0) if self.cv else None}
        return FrameOutput(color, self._state(res, surf), info, diag)

    def _state(self, res: Reservoir, surf: DIShading) -> DIState:
        """What the next frame keeps: the reservoirs and the V-buffer shading, or its 12-B form."""
        if self.compact_vbuffer:
            return DIState(res, None, CompactVBuffer.encode(surf.hits))
        return DIState(res, surf)

    # ------------------------------------------------------------------------------------------
    def _initial(self, surf: DIShading, pix, key0, sampler: Sampler, guards: GuardStats):
        """Initial RIS over light + BSDF candidates, then the chosen candidate's visibility.

        Only pixels whose BSDF has a non-delta lobe (``surf.smooth``, the "live" rows) can have p̂ > 0:
        the RIS runs over those rows alone and the others keep an empty reservoir (W = 0, M = 1).
        Eager, the live rows are compacted and the stage timings are ``di.light_candidates``,
        ``di.bsdf_candidate``, ``di.ris`` and ``di.initial_visibility``; with compiled stages the whole pass is
        the one fixed-shape graph ``di_initial`` (:func:`initial_reservoirs`, the other rows masked), timed as
        ``di.initial`` only.
        """
        ctx, opt = self.ctx, self.opt
        n, dev = len(surf), pix.device
        K = int(opt.light_candidates) if ctx.emitters.num_emitters > 0 or self.p_env > 0 or self.p_delta > 0 else 0
        nB = 1 if opt.bsdf_candidate else 0
        if ctx.stages.on and n > 1 and K + nB > 0:
            keys = sampler.key(pix[:, None], torch.arange(K, device=dev)[None, :]).reshape(-1) if K > 0 else None
            res, L_direct, caught = ctx.stages.di_initial(ctx, self, surf, key0, keys, self.lights, nB,
                                                          per_surface=max(K, 1))
            guards.book(caught)
            return res, L_direct
        L_direct = torch.zeros(n, 3, device=dev)
        empty = Reservoir.empty(self._y_empty(n, dev), M=1.0)
        live = torch.nonzero(surf.smooth).flatten()
        sl = surf[live]
        ys, ws, ps = [], [], []

        t0 = time.perf_counter()
        if K > 0:
            y, w, p = self._light_candidates(sl, live, K, nB, sampler)
            ys.append(y)
            ws.append(w)
            ps.append(p)
        ctx.timed("di.light_candidates", t0)

        # One BSDF candidate; delta lobes (and, without environment candidates, escaped rays) are
        # added directly (no reservoir).
        t0 = time.perf_counter()
        if nB:
            yb, L_direct = bsdf_candidate(ctx, self, surf, key0, guards)
            yb = {k: take(v, live) for k, v in yb.items()}
            ev = ctx.stages.di_evaluate(sl, yb, self.lights, self.target, need_g=False)
            _add_bsdf_candidate(self, yb, ev, K, nB, ys, ws, ps)
        ctx.timed("di.bsdf_candidate", t0)
        if not ws or live.numel() == 0:
            return empty, L_direct

        t0 = time.perf_counter()
        u_sel = Sampler.uniform(key0[live], 0, Dim.RESERVOIR, 1)[:, 0]
        res = _initial_pick(ys, ws, ps, u_sel, K + nB, guards)
        ctx.timed("di.ris", t0)

        # Visibility of the chosen candidate: occluded -> W = 0 (and p̂ V = 0).
        t0 = time.perf_counter()
        ev = ctx.stages.di_evaluate(sl, res.y, self.lights, self.target, need_g=self.cv)
        vis = visibility(ctx.intersector, sl, ev, res.W > 0, ctx.timings, directions=self._far)
        res = _visible_only(res, vis, ev, self.cv, guards)
        res = empty.scatter(live, res)
        ctx.timed("di.initial_visibility", t0)
        return res, L_direct

    def _delta_direct(self, surf: DIShading, key0, guards: GuardStats) -> torch.Tensor:
        """(N, 3) direct light from the delta lights at the primary hits, not resampled.

        One :func:`~torch_restcv.tracing.bounce.sample_delta_light` sample per pixel, exactly as
        ``pt`` takes it at x_1 (RNG slot ``Dim.EXTRA5`` of vertex 0 of the pixel's key, which no other
        DI stage uses): f Li / p_select with its shadow ray, MIS weight 1 (BSDF samples never reach a
        delta light). Only with ``delta_candidates`` off: it is an unbiased estimate of the delta part
        of the direct light on its own; the reservoirs (and ``restcv_di``'s control variate, whose proxy
        integral then covers the area lights and an environment map only) estimate the rest, so the
        sum stays unbiased.
        """
        ctx = self.ctx
        out = torch.zeros(len(surf), 3, device=surf.p.device)
        live = torch.nonzero(surf.smooth).flatten()
        if live.numel() == 0:
            return out
        sl = surf[live]
        si = SurfaceInteraction(p=sl.p, ng=sl.ng, ns=sl.ns, uv=sl.uv, t=sl.depth, prim=sl.prim, material=sl.material,
                                emission=sl.emission)
        v = Vertex(si=si, s=sl.s, t=sl.t, wo=sl.wo, bsdf=sl.bsdf)
        es = sample_delta_light(ctx, v, key0[live], 0)
        t1 = time.perf_counter()
        vis = shadow_test(ctx, sl.p, sl.ng, es.ls.p, es.ls.n, es.ok)
        ctx.timed("di.shadow", t1)
        out[live] = finite_or_zero(delta_light_value(es, vis), guards, "di.delta_lights")
        return out

    def _y_empty(self, n: int, device) -> dict:
        """n empty light samples in this integrator's payload layout (``dir`` with environment candidates,
        ``light`` with delta candidates)."""
        return _y_empty(n, device, directions=self.env is not None, delta=self.delta is not None)

    def _sample_lights(self, u: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """Light samples from uniforms ``u`` (R, 3) and their density under the light mixture (R,).

        With delta candidates, u0 < p_delta picks a delta light k proportionally to power (discrete
        density p_delta P(k)); the rest of u0, rescaled, drives the mixture below with densities
        scaled by 1 - p_delta. Without environment candidates: a power-proportional emitter point
        (area density). With them, ``pt``'s NEE mixture: u0 < p_env picks an environment direction
        (``Environment.sample_direction``, density p_env p_env(w) in solid angle), else an emitter
        point (density (1 - p_env) p_area).
        """
        if self.p_delta <= 0:
            return self._sample_area_env(u)
        pick, u_delta, u_rest = split_light_choice(u[:, 0], self.p_delta)
        k = self.delta_choice.sample(u_delta)
        p_k = self.p_delta * self.delta_choice.pmf.index_select(0, k)
        delta_tri = torch.full(pick.shape, DELTA_TRI, dtype=torch.int64, device=u.device)
        if self.p_delta >= 1:
            y = self._y_empty(u.shape[0], u.device)
            y["tri"], y["light"] = delta_tri, k
            return y, p_k
        y, pdf = self._sample_area_env(torch.stack([u_rest, u[:, 1], u[:, 2]], -1))
        y["tri"] = torch.where(pick, delta_tri, y["tri"])
        y["light"] = torch.where(pick, k, torch.zeros_like(k))
        if "dir" in y:
            y["dir"] = torch.where(pick[:, None], torch.zeros_like(y["dir"]), y["dir"])
        return y, torch.where(pick, p_k, (1.0 - self.p_delta) * pdf)

    def _sample_area_env(self, u: torch.Tensor) -> tuple[dict, torch.Tensor]:
        """:meth:`_sample_lights` without delta lights: emitter points and environment directions."""
        ctx, p_env = self.ctx, self.p_env
        if p_env <= 0:
            tri, bary = ctx.emitters.point(u[:, 0], u[:, 1:3])
            return {"tri": tri, "bary": bary}, ctx.emitters.pdf_area(tri, bary)
        pick, u_env, u_area = split_light_choice(u[:, 0], p_env)
        d, pdf_env = self.env.sample_direction(torch.stack([u_env, u[:, 1], u[:, 2]], -1))   # Le: in evaluate
        p_dir = p_env * pdf_env
        env_tri = torch.full(pick.shape, ENV_TRI, dtype=torch.int64, device=u.device)
        if p_env >= 1:
            return {"tri": env_tri, "bary": torch.zeros_like(u[:, 1:3]), "dir": d}, p_dir
        tri, bary = ctx.emitters.point(u_area, u[:, 1:3])
        y = {"tri": torch.where(pick, env_tri, tri), "bary": bary,
             "dir": torch.where(pick[:, None], d, torch.zeros_like(d))}
        return y, torch.where(pick, p_dir, (1.0 - p_env) * ctx.emitters.pdf_area(tri, bary))

    def _light_pdf(self, y: dict) -> torch.Tensor:
        """(R,) density of samples ``y`` under :meth:`_sample_lights` (area measure for emitter points,
        solid angle for environment directions, discrete for delta lights, 0 for no sample)."""
        tri = y["tri"]
        pdf = self.ctx.emitters.pdf_area(tri.clamp_min(0), y["bary"]) * (tri >= 0)
        if self.p_env > 0:
            p_dir = self.p_env * self.env.pdf(y["dir"])
            pdf = torch.where(tri == ENV_TRI, p_dir, (1.0 - self.p_env) * pdf)
        if self.p_delta <= 0:
            return pdf
        p_k = self.p_delta * self.delta_choice.pmf.index_select(0, y["light"].clamp_min(0))
        return torch.where(tri == DELTA_TRI, p_k, (1.0 - self.p_delta) * pdf)

    def _light_candidates(self, sl: DIShading, live, K: int, nB: int, sampler: Sampler):
        """``K`` light candidates (:meth:`_sample_lights`) for each live pixel and their RIS weights.

        Keys of samples k = 0 .. K-1 of each pixel; the surface data of a pixel is broadcast over its
        candidates (:func:`evaluate` with ``per_surface = K``). The balance-heuristic weight of a
        candidate with target p̂ is ``(K + nB) p̂ / (K p_light + nB p_bsdf)`` (densities in area measure
        for emitter points, in solid angle for environment directions).

        Returns:
            ``(y, w, p̂)``: payload ``{"tri": (L, K), "bary": (L, K, 2)}`` (and ``"dir": (L, K, 3)`` with
            environment candidates), weights and targets (L, K), for the L = ``len(sl)`` pixels ``live``.
        """
        dev = live.device
        nl = live.numel()
        keys = sampler.key(live[:, None], torch.arange(K, device=dev)[None, :]).reshape(-1)   # (L K,) pixel-major
        y, w, p_hat = light_candidates(self, keys, sl, self.lights, nB, per_surface=K)
        return {k: v.view(nl, K, *v.shape[1:]) for k, v in y.items()}, w.view(nl, K), p_hat.view(nl, K)

    # ------------------------------------------------------------------------------------------
    def _cross_at(self, surfaces: DIShading, dst: torch.Tensor, y: dict, src, rows: torch.Tensor, ctx=None,
                  visible: bool = True):
        """The reuse passes' cross evaluation: the samples ``y`` (the rows ``src`` (m,) of a payload table, or its m
        rows where ``src`` is None) at the rows ``dst`` (m,) of ``surfaces``, in the scene of ``ctx`` (default: this
        frame's), at the pairs ``rows`` only (``nonzero(W > 0)``: those whose sample is not empty): ``(g (m, 3),
        p̂ V (m,))``, zero at the other pairs (an empty sample's visibility is not traced, so its p̂ V is 0; g is
        only ever used multiplied by that pair's W = 0), and ``(g, None)`` without ``visible`` (the CV integrand
        alone).

        Only the pairs ``rows`` are evaluated (their share is anything from 1 % to 75 % of the pairs: a masked
        pair would cost a whole evaluation), and their results scattered back. Compiled (``ctx.stages.on``), the
        ``di_evaluate_rows`` stage gathers the rows inside its graph (:func:`~.di.shading.evaluate_rows`); eager,
        :meth:`DIShading.shading_rows` gathers them packed and the evaluation traces the shadow rays."""
        ctx = self.ctx if ctx is None else ctx
        st, m, dev = self.ctx.stages, dst.numel(), dst.device
        lights = self.lights_for(ctx.geometry)
        g, pv = torch.zeros(m, 3, device=dev), (torch.zeros(m, device=dev) if visible else None)
        if rows.numel() == 0:
            return g, pv
        src_rows = rows if src is None else take(src, rows)
        if st.on:
            g_r, pv_r = st.di_evaluate_rows(ctx, take(dst, rows), surfaces, y, src_rows, lights, self.target,
                                            self.cv, self._far, visible)
        else:
            ys = {k: take(v, src_rows) for k, v in y.items()}
            surf = surfaces.shading_rows(take(dst, rows))
            if visible:   # (the shadow rays' seconds go to this frame's di.shadow)
                ev, pv_r = evaluate_visible(ctx, surf, ys, lights, self.target, self.cv,
                                            torch.ones(rows.numel(), dtype=torch.bool, device=dev), self._far,
                                            timings=self.ctx.timings)
                g_r = ev.g
            else:
                g_r = st.di_evaluate(surf, ys, lights, self.target).g
        put_(g, rows, g_r)
        if visible:
            put_(pv, rows, pv_r)
        return g, pv

    def _temporal(self, surf: DIShading, res: Reservoir, state: DIState, frame: FrameInputs, key0):
        """Talbot-MIS temporal reuse of each pixel's fresh reservoir with its reprojected predecessor
        (:func:`~.passes.temporal_pass` over :class:`DIDomain`). Returns (reservoirs, fraction of hit
        pixels whose history was accepted, (N,) bool accepted or None)."""
        if state.pixels() != len(surf):
            return res, 0.0, None
        t0 = time.perf_counter()
        prev = state.previous(frame.prev_ctx if frame.prev_ctx is not None else self.ctx, frame.prev_camera,
                              frame.width, frame.view_height or frame.height)
        if state.surface is None:
            self.ctx.timed("di.previous_surface", t0)
        dom = DIDomain(self, surf, frame.guards, key0, prev_vbuf=prev, prev_ctx=frame.prev_ctx)
        out, ok, count = temporal_pass(dom, res, surf, state.reservoir, prev, frame.camera, frame.prev_camera,
                                       frame.prev_ctx, frame.width, frame.height, frame.view_height,
                                       depth_from_camera=True)
        if count == 0:
            return res, 0.0, ok
        return out, float(count) / max(1, int(surf.valid.sum())), ok

    def _spatial(self, surf: DIShading, res: Reservoir, sampler: Sampler, key0, width, height, guards: GuardStats,
                 view_height=None, info: Optional[dict] = None):
        """Pairwise-MIS spatial reuse from the ``pattern``'s neighbours (:func:`~.passes.spatial_pass` over
        :class:`DIDomain`), with the DI control variate's merge in ``restcv_di``. Returns (reservoirs,
        accepted neighbours per hit pixel); ``info`` (the frame's stats) gets ``di.spatial_shifts``."""
        dom = DIDomain(self, surf, guards, key0, sampler=sampler)
        u_start = Sampler.uniform(key0, 0, Dim.EXTRA0, 1)[:, 0]
        merge = None
        if self.cv:   # neighbours weighted by M_j, no ratio, centre weight c of [S] eq. (7) (docs/algorithm.md 5)
            merge = CVMerge(len(surf), surf.p.device, guards, "di.cv_spatial", weighted=True,
                            out_site="di.cv_spatial_out")
        out, n_valid = spatial_pass(dom, res, surf, width, height, u_start, self.table, view_height, merge, self.c)
        if info is not None:
            info["di.spatial_shifts"] = dom.spatial_shift_count
        return out, float(n_valid.sum()) / max(1, int(surf.valid.sum()))


class DIDomain:
    """ReSTIR DI as a reuse domain of :mod:`~torch_restcv.integrators.passes` (docs/algorithm.md 5).

    The sample is a light point (area measure), an environment direction (solid angle) or a delta-light
    index. The shift is the identity on it; its Jacobian is 1, or the ratio of the triangle's areas
    when meshes move (temporal pass, last frame's scene). The target of a shifted sample is p̂ · V at the
    destination, with its visibility traced (:meth:`ReSTIRDI._cross_at`), so the weights of
    :mod:`~..passes` see the visibility too. Selection streams the candidates into the reservoir with
    one uniform per neighbour slot.

    Cost: a sample is only shifted (evaluated, its visibility traced) where its W > 0; every term of an
    empty one is 0 (its weight, its p̂ V, and in the CV its W-scaled g's), so the result is that of
    shifting all of them. An empty y_i (W_i = 0) has q_ij = 0, so m̄_ij = 1, which only ever multiplies
    W_i = 0; such a pair still adds M_j, 1 to the pairwise normalisation and, in the CV, M_j F_j.

    Args:
        integ: the :class:`ReSTIRDI` (settings, light tables, CV switch, its shading helpers).
        vbuf: this frame's V-buffer; ``prev_vbuf`` last frame's (temporal), ``prev_ctx`` last frame's
            scene when shapes moved.
        key0: (N,) the pixels' RNG keys of vertex 0; ``sampler`` this frame's sampler (spatial).
    """

    resamples = True

    def __init__(self, integ: ReSTIRDI, vbuf: DIShading, guards: GuardStats, key0, sampler: Optional[Sampler] = None,
                 prev_vbuf: Optional[DIShading] = None, prev_ctx=None):
        self.integ, self.settings, self.vbuf, self.guards = integ, integ.opt, vbuf, guards
        self.key0, self.sampler, self.prev_vbuf = key0, sampler, prev_vbuf
        self.spatial_shift_count = 0   # spatial shifts evaluated (2 per pair or reciprocal edge)
        self.pctx = integ.ctx if prev_ctx is None else prev_ctx
        self._g_ii = None

    # ---- temporal ------------------------------------------------------------------------------
    def temporal_shifts(self, c: Reservoir, q: Reservoir, Wq, idx, p, prev_ctx):
        """y_p at this pixel (p̂_c(y_p) V_c) and y_c at the previous one in last frame's scene
        (p̂_p(y_c) V_p J_{c→p}); a light point keeps (triangle, barycentrics), J = dA_c / dA_p."""
        integ, surf, prev = self.integ, self.vbuf, self.prev_vbuf
        rc = torch.nonzero(c.W > 0).flatten()   # pairs whose current sample is shifted
        rp = torch.nonzero(Wq > 0).flatten()    # pairs whose previous sample is shifted
        g_cp, h = integ._cross_at(surf, idx, q.y, None, rp)             # p̂_c(y_p) V_c(y_p)
        _, q_c = integ._cross_at(prev, p, c.y, None, rc, self.pctx)     # p̂_p(y_c) V_p(y_c)
        jac = torch.ones_like(h)                                   # J_{p→c} = dA_c / dA_p of the light point
        if prev_ctx is not None:   # (an environment direction or a delta light is kept: Jacobian 1)
            lights, lights_p = integ.lights, integ.lights_for(self.pctx.geometry)
            tri = q.y["tri"].clamp_min(0)
            jac = torch.where(_kept(q.y["tri"]), jac, safe_div(lights.area[tri], lights_p.area[tri]))
            tri_c = c.y["tri"].clamp_min(0)
            jac_c = safe_div(lights_p.area[tri_c], lights.area[tri_c])   # J_{c→p}
            q_c = q_c * torch.where(_kept(c.y["tri"]), torch.ones_like(jac_c), jac_c)
        return Shifted(q_c, data={"p": p, "rc": rc, "rp": rp}), Shifted(h, jac=jac, data=g_cp)

    def temporal_merge(self, cur, idx, c, q, Wq, Mc, Mp, ph_c, ph_p, a, b, keep):
        """Resample {y_c, y_p}, W by GRIS; restcv_di: F ← [M_p (F_p − W_p g_p(y_p) + m_p W_p J V g_c(y_p)
        + m_c W_c g_c(y_c)) + M_c F_c] / (M_p + M_c), the previous residual plus a two-sample Talbot
        estimate of this pixel's integral (docs/algorithm.md 5): the CV's own evaluations, then the
        ``light_temporal_terms`` stage of ``ctx.stages`` (:func:`light_temporal_terms`)."""
        integ, guards = self.integ, self.guards
        u = Sampler.uniform(take(self.key0, idx), 0, Dim.EXTRA1, 1)[:, 0]
        rows = None
        if integ.cv:
            r = a.data
            g_pp, _ = integ._cross_at(self.prev_vbuf, r["p"], q.y, None, r["rp"], self.pctx, visible=False)  # g_p(y_p)
            g_cc, _ = integ._cross_at(self.vbuf, idx, c.y, None, r["rc"], visible=False)                    # g_c(y_c)
            rows = (g_pp, g_cc, b.data, c.F, q.F)
        y, w_sum, W, p_hat, F, caught = integ.ctx.stages.light_temporal_terms(
            Mc, Mp, ph_c, ph_p, c.W, Wq, a.p_hat, a.jac, b.p_hat, b.jac, b.valid, c.y, q.y, c.p_hat, u, keep, rows)
        if guards is not None:
            guards.book(caught)
        out = Reservoir(y=y, w_sum=w_sum, W=W, M=(Mc + Mp).to(W.dtype), F=c.F if F is None else F, p_hat=p_hat)
        return cur.scatter(idx, out)

    # ---- spatial -------------------------------------------------------------------------------
    def spatial_shifts(self, res: Reservoir, idx, jj, W_src):
        """y_i at j and y_j at i (p̂ V of each) of the pairs (idx, jj) (m,): one batch of both directions, the
        rows with W > 0 only (:meth:`ReSTIRDI._cross_at`)."""
        m = idx.numel()
        g, pv = self._cross_pairs(res, torch.cat([idx, jj]), torch.cat([jj, idx]), torch.cat([take(res.W, idx), take(W_src, jj)]))
        return Shifted(pv[:m], data={"g": g[:m]}), Shifted(pv[m:], data={"g": g[m:]})   # p̂_j(y_i) V_j, p̂_i(y_j) V_i

    def spatial_shifts_reciprocal(self, res: Reservoir, lo, hi, W_src):
        """The ``reciprocal`` pattern: y_lo at hi and y_hi at lo once per edge (each where its own W > 0), laid
        out as :meth:`spatial_shifts` of the pairs idx = (lo, hi), jj = (hi, lo): a = (y_lo at hi, y_hi at lo),
        b = a with its halves swapped."""
        src = torch.cat([lo, hi])
        g, pv = self._cross_pairs(res, src, torch.cat([hi, lo]), res.W[src])
        a = Shifted(pv, data={"g": g})
        return a, swapped_ends(a)

    def _cross_pairs(self, res: Reservoir, src, dst, W):
        """The samples of the pixels ``src`` evaluated, with their visibility, at the surfaces of ``dst`` (both
        (m,)) where ``W`` > 0: ``(g (m, 3), p̂ V (m,))``, zero at the other rows."""
        return self.integ._cross_at(self.vbuf, dst, res.y, src, torch.nonzero(W > 0).flatten())

    def spatial_collector(self, res: Reservoir, slots: int) -> "_LightCandidates":
        if self.integ.cv:
            self._g_ii = _g_own(self.vbuf, res, self.integ)
        return _LightCandidates(self, res, slots)

    def spatial_pair_terms(self, res: Reservoir, idx, jj, a: Shifted, b: Shifted, p_hat, W_src, n: float, cv: bool):
        """The pairs' weights and, with ``cv`` (``restcv_di``), their merge terms: the ``light_pair_terms`` stage
        of ``ctx.stages`` (:func:`light_pair_terms`) on the pairs' rows, gathered here. Returns ``(M_j, m̄, m_j,
        w, kept)`` (:meth:`PathDomain.spatial_pair_terms`)."""
        Mi, Mj = take(res.M, idx), take(res.M, jj)
        W_src_j = take(W_src, jj)
        pair = (Mi, Mj, take(p_hat, idx), take(p_hat, jj), W_src_j, a.p_hat, a.jac, b.p_hat, b.jac, b.valid)
        st = self.integ.ctx.stages
        if not cv:
            return (Mj, *st.light_pair_terms(*pair, n=n)[:3], None)
        g_ii = self._g_ii
        rows = (take(res.W, idx), take(g_ii, idx), take(g_ii, jj), take(res.F, jj), a.data["g"], b.data["g"])
        mbar, m_j, w, kept, caught = st.light_pair_terms(*pair, n=n, cv=rows)
        if self.guards is not None:
            self.guards.book(caught)
        return Mj, mbar, m_j, w, kept


def light_pair_terms(Mi, Mj, p_i, p_j, W_src_j, q_a, jac_a, h_b, jac_b, valid_b, n: float, cv=None):
    """ReSTIR DI's spatial pair terms, one fixed-shape pass over the m pairs (i, j) (every tensor gathered at them):
    :func:`~.passes.pair_weights` and, with ``cv`` = (W_i, g_i(y_i), g_j(y_j), F_j, g_j(y_i), g_i(y_j)) of the
    pairs (the unshadowed CV integrands), the DI control variate's pair difference (docs/algorithm.md 5)

        D̂_ij = m_j W_j (V_i g_i(y_j) − g_j(y_j)) + m̄_ij W_i (g_i(y_i) − V_j g_j(y_i)),   weighted by M_j

    (V from the shifted targets: p̂ V > 0), as :func:`~.passes.merge_terms` of (F_j, D̂_ij, M_j), F_j cleaned of
    non-finite rows. Returns ``(m̄, m_j, w, kept, caught)``: ``kept`` = (term, den, D, good, None, dropped) or
    None, ``caught`` the rows the F_j guard caught (site -> count), for the caller to book.

    The ``light_pair_terms`` stage of ``ctx.stages`` (integrators/compiled.py): compiled, one graph.
    """
    mbar, m_j, w = pair_weights(Mi, Mj, p_i, p_j, W_src_j, q_a, jac_a, h_b, jac_b, valid_b, n)
    if cv is None:
        return mbar, m_j, w, None, {}
    W_i, g_ii_i, g_ii_j, F_j, g_a, g_b = cv
    vi = (h_b > 0).to(h_b.dtype)[:, None]
    vj = (q_a > 0).to(q_a.dtype)[:, None]
    D = ((m_j * W_src_j)[:, None] * (vi * g_b - g_ii_j) + (mbar * W_i)[:, None] * (g_ii_i - vj * g_a))
    F_j, good_F = finite_rows(F_j)
    term, den, D, good, bad = merge_terms(F_j, D, Mj)
    return mbar, m_j, w, (term, den, D, good, None, bad), {"di.cv_neighbor_F": (~good_F).sum()}


def light_temporal_terms(Mc, Mp, ph_c, ph_p, W_c, Wq, q_a, jac_a, h_b, jac_b, valid_b, y_c: dict, y_p: dict, p_c, u,
                         keep=None, cv=None):
    """ReSTIR DI's temporal reuse at the m accepted pixels as one fixed-shape pass (every tensor gathered at them):
    the Talbot weights (:func:`~.passes.temporal_mis`), the resampling weights w_c = m_c p̂_c(y_c) W_c and
    w_p = m_p p̂_c(y_p) V J W_p (the history roulette of ``keep``), the pick of {y_c, y_p} with the uniforms ``u``,
    its w_sum and GRIS W = w_sum / p̂(y), and with ``cv`` = (g_p(y_p), g_c(y_c), g_c(y_p), F_c, F_p) the update of
    F of :meth:`DIDomain.temporal_merge` (non-finite: F_c). ``p_c`` is y_c's own p̂ V.

    Returns ``(y, w_sum, W, p̂, F, caught)``: the picked payload, its sums and weights (m,), F (m, 3) or None
    (the fresh F), and the rows the guards caught (site -> count), for the caller to book.

    The ``light_temporal_terms`` stage of ``ctx.stages`` (integrators/compiled.py): compiled, one graph.
    """
    caught = GuardStats()
    m_c, m_p = temporal_mis(Mc, Mp, ph_c, ph_p, W_c, q_a, jac_a, h_b, jac_b, valid_b)
    # DI's evaluation order (m first), kept so that its frames stay bit-identical.
    w_c, w_p = m_c * ph_c * W_c, history_roulette(m_p * h_b * jac_b * Wq, keep)
    k, w_sum = select_candidate(torch.stack([w_c, w_p], -1), u)
    pick = k == 1
    y = {key: torch.where(pick.view(-1, *([1] * (v.dim() - 1))), y_p[key], v) for key, v in y_c.items()}
    zero = torch.zeros_like(W_c)
    p_hat = torch.where(w_sum > 0, torch.where(pick, h_b, p_c).to(zero.dtype), zero)
    w_sum = saturate_f32(w_sum, caught, "reservoir.w_sum_overflow")
    W = contribution_weight(w_sum, p_hat, 1.0, caught, "reservoir.finalize_gris")
    F = None
    if cv is not None:
        g_pp, g_cc, g_cp, F_c, F_p = cv
        diff = (Wq[:, None] * (m_p * jac_b * (h_b > 0))[:, None] * g_cp + (m_c * W_c)[:, None] * g_cc
                - Wq[:, None] * g_pp)
        F_p, good_p = finite_rows(F_p)
        caught.add("di.cv_history", (~good_p).sum())
        F_new = (Mp[:, None] * (F_p + diff) + Mc[:, None] * F_c) / (Mp + Mc)[:, None]
        ok_f = torch.isfinite(F_new).all(-1, keepdim=True)
        caught.add("di.cv_temporal", (~ok_f).sum())
        F = torch.where(ok_f, F_new, F_c)
    return y, w_sum, W, p_hat, F, dict(caught.counts)


class _LightCandidates:
    """The DI spatial pass's candidates, streamed into one output reservoir (one uniform per neighbour slot, the
    canonical sample last). Eager, each slot is streamed in place at its ``add``, at the rows that hold a pair only;
    compiled (``ctx.stages.on``), the slots are kept and streamed at :meth:`finish` by the ``light_spatial_pick``
    stage (:func:`light_spatial_pick`: every slot over every pixel, the pixels without a pair masked)."""

    def __init__(self, dom: DIDomain, res: Reservoir, slots: int):
        n, dev = len(res), res.W.device
        self.dom, self.res = dom, res
        pix = torch.arange(n, device=dev)
        keys = dom.sampler.key(pix[None, :], torch.arange(slots + 1, device=dev)[:, None])   # (slots + 1, n)
        self.u_sel = Sampler.uniform(keys, 0, Dim.EXTRA2, 1)[..., 0]
        # Compiled: every slot's weights, shifted targets and neighbour rows per pixel (0, 0 and the pixel itself
        # where the slot has no pair), streamed at finish; one graph for every frame (a slot without pairs too).
        self.compiled = dom.integ.ctx.stages.on
        if self.compiled:
            self.w, self.p_hat = torch.zeros(slots, n, device=dev), torch.zeros(slots, n, device=dev)
            self.src = pix.expand(slots, n).clone()
        else:
            self.out = Reservoir(y={k: v.clone() for k, v in res.y.items()}, w_sum=torch.zeros(n, device=dev),
                                 W=torch.zeros(n, device=dev), M=res.M.clone(), F=res.F.clone(),
                                 p_hat=torch.zeros(n, device=dev))

    def add(self, slot, idx, jj, w, b: Shifted, rows):
        """The slot's pairs (idx, jj) with weights ``w``; ``b`` the round's shifts, ``rows`` the slot's lanes."""
        if self.compiled:
            self.w[slot].index_copy_(0, idx, w)
            self.p_hat[slot].index_copy_(0, idx, take(b.p_hat, rows))
            self.src[slot].index_copy_(0, idx, jj)
            return
        # Only a neighbour with a sample can be selected: its weight is 0 elsewhere, which leaves w_sum, y
        # and p̂ as they are (exactly: w_sum + 0).
        y_j = {k: take(v, jj) for k, v in self.res.y.items()}
        update_rows_(self.out, idx, y_j, w, take(self.u_sel[slot], idx), p_hat=take(b.p_hat, rows), guards=self.dom.guards)

    def finish(self, w_c, n_valid, M) -> Reservoir:
        guards, res = self.dom.guards, self.res
        if self.compiled:
            slots = tuple(zip(self.w.unbind(0), self.p_hat.unbind(0), self.src.unbind(0), self.u_sel.unbind(0)))
            out, caught = self.dom.integ.ctx.stages.light_spatial_pick(res.y, res.p_hat, res.F, M, w_c, n_valid, slots,
                                                                       self.u_sel[-1])
            if guards is not None:
                guards.book(caught)
            return out
        self.out.M = M
        out = update(self.out, res.y, w_c, self.u_sel[-1], p_hat=res.p_hat, M=0.0)
        return finalize_gris(out, norm=n_valid + 1.0, guards=guards)


def light_spatial_pick(y: dict, p_hat, F, M, w_c, n_valid, slots: tuple, u_own):
    """ReSTIR DI's spatial candidates streamed as one fixed-shape pass over the P pixels: slot by slot (``slots``:
    per slot (w, p̂ V, j, u), each (P,): the pixel's resampling weight, shifted target and neighbour, 0, 0 and the
    pixel itself where it has no pair in the slot, and the slot's uniforms) y_j streams into the pixel's reservoir
    (:func:`update`: a weight of 0 leaves w_sum as it is, w_sum + 0, and is never taken), then the canonical
    sample (its own ``y``, ``p_hat``, weight ``w_c``, uniforms ``u_own``), and W = w_sum / p̂(y) / (N_v + 1)
    (GRIS). The values of the eager streaming over the pairs' rows (:meth:`_LightCandidates.add`).

    Returns ``(reservoirs (P), caught)``, ``caught`` the rows the guards caught (site -> count), for the caller to
    book. The ``light_spatial_pick`` stage of ``ctx.stages`` (integrators/compiled.py): compiled, one graph.
    """
    caught = GuardStats()
    P, dev = w_c.shape[0], w_c.device
    w_sum, ph = torch.zeros(P, device=dev), torch.zeros(P, device=dev)
    out_y = y
    for w, p_j, src, u in slots:
        w = clean_weight(w).to(torch.float64)
        total = w_sum.to(torch.float64) + w
        take_j = (w > 0) & (u.to(torch.float64) * total < w)
        w_sum = saturate_f32(total, caught, "reservoir.w_sum_overflow").to(w_sum.dtype)
        ph = torch.where(take_j, p_j.to(ph.dtype), ph)
        out_y = {k: torch.where(take_j.view(-1, *([1] * (v.dim() - 1))), y[k].index_select(0, src).to(v.dtype), v)
                 for k, v in out_y.items()}
    out = Reservoir(y=out_y, w_sum=w_sum, W=torch.zeros(P, device=dev), M=M, F=F.clone(), p_hat=ph)
    out = update(out, y, w_c, u_own, p_hat=p_hat, M=0.0)
    return finalize_gris(out, norm=n_valid + 1.0, guards=caught), dict(caught.counts)


def light_candidates(integ: ReSTIRDI, keys: torch.Tensor, sl: DIShading, lights: LightTable, nB: int, per_surface: int):
    """The RIS candidates of :meth:`ReSTIRDI._light_candidates`: K = ``per_surface`` light samples
    (:meth:`ReSTIRDI._sample_lights` from the uniforms of ``keys`` (L K,), pixel-major) for each of the L
    surfaces ``sl``, evaluated there (``lights``: the frame's :class:`LightTable`), with their balance-heuristic
    RIS weights over K light and ``nB`` BSDF candidates, ``(K + nB) p̂ / (K p_light + nB p_bsdf)``. Returns
    ``(y, w (L K,), p̂ (L K,))``.

    Compiled stages run it inside the ``di_initial`` graph (:func:`initial_reservoirs`)."""
    K = int(per_surface)
    u = Sampler.uniform(keys, 0, Dim.LIGHT_SELECT, 3)
    y, p_light = integ._sample_lights(u)
    ev = evaluate(sl, y, lights, integ.target, need_g=False, per_surface=K)
    src = K * p_light + nB * ev.pdf_b
    return y, safe_div(ev.p_hat * (K + nB), src), ev.p_hat


def bsdf_candidate(ctx, integ: ReSTIRDI, surf: DIShading, key0: torch.Tensor, guards: Optional[GuardStats],
                   scene_id: Optional[int] = None) -> tuple[dict, torch.Tensor]:
    """One BSDF sample per pixel of ``surf`` (N rows, RNG keys ``key0``) traced to what it hits: ``(y, direct)``.

    ``y`` is the light point it reaches as a payload (N rows, ``tri`` -1 where none); ``direct`` (N, 3) the light
    reached through a delta lobe, added unresampled exactly as ``pt`` adds it. An escaped ray of a non-delta lobe
    is an environment candidate (``tri`` = ``ENV_TRI``, ``dir``) with environment candidates; without them it
    goes to ``direct`` too (BSDF sampling alone, MIS weight 1).

    Eager (``scene_id`` None) the rows that trace a ray are compacted and traced by the intersector (timing
    ``di.bsdf_ray``); with an intersector id it is fixed shape for a compiled stage: every row, the others
    masked (tmax = -1 traces nothing), through the ``torch_restcv::intersect`` op, with the same values.
    """
    n, dev = len(surf), key0.device
    u = Sampler.uniform(key0, 0, Dim.BSDF_LOBE, 3)
    bs = surf.bsdf.sample(surf.wo, u[:, 0], u[:, 1:3])
    y = integ._y_empty(n, dev)
    direct = torch.zeros(n, 3, device=dev)
    traced = surf.valid & bs.valid
    if scene_id is None:
        idx = torch.nonzero(traced).flatten()
        if idx.numel() == 0:
            return y, direct

        def rows(t):
            return take(t, idx)
    else:
        def rows(t):
            return t
    dw = unit(to_world(rows(bs.wi), rows(surf.s), rows(surf.t), rows(surf.ns)))
    o = offset_ray_origin(rows(surf.p), rows(surf.ng), dw)
    if scene_id is None:
        t1 = time.perf_counter()
        h = ctx.intersector.intersect(o, dw)
        ctx.timed("di.bsdf_ray", t1)
    else:
        far = torch.full((n,), float("inf"), device=dev)
        h = intersect(scene_id, o, dw, torch.where(traced, far, -torch.ones_like(far)))
    prim = h.prim.clamp_min(0)
    Le = ctx.geometry.emission_at(prim, h.bary)
    emits = h.valid & (dot(ctx.geometry.face_normal[prim], dw) < 0) & (max_component(Le) > 0)
    weight = rows(bs.weight).to(torch.float32)
    delta = rows(bs.delta)
    d = torch.where((delta & emits)[:, None], weight * Le, torch.zeros_like(Le))
    escaped = ~h.valid
    if ctx.environment is not None:
        # Escaped: the environment by BSDF sampling alone (not resampled), all of it without
        # environment candidates, else only through delta lobes (the rest is a candidate below).
        add = escaped if integ.env is None else escaped & delta
        d = d + torch.where(add[:, None], weight * ctx.environment.eval(dw), torch.zeros_like(Le))
    tri = torch.where(emits & ~delta, h.prim, torch.full_like(h.prim, -1))
    dirs = None
    if integ.env is not None:
        to_env = escaped & ~delta
        tri = torch.where(to_env, torch.full_like(tri, ENV_TRI), tri)
        dirs = torch.where(to_env[:, None], dw, torch.zeros_like(dw))
    if scene_id is None:
        put_(direct, idx, finite_or_zero(d, guards, "di.bsdf_direct"))
        put_(y["tri"], idx, tri)
        put_(y["bary"], idx, h.bary)
        if dirs is not None:
            put_(y["dir"], idx, dirs)
        return y, direct
    direct = finite_or_zero(torch.where(traced[:, None], d, direct), guards, "di.bsdf_direct")
    y["tri"] = torch.where(traced, tri, y["tri"])
    y["bary"] = torch.where(traced[:, None], h.bary, y["bary"])
    if dirs is not None:
        y["dir"] = torch.where(traced[:, None], dirs, y["dir"])
    return y, direct


def _add_bsdf_candidate(integ: ReSTIRDI, y: dict, ev, K: int, nB: int, ys: list, ws: list, ps: list) -> None:
    """Append the BSDF candidate ``y`` (N rows, evaluated as ``ev``) to the initial RIS's candidate lists, with its
    balance-heuristic weight ``(K + nB) p̂ / (K p_light + nB p_bsdf)``."""
    src = K * integ._light_pdf(y) if K > 0 else torch.zeros_like(ev.pdf_b)
    src = src + ev.pdf_b
    ys.append({k: v[:, None] for k, v in y.items()})
    ws.append(safe_div(ev.p_hat * (K + nB), src)[:, None])
    ps.append(ev.p_hat[:, None])


def _initial_pick(ys: list, ws: list, ps: list, u: torch.Tensor, count: int, guards: Optional[GuardStats],
                  live: Optional[torch.Tensor] = None) -> Reservoir:
    """The initial RIS pick over the candidate lists (each (N, k) with its payload), one uniform ``u`` (N,) per
    row: W = w_sum / (p̂ ``count``), then M = 1. ``live`` (N,) bool: the rows that resample (the others get no
    candidate: w_sum = W = p̂ = 0)."""
    y = {k: torch.cat([c[k] for c in ys], dim=1) for k in ys[0]}
    w = torch.cat(ws, 1)
    if live is not None:
        w = torch.where(live[:, None], w, torch.zeros_like(w))
    res = resample(y, w, u, torch.cat(ps, 1), M=torch.full(u.shape, float(count), device=u.device), guards=guards)
    res = finalize_ris(res, guards=guards)
    res.M = torch.ones_like(res.M)
    return res


def _visible_only(res: Reservoir, vis: torch.Tensor, ev, cv: bool, guards: Optional[GuardStats],
                  live: Optional[torch.Tensor] = None) -> Reservoir:
    """The initial reservoirs after their sample's visibility ``vis`` (N,): occluded -> W = p̂ V = 0; with the
    CV, F = W g (``live``: g counts at those rows only)."""
    res.W = torch.where(vis, res.W, torch.zeros_like(res.W))
    res.p_hat = torch.where(vis, res.p_hat, torch.zeros_like(res.p_hat))
    if cv:
        g = ev.g if live is None else torch.where(live[:, None], ev.g, torch.zeros_like(ev.g))
        res.F = finite_or_zero(res.W[:, None] * g, guards, "di.cv_initial")
    return res


def initial_reservoirs(ctx, integ: ReSTIRDI, surf: DIShading, key0: torch.Tensor, keys: Optional[torch.Tensor],
                       lights: LightTable, nB: int, per_surface: int, scene_id: Optional[int] = None):
    """ReSTIR DI's initial pass as one fixed-shape pass over every row of ``surf`` (N): the K = ``per_surface``
    light candidates of ``keys`` (N K,) (None: no light candidate), the BSDF candidate with its ray
    (:func:`bsdf_candidate`), the RIS pick and the chosen sample's shadow ray, with the rows that are not live
    (``surf.smooth`` False: no non-delta lobe) masked, exactly what :meth:`ReSTIRDI._initial` computes at the live
    rows it compacts, and its empty reservoir elsewhere.

    Returns ``(reservoirs (N), direct (N, 3), caught)``: the light reached through delta lobes and the rows the
    guards caught per site, for the caller to book (a graph does not write to the frame's counters).

    The ``di_initial`` stage of ``ctx.stages`` (integrators/compiled.py): compiled, with ``scene_id`` the
    intersector's id, it is one graph with its two ray queries inside.
    """
    caught = GuardStats()
    scene = ctx.intersector.id if scene_id is None else scene_id   # (called as is: still the fixed-shape form)
    n, dev = len(surf), key0.device
    live = surf.smooth
    K = int(per_surface) if keys is not None else 0
    ys, ws, ps = [], [], []
    if K > 0:
        y, w, p = light_candidates(integ, keys, surf, lights, nB, per_surface=K)
        ys.append({k: v.view(n, K, *v.shape[1:]) for k, v in y.items()})
        ws.append(w.view(n, K))
        ps.append(p.view(n, K))
    direct = torch.zeros(n, 3, device=dev)
    if nB:
        yb, direct = bsdf_candidate(ctx, integ, surf, key0, caught, scene)
        _add_bsdf_candidate(integ, yb, evaluate(surf, yb, lights, integ.target, need_g=False), K, nB, ys, ws, ps)
    u = Sampler.uniform(key0, 0, Dim.RESERVOIR, 1)[:, 0]
    res = _initial_pick(ys, ws, ps, u, K + nB, caught, live)
    ev = evaluate(surf, res.y, lights, integ.target, need_g=integ.cv)
    vis = visibility(scene, surf, ev, res.W > 0, directions=integ._far)
    res = _visible_only(res, vis, ev, integ.cv, caught, live)
    res.y = select_rows(live, res.y, integ._y_empty(n, dev))
    return res, direct, dict(caught.counts)


def _kept(tri: torch.Tensor) -> torch.Tensor:
    """(R,) bool: samples that no mesh animation moves (environment directions, delta lights): their
    shift Jacobian is 1."""
    return (tri == ENV_TRI) | (tri == DELTA_TRI)


def _g_own(surf: DIShading, res: Reservoir, integ: ReSTIRDI) -> torch.Tensor:
    """CV integrand g of each reservoir's own sample at its own surface (visible where W > 0)."""
    return integ.ctx.stages.di_evaluate(surf, res.y, integ.lights, integ.target).g
