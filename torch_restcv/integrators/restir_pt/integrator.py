"""ReSTIR PT (Lin et al. 2022) and ReSTCV over it (docs/algorithm.md 2.1-2.5, 3, 4).

``method: restir_pt`` is CV mode Disable; ``decoupled``, ``stcv``, ``restcv`` and ``const_ratio``
are the CV modes of :class:`~torch_restcv.cv.CVMode` (switches: :func:`~torch_restcv.cv.cv_rules`).
With a CV mode the pixel value is ``Le(x_1) + F + extra``: F is the accumulated colour estimate,
initialised with the candidates' full path-traced estimates and updated by the temporal and
spatial CV passes; the centre weight k follows the variance recursion of
:class:`~torch_restcv.cv.CenterWeight` (reset on the first frame of a sequence).

Per frame: candidate paths from the pixel-centre V-buffer (``candidates``), temporal reuse with
Talbot MIS against the previous frame's reservoirs, then ``spatial_rounds`` rounds of pairwise-MIS
spatial reuse: the shared passes of :mod:`~torch_restcv.integrators.passes` over the path domain
(:class:`~.reuse.PathDomain`: hybrid shift, p̂ = lum(f), the path CV). The pixel value is
``Le(x_1) + f(y) W + extra`` (extra: unresampled direct light, delta lights, and the environment
when it is not sampled by NEE).
With ``direct`` = ``restcv_di`` / ``restir_di`` (the default, docs/algorithm.md 0) the candidates leave path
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
reconnection       footprint footprint (ray-cone criterion) or roughness (the two above)
footprint_threshold 0.25     footprint criterion: tau (dimensionless)
jacobian_rejection None      reject shifts with max(J, 1/J) > 1 + this
temporal           true      temporal reuse (Talbot MIS)
history            20        M cap of the previous reservoir, in multiples of M_c
spatial            true      spatial reuse (pairwise MIS)
neighbors          3         spatial neighbours (disk pattern)
radius             3         spatial radius in pixels (the release: 20 at 1080p)
pattern            disk      disk (R2 sequence, random start), four_connected, or reciprocal (XOR-mask
                             pairs whose shifts serve both ends: half the spatial shifts)
spatial_rounds     1         spatial rounds per frame
normal_threshold   0.5       rejection: N_i . N_j >= this
depth_threshold    0.1       rejection: |d_i - d_j| < this d_i
center_weight      None      CV centre weight k: None = variance recursion (-> 1.6), else fixed
spatial_update_rounds 1      U: CV-only update rounds (stored differences) after each spatial round
environment_nee    true      candidate paths sample the environment in NEE; environment ends are
                             resampled and shifted (false: escapes unresampled, BSDF sampling only)
delta_ends         true      NEE events at delta lights are path ends resampled and shifted (false:
                             added unresampled)
compact_reservoirs false     keep the path reservoirs and V-buffer between frames compact
                             (:class:`~torch_restcv.reservoir.CompactPathReservoir`, :class:`CompactVBuffer`)
duplication_map    false     count the pixels holding each sample after spatial reuse (d) and
                             break up duplicated history next frame with g(d) = 1 / (1 + s (d - 1))
duplication_strength 1.0     s of g(d)
duplication_mode   cap       cap: M cap history * g(d) (biased: the history weight depends on the
                             history sample); roulette: the history is resampled with probability
                             g(d), weight / g (unbiased, far noisier)
candidate_rr       false     Russian roulette in the candidate paths from RenderConfig.rr_depth (part
                             of the candidates' sampling only: targets and shifts stay RR-free)
================== ========= ==============================================================
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import torch

from ...cv import CenterWeight, CVMode, cv_rules
from ...errors import ConfigError
from ...numerics import finite_or_zero
from ...reservoir import CompactPathReservoir, PathReservoir, state_bytes_per_pixel
from ...sampling import hash_uniform
from ...sampling.rng import Stream
from ...shift import PrimaryHits, RcRule
from ...shift.sample import pixel_angle
from ..base import FrameInputs, FrameOutput, Integrator, register_integrator
from ..restir_di import DIState, ReSTIRDI
from ..screen import disk_offsets
from ..passes import nominal_neighbors, spatial_update, temporal_pass
from .candidates import generate_candidates
from .reuse import PathDomain, spatial_reuse
from ..vbuffer import CompactVBuffer, primary_interaction
from .vbuffer import primary_albedo, primary_hits

__all__ = ["ReSTIRPT", "PTState", "resolve_direct", "DI_DIRECT", "CompactVBuffer", "duplication_counts",
           "duplication_cap"]

DI_DIRECT = ("restcv_di", "restir_di")

#: RNG stream of the compact layout's stochastic rounding (between TEMPORAL_REUSE and APERTURE: no other user).
COMPACT_ROUNDING = int(Stream.TEMPORAL_REUSE) + 1
#: RNG stream of the duplication map's history roulette (the same free range).
HISTORY_ROULETTE = int(Stream.TEMPORAL_REUSE) + 2


def duplication_counts(res: PathReservoir) -> torch.Tensor:
    """(P,) the duplication map: for each pixel, how many pixels of the frame hold its sample (>= 1).

    A sample's identity is its source path's RNG key (``PathSample.key``: a hash of the source pixel,
    frame and candidate, carried unchanged by every shift); empty reservoirs (W = 0 or no path) count
    1. Counted by sorting the keys and two binary searches (no host sync). Two different paths share
    a 32-bit key with probability about P / 2^32 per pixel (they then count as duplicates).
    """
    P = res.W.shape[0]
    pix = torch.arange(P, device=res.W.device, dtype=torch.int64)
    full = (res.W > 0) & (res.sample.n > 0)
    k = torch.where(full, res.sample.key & 0xFFFFFFFF, -1 - pix)    # empty lanes: distinct negative keys
    sk = torch.sort(k).values
    return torch.searchsorted(sk, k, right=True) - torch.searchsorted(sk, k)


def duplication_cap(dup: torch.Tensor, strength: float) -> torch.Tensor:
    """(P,) g(d) = 1 / (1 + s (d - 1)) of a sample held by d pixels: the duplication map's factor.

    How it may be used without bias (docs/methods.md "Duplication maps"). The temporal estimate is
    m_c f W_c + m_p f(T y_p) J W_p (GRIS); its expectation is ∫f when the Talbot weights are a
    partition of unity (they are, for any M_p', because both read the same capped M_p') *and* the
    history (y_p, W_p) is still an unbiased contribution weight given whatever the weights depend on.
    d_p is not independent of y_p: spatial reuse copies bright samples into more pixels, so d_p is
    large exactly where y_p is bright. ``duplication_mode: cap`` (M_p' = min(M_p, H g(d_p) M_c)) thus
    lowers the history's weight where the history is bright: biased (darker), measured -0.6 % in the
    Cornell box (restir_pt, 16 frames, z = -4.6), while previous-frame data that is independent of the
    history sample given the geometry (M itself, the V-buffer) would be fine. ``roulette`` keeps the
    weights and instead keeps the history's resampling weight with probability g, divided by g:
    E[1{u < g} / g | y_p, W_p, d_p] = 1, unbiased for any g, but the 1 / g feeds back (a kept sample
    is heavier, is copied further, gets a smaller g), and its variance explodes.
    """
    return 1.0 / (1.0 + float(strength) * (dup.to(torch.float32) - 1.0))


def resolve_direct(direct: str, mode: CVMode | str) -> str:
    """Where length-2 light (direct light at the primary hit) comes from, ``auto`` resolved.

    ``auto`` follows docs/algorithm.md 0 (the release's demo graph): the CV modes take it from ReSTIR DI
    with the DI control variate (``restcv_di``), ``restir_pt`` from plain ReSTIR DI. ``reservoir``
    keeps it in the path reservoir (the release's ``useDirectLighting=False``).
    """
    if direct != "auto":
        return direct
    return "restir_di" if CVMode(mode) == CVMode.DISABLE else "restcv_di"


@dataclass
class PTState:
    """What ReSTIR PT keeps across frames: last frame's reservoirs, V-buffer and camera."""

    reservoir: PathReservoir | None     # None: no path reuse runs (max_depth <= 2 with ReSTIR DI)
    prim: PrimaryHits | None
    camera: object
    center: CenterWeight | None = None   # CV modes: the variance recursion of the centre weight k
    di: DIState | None = None            # direct light from ReSTIR DI: its own state
    dup: torch.Tensor | None = None      # duplication_map: (P,) int16 pixels holding each pixel's sample

    def history(self, ctx, width: int, view_height: int) -> tuple[PathReservoir, PrimaryHits]:
        """Last frame's reservoirs and V-buffer as compute batches (decoded where they are compact);
        ``ctx`` is the scene that rendered them (last frame's when shapes moved)."""
        res, prim = self.reservoir, self.prim
        if isinstance(res, CompactPathReservoir):
            res = res.decode()
        if isinstance(prim, CompactVBuffer):
            prim = prim.decode(ctx, self.camera, width, view_height)
        return res, prim

    def store(self, dtype) -> "PTState":
        """This state with its reservoirs in reduced-precision storage (``PathReservoir.store``)."""
        if self.reservoir is not None:
            self.reservoir = self.reservoir.store(dtype)
        if self.di is not None:
            self.di.store(dtype)
        return self


@register_integrator(*(m.value for m in CVMode))
class ReSTIRPT(Integrator):
    """ReSTIR PT integrator. ``settings``: a :class:`~torch_restcv.config.PTReuseSettings`;
    ``mode``: a :class:`~torch_restcv.cv.CVMode` (or its method name); ``di``: the ReSTIR DI
    integrator of the direct light when ``settings.direct`` resolves to ``restir_di`` /
    ``restcv_di`` (None: this object does not add it; :meth:`from_config` builds it)."""

    def path_reuse(self):
        return self

    def direct_reuse(self):
        return self.di

    def path_state(self, state):
        return state if state is not None and state.reservoir is not None else None

    def direct_state(self, state):
        return state.di if state is not None else None

    def __init__(self, ctx, settings, max_depth: int, mode: CVMode | str = CVMode.DISABLE, di: ReSTIRDI | None = None,
                 rr_depth: int = 5):
        self.ctx = ctx
        # pt_reuse.candidate_rr: the candidates' roulette starts at RenderConfig.rr_depth (None: off).
        self.candidate_rr_depth = int(rr_depth) if settings.candidate_rr else None
        self.s = settings
        self.mode = CVMode(mode)
        self.cv = cv_rules(self.mode)
        self.max_depth = 1024 if max_depth < 0 else int(max_depth)
        if settings.compact_reservoirs and self.max_depth >= 2048:
            raise ConfigError(f"pt_reuse.compact_reservoirs packs the path length into 11 bits: max_depth "
                              f"{self.max_depth} must be below 2048 (or -1)")
        self.shift_rule = RcRule(settings.shift, settings.roughness_threshold, settings.near_field_distance,
                                 settings.jacobian_rejection, settings.environment_nee, settings.delta_ends,
                                 settings.reconnection, settings.footprint_threshold)
        self._table = None
        self.direct = resolve_direct(settings.direct, self.mode)
        self.di = di

    @classmethod
    def from_config(cls, method, ctx, cfg, max_depth):
        direct = resolve_direct(cfg.pt_reuse.direct, method)
        di = None
        if direct in DI_DIRECT:   # lengths <= 2 from ReSTIR DI, beside the path reuse
            di = ReSTIRDI(ctx, cfg.di, control_variate=direct == "restcv_di", max_depth=max_depth,
                          compact_vbuffer=cfg.di.compact_vbuffer or cfg.pt_reuse.compact_reservoirs)
        return cls(ctx, cfg.pt_reuse, max_depth, mode=method, di=di, rr_depth=cfg.rr_depth)

    def render(self, frame: FrameInputs, state: PTState | None) -> FrameOutput:
        """Render one frame: ``FrameOutput((P, 3) colour, PTState for the next frame, stats)``.

        Stats: ``restir_pt.temporal_reused`` (pixels), ``candidates.lanes`` (path vertices the candidates
        shaded: live lanes summed over the bounces), ``restir_pt.center_weight`` (CV modes),
        ``restir_pt.spatial_shifts`` (paths shifted by the spatial rounds: 2 per accepted pair, 2 per edge
        with ``pattern: reciprocal``), and
        ReSTIR DI's ``di.*`` when it adds the direct light.
        """
        if self.di is not None:   # one V-buffer for both reuses: built here, shaded by ReSTIR DI too
            t0 = time.perf_counter()
            frame = dataclasses.replace(frame, primary=primary_interaction(self.ctx, frame.hit, frame.o, frame.d))
            self.ctx.timed("primary", t0)
        out = self._render_paths(frame, state)
        if self.di is not None:
            # Emission seen directly + direct light at x_1 (path lengths 1, 2), which the path
            # reservoirs left out. Its own RNG stream (seed + 2^31, unreachable by user seeds) keeps it
            # independent of the path candidates, which use the same (pixel, sample) keys.
            t0 = time.perf_counter()
            sampler = frame.sampler.with_seed_offset(int(Stream.DI_SEED_OFFSET))
            di_frame = dataclasses.replace(frame, sampler=sampler)
            di = self.di.render(di_frame, state.di if state is not None else None)
            # Each part is guarded; the sum can still overflow float32 near 3.4e38.
            out.color = finite_or_zero(out.color + di.color, frame.guards, "restir_pt.color_with_di")
            out.state.di = di.state
            if isinstance(out.state.prim, CompactVBuffer) and di.state.compact is not None:
                # Both encode this frame's primary hits: one 12-B V-buffer, decoded once next frame.
                di.state.compact = out.state.prim
            out.stats.update(di.stats)
            if "confidence" not in out.diagnostics:    # no path reuse (max_depth <= 2): the DI reuse's state
                out.diagnostics = di.diagnostics
            self.ctx.timed("di", t0)
        return out

    def _render_paths(self, frame: FrameInputs, state: PTState | None) -> FrameOutput:
        """The path reuse: candidates, temporal and spatial passes."""
        ctx, s = self.ctx, self.s
        hit_c, o_c, d_c, camera = frame.hit, frame.o, frame.d, frame.camera
        pipe = ctx.pipeline
        if self.direct in DI_DIRECT and not pipe.path_reuse:
            # scene.features: max_depth <= 2 with direct light from ReSTIR DI. The path reservoir
            # would hold lengths >= 3 only, which cannot exist: no path reuse at all (exactly 0).
            empty = state if state is not None else PTState(reservoir=None, prim=None, camera=camera)
            return FrameOutput(torch.zeros(d_c.shape[0], 3, device=d_c.device), empty, {"restir_pt.temporal_reused": 0})
        t0 = time.perf_counter()
        prim = primary_hits(ctx, hit_c, o_c, d_c) if frame.primary is None else frame.primary[0]
        if self.shift_rule.footprint and self.shift_rule.pixel_angle <= 0:
            # The footprint criterion's start spread: the first frame's pixel angle, kept for the sequence
            # (one rule for every frame's paths, so that temporal shifts stay bijections).
            self.shift_rule = dataclasses.replace(self.shift_rule, pixel_angle=pixel_angle(camera, frame.width, frame.view_height or frame.height))
        cand = generate_candidates(ctx, prim, frame.sampler, self.max_depth, self.shift_rule, s.candidates,
                                   "none" if self.direct in DI_DIRECT else self.direct, frame.guards,
                                   self.candidate_rr_depth)
        res = cand.reservoir
        ctx.timed("candidates", t0)
        stats: dict = {"restir_pt.temporal_reused": 0, "candidates.lanes": cand.vertices}
        used = None
        cv = self.cv if self.cv.output_F else None
        dom = PathDomain(ctx=ctx, settings=s, shift_rule=self.shift_rule, sampler=frame.sampler, vbuf=prim, cv=cv,
                         guards=frame.guards)
        center = None
        if cv is not None:
            center = state.center if (state is not None and state.center is not None) else None
            if center is None:
                center = CenterWeight(0.8 * nominal_neighbors(s), s.history, s.center_weight, cv.track_variance)
            if not (s.temporal and state is not None):
                center.reset()
            dom.albedo = primary_albedo(ctx, prim)
        if s.temporal and state is not None and state.reservoir is not None:
            t0 = time.perf_counter()
            static = not pipe.reprojection and state.camera is camera
            prev_res, prev_prim = state.history(frame.prev_ctx if frame.prev_ctx is not None else ctx, frame.width,
                                                 frame.view_height or frame.height)
            dom.prev_vbuf = prev_prim
            cap = keep = None
            if state.dup is not None and s.duplication_map:
                g = duplication_cap(state.dup, s.duplication_strength)
                if s.duplication_mode == "cap":
                    cap = g
                else:   # roulette: its own uniforms (a stream no path or reuse decision uses)
                    pix = torch.arange(res.W.shape[0], device=res.W.device)
                    keep = (g, hash_uniform(frame.sampler.key(pix, HISTORY_ROULETTE), 0))
            res, used, _ = temporal_pass(dom, res, prim, prev_res, prev_prim, camera, state.camera,
                                         frame.prev_ctx, frame.width, frame.height, frame.view_height, static=static,
                                         cap_scale=cap, history_keep=keep)
            if center is not None:
                center.temporal_pass()
            stats["restir_pt.temporal_reused"] = int(used.sum())
            ctx.timed("temporal", t0)
        if s.spatial:
            t0 = time.perf_counter()
            if self._table is None:
                self._table = disk_offsets(device=prim.p.device)
            ks = []
            for r in range(int(s.spatial_rounds)):
                k = center.spatial_pass() if center is not None else 1.0
                dom.round_index = r
                res, links = spatial_reuse(dom, res, frame.width, frame.height, self._table, k, frame.view_height)
                ks.append(k)
                if int(s.spatial_rounds) > 1:
                    # Several rounds: normalise confidence by the expected number of valid neighbours
                    # (release: M <- M / (0.8 N)), so that M does not grow geometrically with the rounds.
                    # N is the pattern's neighbour count (4 for four_connected, whatever `neighbors` says).
                    res.M = res.M / (0.8 * max(nominal_neighbors(s), 1))
                if cv is not None and not cv.decoupled:
                    for _ in range(int(s.spatial_update_rounds) - 1):
                        k = center.spatial_pass()
                        res.F = spatial_update(res.F, links, k if cv.center_k else 1.0)
                        ks.append(k)
            if center is not None:
                stats["restir_pt.center_weight"] = ks
            stats["restir_pt.spatial_shifts"] = dom.spatial_shift_count
            ctx.timed("spatial", t0)
        est = res.F if cv is not None else res.estimate()
        color = finite_or_zero(cand.emitted + est + cand.extra, frame.guards, "restir_pt.color")
        # The reuse state as it stands (references, nothing computed): config.REUSE_AOVS.
        diag = {"confidence": res.M, "weight": res.W, "valid": prim.valid, "reused": used,
                "centre_weight": None if center is None else (float(ks[-1]) if s.spatial else 1.0)}
        kept = PTState(reservoir=res, prim=prim, camera=camera, center=center)
        if s.duplication_map:
            t0 = time.perf_counter()
            dup = duplication_counts(res)
            kept.dup = dup.clamp(max=32767).to(torch.int16)
            stats["restir_pt.duplication_mean"] = float(dup.to(torch.float32).mean())
            ctx.timed("duplication", t0)
        if s.compact_reservoirs:
            t0 = time.perf_counter()
            key = frame.sampler.key(torch.arange(res.W.shape[0], device=res.W.device), COMPACT_ROUNDING)
            kept.reservoir = res.compact(key, values=cv is not None)
            kept.prim = CompactVBuffer.encode(prim)
            ctx.timed("compact", t0)
        stats["reservoir.path_bytes_per_pixel"] = state_bytes_per_pixel(kept, res.W.shape[0])
        return FrameOutput(color, kept, stats, diag)
