"""The ReSTIR PT reservoir (ALGORITHM.md 1.1) and the GRIS resampling step over a few candidates.

The generic ``torch_restcv.reservoir`` module (being written for ReSTIR DI) holds scalar
samples; the PT reservoir carries a :class:`~torch_restcv.shift.PathSample`, so its few
operations live here.

Guards: :func:`resample` never picks a candidate with a NaN, inf or <= 0 weight and sums the
weights in float64, saturating the float32 total (``numerics.saturate_f32``) instead of letting it
become inf. Reduced-precision storage across frames (``RenderConfig.precision``):
:meth:`PathReservoir.store` casts f, W, F and the cached suffix radiance ``sample.rc_L``; indexing
a stored reservoir gives float32 rows. Everything a shift's Jacobian or geometry reads (rc vertex
barycentrics, ``rc_wi``, ``light_pdf``, ``jac_*``), M and the integer fields stay as they are.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional

import torch

from ...numerics import GuardStats, pack, saturate_f32, unpack
from ...sampling.lights import luminance
from ...shift import PathSample

__all__ = ["PathReservoir", "p_hat", "resample", "STORED_FIELDS"]

#: Reservoir fields cast by :meth:`PathReservoir.store` (plus ``sample.rc_L``).
STORED_FIELDS = ("f", "W", "F")


def p_hat(f: torch.Tensor) -> torch.Tensor:
    """Target function p̂ = Rec.709 luminance of the RGB integrand, clamped at 0. (N, 3) -> (N,)."""
    return luminance(f).clamp_min(0.0)


@dataclass
class PathReservoir:
    """One reservoir per pixel.

    Shapes:
        sample: :class:`PathSample` (N lanes), the selected path y.
        f:      (N, 3) integrand f_i(y) at the owner pixel (primary sample space, RGB).
        W:      (N,) unbiased contribution weight.
        M:      (N,) confidence.
        F:      (N, 3) accumulated colour estimate F_i (sum over the candidates' events / M);
                carried for ReSTCV, untouched by the Disable mode's reuse.
        scales: None for a compute reservoir; for one made by :meth:`store`, the float16 scale of
                each stored field (``numerics.pack``).
    """

    sample: PathSample
    f: torch.Tensor
    W: torch.Tensor
    M: torch.Tensor
    F: torch.Tensor
    scales: Optional[dict] = None

    def __getitem__(self, idx) -> "PathReservoir":
        """Rows ``idx``; always float32 (a stored reservoir is upcast on load)."""
        if self.scales is not None:
            return self.load(idx)
        return PathReservoir(self.sample[idx], self.f[idx], self.W[idx], self.M[idx], self.F[idx])

    def __len__(self) -> int:
        return self.W.shape[0]

    def clone(self) -> "PathReservoir":
        return PathReservoir(self.sample.clone(), self.f.clone(), self.W.clone(), self.M.clone(), self.F.clone(),
                             None if self.scales is None else dict(self.scales))

    def estimate(self) -> torch.Tensor:
        """(N, 3) f(y) W, the Disable-mode pixel estimate."""
        r = self.load() if self.scales is not None else self
        return r.f * r.W.unsqueeze(-1)

    # ---- reduced-precision storage across frames ----
    def store(self, dtype: Optional[torch.dtype]) -> "PathReservoir":
        """Copy for storage across frames with f, W, F, ``sample.rc_L`` cast to ``dtype`` (None: self)."""
        if dtype is None or self.scales is not None:
            return self
        packed = {name: pack(getattr(self, name), dtype) for name in STORED_FIELDS}
        rc_L, s_rc = pack(self.sample.rc_L, dtype)
        scales = {k: v[1] for k, v in packed.items()}
        scales["rc_L"] = s_rc
        return PathReservoir(sample=dataclasses.replace(self.sample, rc_L=rc_L), M=self.M, scales=scales,
                             **{k: v[0] for k, v in packed.items()})

    def load(self, idx=slice(None)) -> "PathReservoir":
        """float32 compute copy of rows ``idx`` (of a stored reservoir; a compute one is just indexed)."""
        if self.scales is None:
            return self[idx]
        sample = self.sample[idx]
        sample.rc_L = unpack(sample.rc_L, self.scales["rc_L"])
        up = {name: unpack(getattr(self, name)[idx], self.scales[name]) for name in STORED_FIELDS}
        return PathReservoir(sample=sample, M=self.M[idx], **up)

    def nbytes(self) -> int:
        """Bytes held by the reservoir's tensors (storage size across frames)."""
        ts = [self.f, self.W, self.M, self.F] + [getattr(self.sample, f.name) for f in dataclasses.fields(self.sample)]
        return sum(t.numel() * t.element_size() for t in ts)


def resample(u: torch.Tensor, weights: list[torch.Tensor], samples: list[PathSample], fs: list[torch.Tensor],
             guards: Optional[GuardStats] = None):
    """Pick one of C candidates per lane with probability w_c / sum_c w_c (streaming, one uniform).

    Args:
        u: (N,) uniforms.  weights: C tensors (N,) of resampling weights (non-finite / <= 0: never
        picked).  samples, fs: the C candidates and their integrands at the target pixel.
        guards: counts ``restir_pt.w_sum_overflow`` (totals saturated at the float32 maximum).

    Returns:
        ``(w_sum (N,), sample, f (N, 3))`` of the selected candidate (candidate 0 where w_sum = 0);
        w_sum is float32, summed in float64.
    """
    ws = [torch.where(torch.isfinite(w) & (w > 0), w, torch.zeros_like(w)).to(torch.float64) for w in weights]
    total = torch.stack(ws, 0).sum(0)
    sel_s, sel_f = samples[0], fs[0]
    acc = torch.zeros_like(total)
    thresh = u * total
    chosen = torch.zeros_like(total, dtype=torch.bool)
    for w, s, f in zip(ws, samples, fs):
        acc = acc + w
        take = ~chosen & (w > 0) & (thresh < acc)
        sel_s = s.where(take, sel_s)
        sel_f = torch.where(take.unsqueeze(-1), f, sel_f)
        chosen = chosen | take
    return saturate_f32(total, guards, "restir_pt.w_sum_overflow"), sel_s, sel_f
