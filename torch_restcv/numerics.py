"""Numerical guards, in one place (docs/algorithm.md section 7 lists the reference guards they mirror).

Every guard returns the cleaned tensor; ``GuardStats`` counts what each guard caught so that
``frame.stats["nonfinite"]`` shows trouble instead of a silently clamped image. The table of all
guard sites (guard -> where -> counter -> test) is docs/robustness.md.

Guards sit where a value is *produced* (a pdf, a target, a Jacobian, an MIS weight, a throughput),
not on the final image: a NaN caught late has already poisoned a reservoir that lives for 20 frames.

With ``RenderConfig.debug_nonfinite`` the Renderer builds ``GuardStats(debug=True, frame=f)``: the
first guard that catches a non-finite value raises :class:`~torch_restcv.errors.NumericalError`
naming its site and the frame. That reads every count on the host (one device sync per guard
site), so it is a debugging mode, not a production one.

Reduced-precision *storage* (``RenderConfig.precision``) also lives here: :func:`pack` /
:func:`unpack` cast a tensor for storage across frames and back to float32 for compute.

Example:
    >>> import torch
    >>> g = GuardStats()
    >>> finite_or_zero(torch.tensor([[1.0, float("nan"), 0.0], [2.0, 2.0, 2.0]]), g, "demo")
    tensor([[0., 0., 0.],
            [2., 2., 2.]])
    >>> g.as_dict()
    {'demo': 1}
    >>> balance_heuristic(torch.tensor([0.0, 1.0]), torch.tensor([0.0, 3.0]))
    tensor([0.0000, 0.2500])
"""
from __future__ import annotations

from collections import defaultdict
from typing import Optional

import torch

from .errors import ConfigError, NumericalError

__all__ = [
    "safe_div", "safe_sqrt", "tiny", "finite_rows", "finite_or_zero", "nan_to_zero", "positive_or_zero", "balance_heuristic",
    "safe_normalize", "jacobian_valid",
    "saturate_f32", "GuardStats", "F32_MAX", "PRECISIONS", "storage_dtype", "pack", "unpack",
]

#: Largest finite float32: sums of resampling weights are accumulated in float64 because a few
#: candidates near this (radiance ~1e38 seen through a small light's pdf) overflow float32.
F32_MAX = float(torch.finfo(torch.float32).max)


def safe_div(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a / b, with 0 where b == 0 or the quotient is not finite (release: finalizeRIS p_hat = 0 -> W = 0)."""
    b_ok = b != 0
    q = a / torch.where(b_ok, b, torch.ones_like(b))
    return torch.where(b_ok & torch.isfinite(q), q, torch.zeros_like(q))


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(x, 0))`` (Dr.Jit's ``safe_sqrt``): rounding below 0 gives 0, not NaN."""
    return torch.sqrt(torch.clamp(x, min=0.0))


def tiny(x: torch.Tensor) -> float:
    """Smallest positive normal number of ``x``'s dtype (kornia's ``safe_zero_division`` eps)."""
    return torch.finfo(x.dtype).tiny


def positive_or_zero(x: torch.Tensor) -> torch.Tensor:
    """``x`` where finite and > 0, else 0: the guard for densities, targets, Jacobians and weights.

    A pdf, a target p̂ or a Jacobian that is 0, negative, NaN or inf means "this sample cannot be
    produced / used", which every consumer reads as 0. (*,) -> (*,).
    """
    return torch.where(torch.isfinite(x) & (x > 0), x, torch.zeros_like(x))


def balance_heuristic(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """MIS balance weight ``a / (a + b)`` of densities (or ``M p̂`` products), 0 where ``a + b`` is 0.

    0/0 (neither technique can produce the sample) gives 0, never NaN; non-finite or negative
    inputs count as 0; both are divided by the larger first, so ``a + b`` cannot overflow.
    (*,), (*,) -> (*,) in [0, 1].
    """
    a, b = positive_or_zero(a), positive_or_zero(b)
    m = torch.maximum(a, b)
    m = torch.where(m > 0, m, torch.ones_like(m))
    a, b = a / m, b / m
    return safe_div(a, a + b).clamp(0.0, 1.0)


def safe_normalize(v: torch.Tensor, eps: float = 1e-30) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit vectors of ``v`` (*, 3) and a (*,) mask of the valid ones.

    Zero-length (below ``eps``) or non-finite directions give the zero vector and ``False``, so a
    caller can fail the sample instead of tracing a NaN ray.
    """
    # Scaled by the largest component first, so that |v|^2 cannot overflow (or underflow) float32.
    s = v.abs().amax(dim=-1, keepdim=True)
    ok = torch.isfinite(s) & (s > eps)
    v = v / torch.where(ok, s, torch.ones_like(s))
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    ok = ok & torch.isfinite(n) & (n > 0)
    u = v / torch.where(ok, n, torch.ones_like(n))
    return torch.where(ok, u, torch.zeros_like(u)), ok[..., 0]


def jacobian_valid(jac: torch.Tensor, reject: Optional[float] = None) -> torch.Tensor:
    """(*,) bool: the shift Jacobian is usable: finite, > 0 and, with ``reject``, max(J, 1/J) <= 1 + reject.

    Release ``isJacobianInvalid`` plus the optional Jacobian-ratio rejection (docs/algorithm.md 4.3, 7).
    """
    ok = torch.isfinite(jac) & (jac > 0)
    if reject is not None:
        ratio = torch.maximum(jac, 1.0 / torch.where(ok, jac, torch.ones_like(jac)))
        ok = ok & (ratio <= 1.0 + float(reject))
    return ok


class GuardStats:
    """Per-frame counters of values caught by guards, keyed by guard site name.

    Args:
        count: keep counts (False: guards clean values but count nothing).
        debug: raise :class:`~torch_restcv.errors.NumericalError` on the first site that catches a
            non-finite value (``RenderConfig.debug_nonfinite``). Syncs to the host at every
            :meth:`add` (one ``int()`` per guard site per frame): slow on a GPU, for debugging.
        frame: frame number, for the error message.
    """

    def __init__(self, count: bool = True, debug: bool = False, frame: Optional[int] = None):
        self.count = count or debug
        self.debug = bool(debug)
        self.frame = frame
        self.counts: dict[str, torch.Tensor | int] = defaultdict(int)

    def add(self, site: str, n: torch.Tensor) -> None:
        # Kept as a device tensor: no host sync inside a frame; read once at the end.
        self.counts[site] = self.counts[site] + n
        if self.debug:
            k = int(n)
            if k > 0:
                where = "" if self.frame is None else f"frame {self.frame}: "
                raise NumericalError(f"{where}guard '{site}' caught {k} non-finite (or float32-overflowing) value(s) "
                                     f"(RenderConfig.debug_nonfinite; normal renders replace them by 0 and "
                                     f"count them in frame.stats['nonfinite']['{site}'])")

    def book(self, caught: dict) -> None:
        """Add the counts a compiled stage returned (site -> count: a graph does not write to the frame's
        counters), when counting."""
        if self.count:
            for site, n in caught.items():
                self.add(site, n)

    def as_dict(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.counts.items()}


def finite_rows(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(clean, good)``: (N, C) or (N,) ``x`` with every row that holds a NaN/Inf (any channel) set to 0, and
    ``good`` ((N, 1) or (N,) bool) the rows kept. The guard of :func:`finite_or_zero` without its counter, for
    the compiled stages, which return what they caught instead of booking it."""
    # x * 0 is 0 where x is finite and NaN elsewhere; summed per row (each term is 0 or NaN, so no
    # overflow), a row is good iff its sum is 0. Arithmetic + nan_to_num instead of isfinite / any /
    # where: those boolean kernels are several times slower on CPU (this guard runs on every bounce).
    z = x * 0
    if x.dim() > 1:
        z = sum(z.unbind(-1)).unsqueeze(-1) if x.shape[-1] <= 4 else z.sum(-1, keepdim=True)
    good = z == 0
    return torch.nan_to_num(x, 0.0, 0.0, 0.0) * good.to(x.dtype), good


def finite_or_zero(x: torch.Tensor, stats: GuardStats | None = None, site: str = "value") -> torch.Tensor:
    """Replace NaN/Inf entries (any channel) of (N, C) or (N,) ``x`` by 0 for the whole row (counted in
    ``stats`` under ``site``)."""
    clean, good = finite_rows(x)
    if stats is not None and stats.count:
        stats.add(site, (~good).sum())
    return clean


def nan_to_zero(x: torch.Tensor) -> torch.Tensor:
    """Replace each NaN/Inf *entry* of ``x`` by 0, keeping the row's other channels (uncounted).

    The BSDFs' last-resort guard on what they return (``SurfaceBSDF.eval_pdf`` / ``sample`` /
    ``albedo``): per entry, where :func:`finite_or_zero` drops the whole row and counts it.
    ``nan_to_num`` is one fused pass; ``where(isfinite(x), x, 0)`` costs about 10x more on CPU
    (torch's boolean kernels are not vectorised).
    """
    return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def saturate_f32(x: torch.Tensor, stats: GuardStats | None = None, site: str = "f32_overflow") -> torch.Tensor:
    """float32 copy of a float64 accumulator ``x`` (*,), clamped to +-F32_MAX instead of becoming inf.

    The guard for sums of resampling weights (``w_sum``): each weight fits float32, their sum may
    not. Saturation loses the excess (W is then too small for that row), so it is counted; it only
    happens with radiance near 1e38, where the image itself is at the edge of float32.
    """
    over = torch.isfinite(x) & (x.abs() > F32_MAX)
    if stats is not None and stats.count:
        stats.add(site, over.sum())
    return x.clamp(-F32_MAX, F32_MAX).to(torch.float32)


# ---- Reduced-precision storage ------------------------------------------------------------------
#: ``RenderConfig.precision`` values and the storage dtype of each.
PRECISIONS = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}

# float16 keeps the scaled maximum at 2^14 (< 65504): headroom for rounding, and 2^38 of dynamic
# range below it before values flush to 0.
_F16_TOP = 14


def storage_dtype(precision: str) -> Optional[torch.dtype]:
    """The storage dtype of ``RenderConfig.precision``; None for float32 (store as is)."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision: expected one of {sorted(PRECISIONS)}, got {precision!r}")
    dt = PRECISIONS[precision]
    return None if dt == torch.float32 else dt


def pack(x: torch.Tensor, dtype: Optional[torch.dtype]) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(data, scale)``: ``x`` cast to ``dtype`` for storage (None: unchanged, scale None).

    bfloat16 has float32's exponent range, so it is a plain cast (8 bits of mantissa: relative
    rounding 2^-9). float16 overflows above 65504 and flushes below 6e-8, so ``x`` is first divided
    by a per-tensor power of two (exact in binary) that maps max|x| to about 2^14; the scale stays a
    0-d float32 tensor (no host sync). Rows far below the maximum (2^-38 of it) flush to 0.
    """
    if dtype is None or x.dtype == dtype:
        return x, None
    if dtype != torch.float16:
        return x.to(dtype), None
    amax = x.detach().abs().amax() if x.numel() else torch.zeros((), device=x.device)
    ok = torch.isfinite(amax) & (amax > 0)
    e = torch.floor(torch.log2(torch.where(ok, amax, torch.ones_like(amax)))) - _F16_TOP
    scale = torch.where(ok, torch.exp2(e), torch.ones_like(amax)).to(torch.float32)
    return (x / scale).to(dtype), scale


def unpack(data: torch.Tensor, scale: torch.Tensor | None) -> torch.Tensor:
    """float32 compute copy of :func:`pack`'s output (``data * scale``)."""
    x = data.to(torch.float32) if data.dtype != torch.float32 else data
    return x if scale is None else x * scale
