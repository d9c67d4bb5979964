"""Render configuration: one pydantic model, the single source for the Python API, YAML and CLI.

Each field carries a description; ``torch-restcv render --help`` and the docs read them from here.
"""
from __future__ import annotations

from typing import Annotated, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .errors import ConfigError
from .methods import METHODS

__all__ = ["RenderConfig", "ReuseSettings", "DISettings", "PTReuseSettings", "METHODS", "parse_config"]

#: ``RenderConfig.method`` choices: the names of :data:`torch_restcv.methods.METHOD_TABLE`.
Method = Literal[METHODS]  # type: ignore[valid-type]


# ---- The settings every reuse pass reads (integrators/passes.py) ---------------------------------------
# One definition of each shared field's type, bounds and description. Each settings class declares the
# field at its own place with its own default (DI and PT differ in both), so their field order, defaults,
# descriptions and validation are those they always had.
HistoryCap = Annotated[float, Field(gt=0, description="Temporal M cap, in multiples of the current reservoir's M.")]
NeighborCount = Annotated[int, Field(ge=0, le=16)]
ReuseRadius = Annotated[float, Field(gt=0)]
NeighborPattern = Annotated[Literal["disk", "four_connected", "reciprocal"], Field(description="Neighbours: disk (R2-sequence disk offsets with a random per-pixel start), four_connected (the 4 adjacent pixels), or reciprocal (Lin, Kettunen, Wyman 2025: slot k pairs (x, y) with (x XOR a_k, y XOR b_k) for a random nonzero mask per slot and frame, a_k, b_k < 2^ceil(log2(radius)); a pair is accepted at both ends or neither and its two shifts serve both pixels: half the spatial shifts and visibility rays of disk at the same `neighbors`; docs/methods.md 'Reciprocal neighbours').")]
NormalThreshold = Annotated[float, Field(ge=-1, le=1, description="Reuse rejection: minimum dot product of the shading normals.")]
DepthThreshold = Annotated[float, Field(gt=0, description="Reuse rejection: maximum relative difference of camera distances.")]
CenterWeight = Annotated[Optional[float], Field(gt=0)]


class ReuseSettings(BaseModel):
    """Base of the reuse methods' settings: what :func:`~torch_restcv.integrators.passes.temporal_pass` and
    :func:`~torch_restcv.integrators.passes.spatial_pass` read.

    Every subclass has ``temporal``, ``spatial`` (bool), ``history`` (:data:`HistoryCap`), ``neighbors``,
    ``radius``, ``pattern`` (:data:`NeighborPattern`), ``normal_threshold``, ``depth_threshold`` and
    ``center_weight``, declared with the shared types above at its own position and with its own defaults.
    Unknown keys are rejected; assignments are validated.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DISettings(ReuseSettings):
    """ReSTIR DI settings (``method: restir_di`` / ``restcv_di``); defaults follow the release (docs/algorithm.md 6)."""

    light_candidates: int = Field(8, ge=0, le=1024, description="Power-proportional light samples per pixel in the initial RIS (the release: 32; 8 is cheaper at equal error, see restir_di).")
    bsdf_candidate: bool = Field(True, description="Add one BSDF sample to the initial RIS (balance-heuristic MIS with the light samples).")
    environment_candidates: bool = Field(True, description="With a samplable environment map: light candidates are environment directions with pt's NEE probability (1/2, or 1 without area emitters) and escaped BSDF candidates are resampled (False: the environment by BSDF sampling alone, unresampled).")
    delta_candidates: bool = Field(True, description="With point / spot / directional lights: half of the light candidates (all without other lights) are delta lights chosen by power, resampled and reused like the other light samples (False: one delta-light NEE sample per pixel added unresampled, as pt).")
    target: Literal["auto", "luminance", "proxy"] = Field("auto", description="Target p_hat: luminance of the unshadowed f*Le*G, or the paper's scalar proxy (albedo-normalised diffuse + GGX lobes); auto: proxy with the DI control variate (restcv_di and the direct light of the CV path methods: its F needs a target that covers the diffuse proxy lobe), luminance without.")
    temporal: bool = Field(True, description="Temporal reuse of the reprojected previous reservoir.")
    spatial: bool = Field(True, description="Spatial reuse from random neighbours.")
    compact_vbuffer: bool = Field(False, description="Keep last frame's shaded V-buffer (about 290 B per pixel) as its triangle and barycentrics (12 B) and shade it again for the temporal pass: the same frames bit for bit, one V-buffer shading more per frame. On for the direct light of the path methods with pt_reuse.compact_reservoirs (docs/methods.md, 'Compact reservoirs').")
    history: HistoryCap = 20.0
    neighbors: NeighborCount = Field(5, description="Spatial neighbours per pixel.")
    radius: ReuseRadius = Field(5.0, description="Spatial reuse radius in pixels (the release: 30 at 1080p; 5 wins at equal time at 64-256 px, docs/methods.md 'Spatial reuse radius').")
    pattern: NeighborPattern = "disk"
    normal_threshold: NormalThreshold = 0.5
    depth_threshold: DepthThreshold = 0.1
    center_weight: CenterWeight = Field(None, description="restcv_di: centre weight of the spatial CV merge (default: supplement eq. 7 for 0.8 x neighbors).")


class PTReuseSettings(ReuseSettings):
    """ReSTIR PT settings (``method: restir_pt``); defaults follow the release (docs/algorithm.md 6)."""

    candidates: int = Field(1, ge=1, le=64, description="Candidate paths per pixel per frame (M of the fresh reservoir).")
    direct: Literal["auto", "restcv_di", "restir_di", "reservoir", "unresampled"] = Field(
        "auto", description="Direct light at the primary hit (path length 2): restcv_di / restir_di (ReSTIR DI, with or without the DI control variate; the path reservoir then holds lengths >= 3), reservoir (resampled inside the path reservoir), unresampled (added as plain NEE + BSDF MIS). auto: restcv_di for the CV modes, restir_di for restir_pt (docs/algorithm.md 0).")
    shift: Literal["hybrid", "reconnection", "random_replay"] = Field("hybrid", description="Shift mapping: hybrid (replay to the rc vertex, then reconnect), reconnection (always at x_2), random_replay.")
    roughness_threshold: float = Field(0.2, ge=0, le=1, description="reconnection: roughness: a vertex is rough when its BSDF roughness exceeds this (and its lobe is not delta).")
    near_field_distance: float = Field(0.1, ge=0, description="reconnection: roughness: the reconnection edge must be at least this long (world units).")
    jacobian_rejection: Optional[float] = Field(None, gt=0, description="Reject shifts with max(J, 1/J) > 1 + this (None: off; the release uses 10 for animated scenes).")
    temporal: bool = Field(True, description="Temporal reuse of the reprojected previous reservoir (Talbot MIS).")
    history: HistoryCap = 20.0
    spatial: bool = Field(True, description="Spatial reuse (pairwise MIS).")
    neighbors: NeighborCount = Field(3, description="Spatial neighbours per pixel (disk pattern).")
    radius: ReuseRadius = Field(3.0, description="Spatial reuse radius in pixels (disk and reciprocal patterns; the release: 20 at 1080p; 3 wins at equal time at 64-256 px, docs/methods.md 'Spatial reuse radius').")
    pattern: NeighborPattern = "disk"
    spatial_rounds: int = Field(1, ge=1, le=8, description="Spatial reuse rounds per frame.")
    normal_threshold: NormalThreshold = 0.5
    depth_threshold: DepthThreshold = 0.1
    center_weight: CenterWeight = Field(None, description="CV modes: centre weight k of the spatial CV merge (None: the variance recursion of docs/algorithm.md 2.5, -> 1.6 for 3 neighbours).")
    spatial_update_rounds: int = Field(1, ge=1, le=16, description="CV modes: U; U - 1 extra CV-only update rounds with the stored differences after each spatial round (ablation, docs/algorithm.md 2.4).")
    environment_nee: bool = Field(True, description="Candidate paths sample a samplable environment in NEE (MIS with BSDF sampling, as pt does) and their environment ends are resampled and reused by the shifts. false: escapes reach the environment by BSDF sampling only and are added unresampled (the previous behaviour). No effect without an envmap.")
    delta_ends: bool = Field(True, description="Candidate paths' NEE events at delta lights (point / spot / directional) are resampled and reused by the shifts like area-light ends (the light is kept, |J| = 1 when it is the reconnection vertex). false: they are added unresampled (the previous behaviour). No effect without delta lights.")
    compact_reservoirs: bool = Field(False, description="Keep the path reservoirs and the V-buffer between frames in a compact layout (docs/methods.md 'Compact reservoirs'): integers packed into int32, the path's geometry and Jacobian terms and p_hat exact float32, W / f / F bfloat16 with unbiased stochastic rounding, M float16, the V-buffer as triangle + barycentrics (positions, normals, depth and view direction recomputed exactly), and ReSTIR DI's shaded V-buffer beside it the same way (di.compact_vbuffer). About 0.3x the bytes per pixel of frame.stats['reservoir.bytes_per_pixel'] with the direct light from ReSTIR DI, 0.43-0.49x without; the estimator keeps its expectation.")
    duplication_map: bool = Field(False, description="Count, after spatial reuse, how many pixels hold each pixel's sample (a duplication map d, frame.stats['restir_pt.duplication_mean']) and use it in the next frame's temporal reuse to break up duplicated history, with g(d) = 1 / (1 + duplication_strength (d - 1)) (docs/methods.md 'Duplication maps'; off by default). duplication_mode says how.")
    duplication_strength: float = Field(1.0, ge=0, description="duplication_map: strength s of g(d) = 1 / (1 + s (d - 1)) (0: g = 1, no change).")
    duplication_mode: Literal["cap", "roulette"] = Field("cap", description="duplication_map: cap (the temporal M cap becomes history * g(d) for the history sample's d: fewer frames of a duplicated sample, lower error, but the history weight then depends on the history sample, so the estimate is biased: -0.6 % measured in the Cornell box) or roulette (unbiased: the history joins the resampling with probability g(d), its weight divided by g(d); M and the CV unchanged; its variance grows by orders of magnitude, docs/methods.md 'Duplication maps').")
    candidate_rr: bool = Field(False, description="Russian roulette in the candidate paths, pt's rule (from RenderConfig.rr_depth, survival q = min(max(beta) eta^2, 0.95)). It is part of the candidates' sampling only: an event's RIS weight is p_hat(f)/(p q) and F gets f/(p q), while the stored integrand, every target and every shift stay RR-free (a path that stops is a shorter path; shifts take no roulette decision), so every estimator stays unbiased (docs/methods.md, 'Russian roulette in candidates'). false: candidates are traced to max_depth (the release).")
    reconnection: Literal["roughness", "footprint"] = Field("footprint", description="Hybrid shift's rc-vertex rule (default footprint: it wins at equal time on three of the four bench scenes, docs/methods.md 'Defaults at equal time'): roughness (the release's rule: the first edge with both ends rougher than roughness_threshold and longer than near_field_distance, world units) or footprint (ReSTIR PT Enhanced: the first edge (x_k, x_k+1) whose ray-cone footprint w_k at x_k, grown from the pixel angle by distance and by each vertex's lobe width, satisfies w_k <= footprint_threshold * min(theta_k, theta_k+1) * |x_k+1 - x_k|, theta = min(2 alpha, 1) the lobe width (alpha: GGX-equivalent roughness, 1 for diffuse); scale-invariant, no world-unit threshold; the two thresholds above are then unused). docs/methods.md, Footprint reconnection.")
    footprint_threshold: float = Field(0.25, gt=0, description="reconnection: footprint: tau (dimensionless), the largest ratio of footprint to edge length, in units of the narrower lobe width theta = min(2 alpha, 1), that still reconnects; larger reconnects more often (a diffuse edge needs to be >= 1/tau footprints long). Unused with reconnection: roughness.")


#: AOVs of the reuse state (``Frame.aovs``, (H, W, 1) each): what the reuse methods' integrators report.
REUSE_AOVS = ("confidence", "weight", "disocclusion", "centre_weight")


class RenderConfig(BaseModel):
    """How to render a scene. Unknown keys are rejected so that typos do not pass silently."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    method: Method = Field("pt", description="Estimator: " + ", ".join(METHODS) + " (torch_restcv.methods, docs/methods.md).")
    width: Optional[int] = Field(None, gt=0, le=16384, description="Image width in pixels (default: the scene's film).")
    height: Optional[int] = Field(None, gt=0, le=16384, description="Image height in pixels (default: the scene's film).")
    max_depth: Optional[int] = Field(None, ge=-1, description="Longest path in vertices, Mitsuba's meaning (1: emitters seen directly, 2: direct light, -1: unbounded). Default: the scene file's, else 8.")
    spp: int = Field(1, gt=0, le=1 << 20, description="Independent samples per pixel per frame.")
    seed: int = Field(0, ge=0, lt=1 << 31, description="Base seed; frame f of a sequence uses (seed, f).")
    device: str = Field("cpu", description="Torch device for everything but the Embree ray queries (cpu, cuda, cuda:1, ...).")
    jitter: bool = Field(False, description="Jitter primary rays inside the pixel (box filter). Off: pixel-centre V-buffer, as ReSTIR reuse expects.")
    rr_depth: int = Field(5, ge=1, description="Path vertex index from which Russian roulette may terminate paths (Mitsuba's rr_depth).")
    russian_roulette: bool = Field(True, description="Enable Russian roulette (unbiased) in the path tracer.")
    threads: int = Field(0, ge=0, description="Threads for Embree ray batches (0: all cores).")
    host_allocator: Literal["tuned", "system"] = Field("tuned", description="The C library's allocator for the frame's tensors (torch_restcv/host_allocator.py, docs/performance.md 'The host allocator'): tuned (glibc only; set once per process by the first renderer: freed buffers stay in the heap instead of going back to the kernel, so frames do not page-fault them in again; the process keeps its largest frame's heap) or system (left as the process has it).")
    specialize: bool = Field(True, description="Skip the stages the scene does not need (scene.features: no glossy / delta lobes, textures, environment, single light, static sequence, ...). False forces every stage on (the generic pipeline, for comparisons); the image is the same.")
    aovs: list[Literal["albedo", "normal", "depth", "motion", "color_raw", "confidence", "weight", "disocclusion",
                       "centre_weight"]] = Field(
        default_factory=lambda: ["albedo", "normal", "depth", "motion"], description="Auxiliary buffers to produce (color_raw: the colour before the `negative` policy). The reuse methods also give their reuse state (docs/training-data.md, 'Reuse diagnostics'): confidence (M of the pixel's final reservoir), weight (its contribution weight W), disocclusion (1 where this frame's temporal reuse took no history, 0 where it did) and, for the control-variate methods, centre_weight (k of the last spatial CV merge).")
    negative: Literal["clamp", "keep"] = Field("clamp", description="Negative radiance of the control-variate estimators: clamp (frame.color = max(0, .) per channel, biased upwards by the clamped mass, counted in frame.stats['negative']) or keep (the raw unbiased estimate). Reservoirs are never clamped. docs/negative-pixels.md.")
    pt_reuse: PTReuseSettings = Field(default_factory=PTReuseSettings, description="ReSTIR PT settings (restir_pt, decoupled, stcv, restcv, const_ratio).")
    di: DISettings = Field(default_factory=DISettings, description="ReSTIR DI settings (restir_di, restcv_di).")
    debug_nonfinite: bool = Field(False, description="Raise trc.NumericalError at the first guard that catches a non-finite value (names the guard site and frame). Reads every guard count on the host: slow, for debugging.")
    count_syncs: bool = Field(False, description="Count the host-syncing torch ops of each frame (nonzero, item/int/bool, unique, boolean-mask indexing, ...) and the Embree batches into frame.stats['syncs'] (a torch dispatch mode: slow, for profiling).")
    replicas: int = Field(1, ge=1, le=4096, description="Independent copies of the sequence rendered in one batch (the Python API): frame images get a leading (replicas,) axis. Each copy has its own random numbers and reuses only its own samples, so the copies are independent estimates (variance from their spread; Noise2Noise pairs).")
    replica_seeds: Optional[list[int]] = Field(None, description="The seed of each replica (as many as replicas; each in [0, 2^31)): replica r then renders bit for bit what a render with seed replica_seeds[r] and one replica renders (the same random numbers; only its own samples are reused), so R seeds of a dataset or a bench render as one wavefront. None: the replicas are keyed by their band of the film under the one seed.")
    compile: Literal["off", "on", "auto"] = Field("off", description="torch.compile of the fixed-shape stages (inductor; integrators/compiled.py): the bounce engine's (interaction, NEE with its shadow rays, BSDF sampling) and the hybrid shift's (the reconnection with its visibility ray, one replayed prefix vertex with its continuation ray; Embree's queries as custom ops inside the graphs); multi-kind material tables dispatch masked inside the graphs (materials/surface.py); a stage dynamo cannot capture falls back to eager (frame.stats['compile.eager']). off (eager), on (compiled from the first frame that calls a stage, which carries the compile time: 7-18 s with a warm inductor cache for the bounce stages plus about 2 s for the shift's, 20-65 s cold: frame.stats['time.compile']), auto (eager for the first 400 frames of a renderer, then compiled: on the CPU the compile pays back only over long sequences). Images equal the eager ones to float rounding. docs/performance.md.")
    count_kernels: bool = Field(False, description="Count each frame's aten ops and, with compiled stages, the compiled graphs' calls and kernels into frame.stats['kernels.*'] (torch_restcv/profile.py: a torch dispatch mode, slow, for profiling; nothing installed when off).")
    precision: Literal["float32", "float16", "bfloat16"] = Field("float32", description="Storage precision of the ReSTIR DI / PT reservoirs kept across frames (cast on store, float32 on load; compute stays float32). float16 uses a per-tensor power-of-two scale.")

    def __init__(self, **data):
        try:
            super().__init__(**data)
        except ValidationError as e:
            err = ConfigError(format_validation_error(e, "RenderConfig"))
            err.validation_error = e  # keeps the field paths when pydantic re-wraps this error
            raise err from None

    @model_validator(mode="after")
    def _check_reuse_aovs(self):
        from .methods import method_info

        info = method_info(self.method)
        asked = [a for a in self.aovs if a in REUSE_AOVS]
        if asked and info.reuses == "none":
            raise ValueError(f"aovs: {asked} are the reuse state of a reuse method; method {self.method!r} reuses nothing")
        if "centre_weight" in self.aovs and info.cv_mode is None:
            raise ValueError(f"aovs: centre_weight is the control variate's centre weight; method {self.method!r} has none")
        return self

    @model_validator(mode="after")
    def _check_replica_seeds(self):
        if self.replica_seeds is not None:
            if len(self.replica_seeds) != self.replicas:
                raise ValueError(f"replica_seeds: {len(self.replica_seeds)} seeds for replicas={self.replicas} "
                                 f"(give one seed per replica)")
            bad = [x for x in self.replica_seeds if not 0 <= int(x) < (1 << 31)]
            if bad:
                raise ValueError(f"replica_seeds: seeds must be in [0, 2^31), got {bad}")
        return self

    @field_validator("compile", mode="before")
    @classmethod
    def _yaml_switch(cls, v):
        # YAML 1.1 reads a bare on / off (a job file's `compile: on`, `--set render.compile=off`) as a bool.
        return {True: "on", False: "off"}.get(v, v) if isinstance(v, bool) else v

    @field_validator("device")
    @classmethod
    def _check_device(cls, v: str) -> str:
        # "cpu" needs no torch: validating a job file (and reporting its errors) must not pay torch's
        # import (seconds); any other device string is parsed and checked by torch itself.
        if v == "cpu":
            return v
        import torch

        try:
            d = torch.device(v)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"not a torch device: {v!r}") from e
        if d.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {v!r} requested but CUDA is not available")
        return v


def format_validation_error(e: ValidationError, source: str, prefix: str = "") -> str:
    """One line per bad field: ``source: prefix.key.path: what was expected (got value)``."""
    lines = []
    for err in e.errors():
        inner = getattr((err.get("ctx") or {}).get("error"), "validation_error", None)
        path = ".".join(str(p) for p in err["loc"])
        if inner is not None:  # a nested model's own ConfigError: report its fields, not the wrapper
            lines.append(format_validation_error(inner, source, prefix + (path + "." if path else "")))
            continue
        loc = prefix + (path or "<root>")
        lines.append(f"{source}: {loc}: {err['msg']} (got {err.get('input')!r})")
    return "\n".join(lines)


def parse_config(data: dict, source: str = "<config>", model=RenderConfig, prefix: str = ""):
    """Validate ``data`` into ``model``; raise :class:`ConfigError` naming ``source`` and each bad field.

    ``prefix`` (e.g. ``"render."``) is put before every field path, for sections of a larger file.
    """
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, source, prefix)) from None
