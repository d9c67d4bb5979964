"""Struct-of-tensors reservoirs: streaming RIS, merges, finalisation and MIS weights.

One reservoir type serves every reuse method (ReSTIR DI, ReSTIR PT, the control variates). The sample
``y`` is a *generic payload*: a dict of ``(N, ...)`` tensors (a light point ``{"tri", "bary"}`` for DI,
path records for PT). Nothing here looks inside it; the functions only select rows.

Notation of docs/algorithm.md: ``p_hat`` is the target function p̂, ``W`` the unbiased contribution
weight, ``M`` the confidence, ``F`` the accumulated colour estimate (control variate) F_i.

Random numbers come in as arguments (``u``), never drawn inside, so that every decision is a pure
function of the counter-based sampler (:mod:`torch_restcv.sampling.rng`).

Guards (docs/algorithm.md section 7, ``PathReservoir.slang`` / DI ``Reservoir.slang``):

* a candidate with w NaN, inf, <= 0 is not added and never selected (``add`` / ``merge*``);
* ``finalize_ris``: p̂ = 0 or M = 0 -> W = 0; ``finalize_gris``: p̂ = 0 -> W = 0;
* W negative or non-finite -> 0 (``Reservoir.unpack``, temporal and spatial passes);
* F is only increased by finite values (``add``, ``mergeWithResamplingMIS``): the CV passes drop a
  non-finite term (``integrators.passes.CVMerge``, the domains' temporal updates);
* pairwise MIS (``integrators.screen``): a zero denominator gives weight 0 (the canonical weight is
  1 when q = 0);
* ``w_sum`` is accumulated in float64 (:func:`update`, :func:`resample`) and stored as float32
  saturated at 3.4e38 (``numerics.saturate_f32``, counted as ``reservoir.w_sum_overflow`` where a
  ``guards`` is passed): a float32 sum of a few huge finite weights would become inf and zero W;
  the finalisers divide in float64 (W overflowing float32 is counted and zeroed by clean_weight);
* confidence is never a guard: a merge adds the neighbour's whole M, empty or not, so that M stays
  a function of geometry and candidate counts (``cv.py``, "Unbiasedness"; counting only non-empty
  neighbours made M, and the next frame's MIS / CV weights, depend on sampled values: biased).

Reduced-precision storage (``RenderConfig.precision``): :meth:`Reservoir.store` casts W, F and p̂
(``numerics.pack``); indexing a stored reservoir returns float32 rows. y (light point: triangle
index, barycentrics), M and w_sum stay as they are (docs/robustness.md).

The ReSTIR PT reservoir :class:`PathReservoir` carries a :class:`~torch_restcv.shift.PathSample`
and the integrand f (RGB) instead of p̂; :func:`resample_paths` is :func:`resample` for it (the same
selection, :func:`select_candidate`).

Example:
    >>> import torch
    >>> res = Reservoir.empty({"x": torch.zeros(2)})
    >>> res = update(res, {"x": torch.tensor([1.0, 2.0])}, torch.tensor([1.0, 0.0]), torch.tensor([0.5, 0.5]),
    ...              p_hat=torch.tensor([2.0, 0.0]))
    >>> finalize_ris(res).W
    tensor([0.5000, 0.0000])
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Optional

import torch

from .numerics import GuardStats, pack, saturate_f32, unpack
from .sampling.lights import luminance
from .struct import TensorStruct, pick_rows

if TYPE_CHECKING:   # the sample types are the methods' (reservoirs only select their rows)
    from .shift.sample import PathSample

__all__ = [
    "ReservoirBatch", "Reservoir", "PathReservoir", "update", "update_rows_", "merge", "resample", "resample_paths", "select_candidate",
    "finalize_ris", "finalize_gris", "contribution_weight", "clean_weight", "select_rows", "path_target",
    "CompactPathReservoir", "stochastic_bf16", "tensor_bytes", "state_bytes_per_pixel",
]

#: Fields cast by :meth:`Reservoir.store` (reduced-precision storage across frames).
STORED_FIELDS = ("W", "F", "p_hat")

Payload = dict  # dict[str, torch.Tensor], every value (N, ...)


def select_rows(mask: torch.Tensor, a: Payload, b: Payload) -> Payload:
    """Per row: payload ``a`` where ``mask`` (N,) else ``b`` (same keys and shapes)."""
    return pick_rows(mask, a, b)


def _get(obj, path: str):
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj


def _replace(obj, path: str, value):
    """``obj`` with the field at dotted ``path`` (e.g. ``sample.rc_L``) replaced by ``value`` (a copy, no tensor copied)."""
    head, _, rest = path.partition(".")
    return dataclasses.replace(obj, **{head: _replace(getattr(obj, head), rest, value) if rest else value})


@dataclass
class ReservoirBatch(TensorStruct):
    """The base of every reservoir type: N reservoirs of one sample type, struct of tensors.

    The fields every type has are declared here once: W (N,) the contribution weight, M (N,) the
    confidence, F (N, 3) the accumulated colour estimate and ``scales`` (keyword-only, last: None for
    a compute batch). A subclass is a dataclass that adds its sample (a payload dict for DI, a
    :class:`~torch_restcv.shift.PathSample` for PT) and its value fields (p̂ or the integrand f),
    and names in ``_stored`` the fields that reduced-precision storage across frames casts
    (``RenderConfig.precision``; a dotted name is a field of the sample). :meth:`store` casts them
    (``numerics.pack``; ``scales`` keeps their float16 scales), indexing or :meth:`load` of a stored batch
    gives float32 rows; everything else (sample geometry, M, integer fields) stays as it is.
    """

    W: torch.Tensor
    M: torch.Tensor
    F: torch.Tensor
    scales: Optional[dict] = dataclasses.field(default=None, kw_only=True)

    _meta = ("scales",)
    _stored: ClassVar[tuple[str, ...]] = ()

    def __getitem__(self, idx):
        """Rows ``idx`` (index tensor, boolean mask or slice); float32 rows of a stored batch."""
        return self.load(idx) if self.scales is not None else super().__getitem__(idx)

    def store(self, dtype: Optional[torch.dtype]):
        """Copy for storage across frames with the ``_stored`` fields cast to ``dtype`` (None: self).

        Cast on store, upcast on load (:meth:`load`, indexing): compute stays float32.
        """
        if dtype is None or self.scales is not None:
            return self
        out, scales = self, {}
        for name in self._stored:
            data, scales[name] = pack(_get(self, name), dtype)
            out = _replace(out, name, data)
        return dataclasses.replace(out, scales=scales)

    def load(self, idx=slice(None)):
        """float32 compute batch of rows ``idx`` of a stored one (``self[idx]`` for a compute one)."""
        if self.scales is None:
            return super().__getitem__(idx)
        rows = super(ReservoirBatch, dataclasses.replace(self, scales=None)).__getitem__(idx)
        for name in self._stored:
            rows = _replace(rows, name, unpack(_get(rows, name), self.scales[name]))
        return rows


@dataclass
class Reservoir(ReservoirBatch):
    """A batch of N reservoirs (one per pixel, or per candidate chain).

    Shapes:
        y:     dict of (N, ...) tensors, the selected sample (payload; meaningless where ``W == 0``
               and ``w_sum == 0``).
        w_sum: (N,) sum of resampling weights during RIS (before finalisation); float32,
               accumulated in float64 and saturated at the float32 maximum.
        W:     (N,) unbiased contribution weight of ``y`` (after finalisation; 0: no sample).
        M:     (N,) confidence (float, may be fractional).
        F:     (N, 3) accumulated colour estimate F_i of the control variates (0 when unused).
        p_hat: (N,) target function of ``y`` at the reservoir's owner, p̂(y) (kept so that
               finalisation and MIS need not re-evaluate it).
        scales: None for a compute reservoir; for one made by :meth:`store`, the float16 scale of
               each stored field (W, F, p̂; ``numerics.pack``).
    """

    y: Payload
    w_sum: torch.Tensor
    p_hat: torch.Tensor

    _stored: ClassVar[tuple[str, ...]] = STORED_FIELDS

    @staticmethod
    def empty(y: Payload, M: float = 0.0) -> "Reservoir":
        """N empty reservoirs; ``y`` gives the payload layout (its values are kept as placeholders)."""
        if not y:
            raise ValueError("Reservoir.empty: the payload needs at least one tensor")
        first = next(iter(y.values()))
        n, dev = first.shape[0], first.device
        for k, v in y.items():
            if v.shape[0] != n:
                raise ValueError(f"Reservoir.empty: payload {k!r} has {v.shape[0]} rows, expected {n}")
        z = torch.zeros(n, device=dev)
        return Reservoir(y=dict(y), w_sum=z, W=z.clone(), M=torch.full((n,), float(M), device=dev),
                         F=torch.zeros(n, 3, device=dev), p_hat=z.clone())

    def target(self) -> torch.Tensor:
        """(N,) p̂ of each reservoir's own sample at its owner."""
        return self.p_hat

    def scatter(self, idx: torch.Tensor, src: "Reservoir") -> "Reservoir":
        """Copy with rows ``idx`` (K,) replaced by ``src`` (K rows)."""
        out = self.clone()
        out.scatter_(idx, src)
        return out


# ---- guards ----------------------------------------------------------------------------------
def clean_weight(w: torch.Tensor, guards: Optional[GuardStats] = None, site: str = "reservoir.w") -> torch.Tensor:
    """``w`` with NaN, inf and negative entries set to 0 (release: W < 0, NaN or inf -> 0)."""
    bad = ~torch.isfinite(w)
    if guards is not None and guards.count:
        guards.add(site, bad.sum())
    return torch.where(bad | (w < 0), torch.zeros_like(w), w)


# ---- RIS ---------------------------------------------------------------------------------------
def update(res: Reservoir, y: Payload, w: torch.Tensor, u: torch.Tensor, p_hat: Optional[torch.Tensor] = None,
           M=1.0, guards: Optional[GuardStats] = None) -> Reservoir:
    """Streaming RIS step: add candidate ``y`` with resampling weight ``w``.

    The candidate replaces the current sample with probability ``w / w_sum`` (``w_sum`` after adding
    ``w``), decided by ``u < w / w_sum`` with the given uniforms. Weighted reservoir sampling
    (Chao 1982); over a stream this selects candidate k with probability w_k / sum w.

    Args:
        res: N reservoirs.
        y: candidate payload, (N, ...) per key.
        w: (N,) resampling weights; NaN, inf or <= 0: not added, not selected.
        u: (N,) uniforms in [0, 1).
        p_hat: (N,) target of the candidate at the owner (stored with the selection).
        M: confidence added, a float or (N,) tensor (1 for a fresh candidate).
        guards: counts ``reservoir.w_sum_overflow`` (sums saturated at the float32 maximum).

    Returns:
        The updated reservoirs (a new object; ``res`` is not modified).
    """
    w = clean_weight(w).to(torch.float64)
    w_sum = res.w_sum.to(torch.float64) + w   # float64: float32 sums of huge weights overflow
    take = (w > 0) & (u.to(torch.float64) * w_sum < w)
    ph = res.p_hat if p_hat is None else torch.where(take, p_hat.to(res.p_hat.dtype), res.p_hat)
    w_sum = saturate_f32(w_sum, guards, "reservoir.w_sum_overflow")
    return Reservoir(y=select_rows(take, y, res.y), w_sum=w_sum, W=res.W, M=res.M + M, F=res.F, p_hat=ph)


def update_rows_(res: Reservoir, idx: torch.Tensor, y: Payload, w: torch.Tensor, u: torch.Tensor,
                 p_hat: Optional[torch.Tensor] = None, guards: Optional[GuardStats] = None) -> Reservoir:
    """In place, :func:`update` of the rows ``idx`` (K,) with K candidates ``y``, ``w``, ``u``,
    ``p_hat``, adding no confidence (the caller adds M). Only ``w_sum`` of every row and y, p̂ of
    the rows that take their candidate are written: an accumulator over many sub-batches, without
    a gather and write-back of whole reservoirs. Its tensors must not be shared. Returns ``res``.
    """
    w = clean_weight(w).to(torch.float64)
    # (index_select / index_copy_: the same values as indexing, several times cheaper on the CPU)
    w_sum = res.w_sum.index_select(0, idx).to(torch.float64) + w
    take = (w > 0) & (u.to(torch.float64) * w_sum < w)
    res.w_sum.index_copy_(0, idx, saturate_f32(w_sum, guards, "reservoir.w_sum_overflow").to(res.w_sum.dtype))
    sel = torch.nonzero(take).flatten()     # one compaction for every field (a boolean index is one each)
    rows = idx.index_select(0, sel)
    if p_hat is not None:
        res.p_hat.index_copy_(0, rows, p_hat.index_select(0, sel).to(res.p_hat.dtype))
    for k, v in res.y.items():
        v.index_copy_(0, rows, y[k].index_select(0, sel).to(v.dtype))
    return res


def merge(res: Reservoir, other: Reservoir, w: torch.Tensor, u: torch.Tensor, p_hat: Optional[torch.Tensor] = None,
          guards: Optional[GuardStats] = None) -> Reservoir:
    """Merge reservoir ``other`` into ``res`` as one candidate of resampling weight ``w``.

    ``w`` is the GRIS weight of ``other.y`` at the owner of ``res``, e.g. ``p̂_i(T y_j) J W_j m_j``.
    The confidence ``other.M`` is added whatever ``w`` is (an empty neighbour still counts: M must
    not depend on sampled values). ``F`` is left to the caller (its update is method
    specific).
    """
    return update(res, other.y, w, u, p_hat=p_hat, M=other.M, guards=guards)


def resample(y: Payload, w: torch.Tensor, u: torch.Tensor, p_hat: Optional[torch.Tensor] = None,
             M: Optional[torch.Tensor] = None, guards: Optional[GuardStats] = None) -> Reservoir:
    """RIS over K candidates at once: the batched equivalent of K :func:`update` calls.

    Args:
        y: candidate payloads, each (N, K, ...).
        w: (N, K) resampling weights (cleaned like :func:`update`).
        u: (N,) one uniform per reservoir; candidate k is chosen with probability w_k / sum w
            (inverse CDF of the running sum).
        p_hat: (N, K) targets of the candidates.
        M: (N,) confidence of the result (default K).
        guards: counts ``reservoir.w_sum_overflow`` (sums saturated at the float32 maximum).

    Returns:
        N reservoirs with ``w_sum`` = sum of weights, ``W`` = 0 (call a finaliser), ``F`` = 0.
    """
    n, k = w.shape
    idx, w_sum = select_candidate(w, u)
    # Row i's candidate idx_i: element i k + idx_i of the flattened (n k) candidates (index_select, the values
    # of v[rows, idx], several times cheaper on the CPU)
    flat = torch.arange(n, device=w.device) * k + idx
    sel = {key: v.reshape((n * k,) + v.shape[2:]).index_select(0, flat) for key, v in y.items()}
    z = torch.zeros(n, device=w.device)
    ph = z if p_hat is None else torch.where(w_sum > 0, p_hat.reshape(n * k).index_select(0, flat).to(z.dtype), z)
    m = torch.full_like(z, float(k)) if M is None else M.to(z.dtype)
    return Reservoir(y=sel, w_sum=saturate_f32(w_sum, guards, "reservoir.w_sum_overflow"), W=z.clone(), M=m, F=torch.zeros(n, 3, device=w.device), p_hat=ph)


def select_candidate(w: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The RIS selection of :func:`resample` and :func:`resample_paths`: candidate k of each row with
    probability w_k / Σ w (inverse CDF of the running sum, one uniform per row).

    Args:
        w: (N, K) resampling weights; NaN, inf, <= 0 are never picked (:func:`clean_weight`).
        u: (N,) uniforms in [0, 1).

    Returns:
        ``(idx (N,) int64, w_sum (N,) float64)``: the first k with ``u Σw < Σ_{l<=k} w_l`` and
        w_k > 0 (0 where Σw = 0), and the sum of the cleaned weights (float64: float32 sums of
        huge weights overflow; :func:`~torch_restcv.numerics.saturate_f32` stores it).
    """
    w = clean_weight(w).to(torch.float64)
    csum = torch.cumsum(w, dim=1)
    w_sum = csum[:, -1]
    # First k with u * w_sum < csum_k and w_k > 0 (u < 1, so it exists whenever w_sum > 0).
    hit = (u.to(torch.float64)[:, None] * w_sum[:, None] < csum) & (w > 0)
    idx = torch.where(hit.any(1), hit.to(torch.int8).argmax(1), torch.zeros_like(w_sum, dtype=torch.int64))
    return idx, w_sum


def contribution_weight(w_sum: torch.Tensor, p_hat: torch.Tensor, norm=1.0, guards: Optional[GuardStats] = None,
                        site: str = "reservoir.finalize") -> torch.Tensor:
    """The one finaliser: W = w_sum / (p̂(y) norm), 0 where p̂ norm <= 0 or W is not finite. (N,) -> (N,).

    RIS (Talbot et al. 2005, eq. 3): ``norm`` = M, the candidate count. GRIS (Lin et al. 2022, eq. 4.1):
    the MIS weights are in ``w_sum`` and ``norm`` is 1, or N_v + 1 for pairwise MIS (eq. 5.4). The
    quotient is taken in float64 and rounded once to float32, which is the correctly rounded float32
    quotient (float64 has more than 2 x 24 + 2 bits), so W is the same as a float32 division; a W that
    overflows float32 is counted at ``site`` and zeroed.
    """
    den = p_hat * norm
    ok = den > 0
    W = (w_sum.to(torch.float64) / torch.where(ok, den, torch.ones_like(den)).to(torch.float64)).to(p_hat.dtype)
    return clean_weight(torch.where(ok, W, torch.zeros_like(W)), guards, site)


def finalize_ris(res: Reservoir, p_hat: Optional[torch.Tensor] = None, guards: Optional[GuardStats] = None) -> Reservoir:
    """RIS contribution weight ``W = w_sum / (p̂(y) M)`` (:func:`contribution_weight` with norm M).

    ``p_hat`` defaults to ``res.p_hat``.
    """
    ph = res.p_hat if p_hat is None else p_hat
    W = contribution_weight(res.w_sum, ph, res.M, guards, "reservoir.finalize_ris")
    return Reservoir(y=res.y, w_sum=res.w_sum, W=W, M=res.M, F=res.F, p_hat=ph)


def finalize_gris(res: Reservoir, p_hat: Optional[torch.Tensor] = None, norm=1.0,
                  guards: Optional[GuardStats] = None) -> Reservoir:
    """GRIS contribution weight ``W = w_sum / (p̂(y) norm)`` (MIS weights already in ``w``;
    :func:`contribution_weight`), e.g. ``norm`` = N_v + 1 for pairwise MIS."""
    ph = res.p_hat if p_hat is None else p_hat
    W = contribution_weight(res.w_sum, ph, norm, guards, "reservoir.finalize_gris")
    return Reservoir(y=res.y, w_sum=res.w_sum, W=W, M=res.M, F=res.F, p_hat=ph)


# ---- The ReSTIR PT reservoir ---------------------------------------------------------------------
#: Fields cast by :meth:`PathReservoir.store`: f, W, F and the cached suffix radiance ``sample.rc_L``.
PATH_STORED_FIELDS = ("f", "W", "F", "sample.rc_L")


def path_target(f: torch.Tensor) -> torch.Tensor:
    """ReSTIR PT target function p̂ = Rec.709 luminance of the RGB integrand, clamped at 0. (N, 3) -> (N,)."""
    return luminance(f).clamp_min(0.0)


@dataclass
class PathReservoir(ReservoirBatch):
    """One ReSTIR PT reservoir per pixel (docs/algorithm.md 1.1). p̂ = :func:`path_target` (f).

    Reduced-precision storage across frames (``RenderConfig.precision``): :meth:`store` casts f, W,
    F and the cached suffix radiance ``sample.rc_L``; indexing a stored reservoir gives float32 rows.
    Everything a shift's Jacobian or geometry reads (rc vertex barycentrics, ``rc_wi``,
    ``light_pdf``, ``jac_*``), M and the integer fields stay as they are.

    Shapes:
        sample: :class:`PathSample` (N lanes), the selected path y.
        f:      (N, 3) integrand f_i(y) at the owner pixel (primary sample space, RGB).
        W:      (N,) unbiased contribution weight.
        M:      (N,) confidence.
        F:      (N, 3) accumulated colour estimate F_i (sum over the candidates' events / M);
                carried for ReSTCV, untouched by the Disable mode's reuse.
        p_hat:  None (p̂ = lum(f)), or (N,) the exact p̂ of a reservoir decoded from
                :class:`CompactPathReservoir` (its f is a stochastically rounded value).
        scales: None for a compute reservoir; for one made by :meth:`store`, the float16 scale of
                each stored field (``numerics.pack``).
    """

    sample: PathSample
    f: torch.Tensor
    p_hat: Optional[torch.Tensor] = None

    _stored: ClassVar[tuple[str, ...]] = PATH_STORED_FIELDS

    def target(self) -> torch.Tensor:
        """(N,) p̂ = lum(f) of each reservoir's own path at its owner pixel (the stored float32 p̂ of a
        reservoir decoded from :class:`CompactPathReservoir`, whose f is rounded)."""
        return path_target(self.f) if self.p_hat is None else self.p_hat

    def estimate(self) -> torch.Tensor:
        """(N, 3) f(y) W, the Disable-mode pixel estimate."""
        r = self.load() if self.scales is not None else self
        return r.f * r.W.unsqueeze(-1)

    def nbytes(self) -> int:
        """Bytes held by the reservoir's tensors (storage size across frames)."""
        return tensor_bytes(self)

    def compact(self, key: torch.Tensor, values: bool = True) -> "CompactPathReservoir":
        """:class:`CompactPathReservoir` of these reservoirs; ``key`` (N,) int64 the per-lane RNG keys
        of the stochastic rounding, ``values`` False drops f and F (the Disable mode reads neither)."""
        return CompactPathReservoir.encode(self, key, values)


def resample_paths(u: torch.Tensor, weights: list[torch.Tensor], samples: list[PathSample], fs: list[torch.Tensor],
                   guards: Optional[GuardStats] = None):
    """:func:`resample` over C path candidates given as lists (the C candidates of ReSTIR PT's passes).

    Args:
        u: (N,) uniforms.  weights: C tensors (N,) of resampling weights (non-finite / <= 0: never
        picked).  samples, fs: the C candidates and their integrands at the target pixel.
        guards: counts ``restir_pt.w_sum_overflow`` (totals saturated at the float32 maximum).

    Returns:
        ``(w_sum (N,), sample, f (N, 3))`` of the selected candidate (candidate 0 where w_sum = 0);
        w_sum is float32, summed in float64.
    """
    idx, total = select_candidate(torch.stack(weights, 1), u)
    sel_s, sel_f = samples[0], fs[0]
    for c in range(1, len(samples)):
        take = idx == c
        sel_s = samples[c].where(take, sel_s)
        sel_f = torch.where(take.unsqueeze(-1), fs[c], sel_f)
    return saturate_f32(total, guards, "restir_pt.w_sum_overflow"), sel_s, sel_f


# ---- Compact storage across frames (docs/methods.md "Compact reservoirs") -----------------------------
_U32 = 0xFFFFFFFF


def tensor_bytes(obj, rows: Optional[int] = None, _seen: Optional[set] = None) -> int:
    """Bytes of the tensors reachable from ``obj`` (dataclass fields, dicts, lists, tuples), each
    storage counted once; with ``rows`` only tensors whose first dimension is ``rows`` (the
    per-pixel state: a camera's matrices or a scalar are not counted)."""
    seen = set() if _seen is None else _seen
    if isinstance(obj, torch.Tensor):
        ident = (obj.data_ptr(), obj.numel(), obj.dtype)
        if ident in seen or (rows is not None and (obj.dim() == 0 or obj.shape[0] != rows)):
            return 0
        seen.add(ident)
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(tensor_bytes(v, rows, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(tensor_bytes(v, rows, seen) for v in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return sum(tensor_bytes(getattr(obj, f.name), rows, seen) for f in dataclasses.fields(obj))
    return 0


def state_bytes_per_pixel(state, pixels: int) -> float:
    """``frame.stats['reservoir.bytes_per_pixel']``: the bytes of the per-pixel tensors of a reuse
    method's state kept for the next frame (:func:`tensor_bytes` with ``rows`` = pixels; each storage
    once), divided by the pixels. ReSTIR PT: the path reservoirs (sample, f, W, M, F), the V-buffer,
    the duplication map and the ReSTIR DI state of the direct light (its reservoirs and V-buffer
    shading data); ReSTIR DI: its reservoirs and V-buffer. Not counted: the camera and scalars (the
    centre weight's recursion), and last frame's scene when shapes move (the Renderer's)."""
    return tensor_bytes(state, rows=int(pixels)) / max(int(pixels), 1)


def stochastic_bf16(x: torch.Tensor, bits: torch.Tensor) -> torch.Tensor:
    """float32 ``x`` rounded to bfloat16 *stochastically*: to the bfloat16 neighbour above |x| with
    probability (|x| - lo) / (hi - lo), else below, so that E[result] = x exactly (an unbiased
    rounding; one rounding moves x by at most 2^-7 |x|, or the subnormal step 2^-133). ``bits`` (x's shape) are uniform
    integers in [0, 2^16), independent of x.

    bfloat16 is the top half of a float32, and within a binade the float32 grid is uniform: adding
    the 16 random bits to |x|'s bit pattern and truncating rounds up exactly with that probability.
    A carry into the infinity exponent (|x| within 2^-8 of the float32 maximum) truncates instead.
    Zeros, bfloat16-representable values, signs and NaN are kept.
    """
    u = x.contiguous().view(torch.int32).to(torch.int64) & _U32
    sign, mag = u & 0x80000000, u & 0x7FFFFFFF
    up = ((mag + (bits.to(torch.int64) & 0xFFFF)) >> 16) << 16
    trunc = (mag >> 16) << 16
    mag = torch.where((up >= 0x7F800000) & (mag < 0x7F800000), trunc, torch.where(mag > 0x7F800000, mag, up))
    out = (sign | mag)
    out = torch.where(out >= 1 << 31, out - (1 << 32), out).to(torch.int32)
    return out.view(torch.float32).to(torch.bfloat16)


def _bits16(key: torch.Tensor, slot: int, width: int) -> torch.Tensor:
    """(N, width) independent 16-bit integers of the lanes' keys ``key`` (N,) for field ``slot``."""
    from .sampling.rng import mix32

    k = mix32(key.to(torch.int64) ^ (0x9E3779B9 * (slot + 1) & _U32))
    ch = torch.arange(width, device=key.device, dtype=torch.int64)
    return mix32(k[:, None] ^ mix32(ch + 0x68E31DA4)[None, :]) >> 16


@dataclass
class CompactPathReservoir(TensorStruct):
    """:class:`PathReservoir` as it is kept between frames with ``pt_reuse.compact_reservoirs``.

    Per lane (bytes): ``key`` int32 (4; the uint32 RNG key, bit for bit); ``code`` int32 (4; n, rc and
    the three end flags packed: n | rc << 11 | nee << 22 | env << 23 | delta << 24, exact for
    n < 2048 > the 1024 vertices of an unbounded path); ``rc_prim`` int32 (4); ``path`` (N, 12) the
    sample's float fields as they are, float32 (48: rc_bary 8, rc_wi 12, rc_L 12, light_pdf, jac_pk,
    jac_pr, jac_geo 16; :attr:`PATH_FIELDS`); ``p_hat`` float32 (4, exact); ``W`` bfloat16 (2) and ``f``, ``F`` bfloat16 (6 + 6, None when
    ``values`` is off), stochastically rounded (:func:`stochastic_bf16`); ``M`` float16 (2, rounded to
    nearest). 68 B without f, F (Disable), 80 B with them, against 115 B of the float32 / int64 layout.

    Why it is unbiased (docs/methods.md "Compact reservoirs"): the fields that *define* the path (what
    a shift replays and reconnects to, and the source Jacobian terms) and p̂, which the MIS weights
    read beside the shifted targets evaluated in float32, are exact, so the reused path, its
    p̂, J and MIS weights are those of the float32 layout. f, F and W enter every estimate linearly
    with weights that do not depend on them (GRIS: E[g(Y) W] is linear in each input W; the CV
    blends and differences are linear in F and f), so an unbiased rounding (E[round(x) | x] = x,
    independent random bits) keeps every expectation. M is a function of geometry and candidate
    counts; rounding it (deterministically) keeps it one, and both Talbot weights read the same
    rounded M_p, so they still sum to one.
    """

    key: torch.Tensor
    code: torch.Tensor
    rc_prim: torch.Tensor
    path: torch.Tensor
    p_hat: torch.Tensor
    W: torch.Tensor
    M: torch.Tensor
    f: Optional[torch.Tensor] = None
    F: Optional[torch.Tensor] = None

    #: The sample's float32 fields kept as they are, side by side in ``path`` (N, 12): (name, width).
    PATH_FIELDS: ClassVar[tuple] = (("rc_bary", 2), ("rc_wi", 3), ("rc_L", 3), ("light_pdf", 1), ("jac_pk", 1),
                                    ("jac_pr", 1), ("jac_geo", 1))

    @staticmethod
    def encode(res: PathReservoir, key: torch.Tensor, values: bool = True) -> "CompactPathReservoir":
        """Compact copy of ``res`` (a compute batch); ``key`` (N,) int64 keys of the rounding bits."""
        res = res.load() if res.scales is not None else res
        s = res.sample   # n < 2048: the integrator refuses longer paths with the compact layout (no sync here)
        code = s.n | (s.rc << 11) | (s.nee_end.to(torch.int64) << 22) | (s.env_end.to(torch.int64) << 23) \
            | (s.delta_end.to(torch.int64) << 24)
        k = s.key & _U32
        n = k.shape[0]
        path = torch.cat([getattr(s, name).reshape(n, w).to(torch.float32) for name, w in CompactPathReservoir.PATH_FIELDS], 1)
        b = lambda slot, w: _bits16(key, slot, w)  # noqa: E731
        return CompactPathReservoir(
            key=torch.where(k >= 1 << 31, k - (1 << 32), k).to(torch.int32), code=code.to(torch.int32),
            rc_prim=s.rc_prim.to(torch.int32), path=path, p_hat=res.target().to(torch.float32),
            W=stochastic_bf16(res.W.float(), b(0, 1)[:, 0]),
            M=res.M.float().clamp(max=65504.0).to(torch.float16),
            f=stochastic_bf16(res.f.float(), b(1, 3)) if values else None,
            F=stochastic_bf16(res.F.float(), b(2, 3)) if values else None)

    def decode(self) -> PathReservoir:
        """The float32 / int64 compute reservoir (f, F zero where they were not kept; p̂ the exact one)."""
        from .shift.sample import PathSample

        c = self.code.to(torch.int64)
        fields, col = {}, 0
        for name, w in self.PATH_FIELDS:
            v = self.path[:, col:col + w]
            fields[name] = (v if w > 1 else v[:, 0]).contiguous()
            col += w
        sample = PathSample(key=self.key.to(torch.int64) & _U32, n=c & 0x7FF, nee_end=(c >> 22 & 1).bool(),
                            env_end=(c >> 23 & 1).bool(), delta_end=(c >> 24 & 1).bool(), rc=c >> 11 & 0x7FF,
                            rc_prim=self.rc_prim.to(torch.int64), **fields)
        n = c.shape[0]
        zero3 = lambda: torch.zeros(n, 3, device=c.device)  # noqa: E731
        return PathReservoir(sample=sample, f=zero3() if self.f is None else self.f.float(), W=self.W.float(),
                             M=self.M.float(), F=zero3() if self.F is None else self.F.float(), p_hat=self.p_hat)

    def store(self, dtype) -> "CompactPathReservoir":
        """Already compact: ``RenderConfig.precision`` adds nothing."""
        return self
