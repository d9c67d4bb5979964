"""The ReSTIR PT reservoir (ALGORITHM.md 1.1) and the GRIS resampling step over a few candidates.

The generic ``torch_restcv.reservoir`` module (being written for ReSTIR DI) holds scalar
samples; the PT reservoir carries a :class:`~torch_restcv.shift.PathSample`, so its few
operations live here.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ...sampling.lights import luminance
from ...shift import PathSample

__all__ = ["PathReservoir", "p_hat", "resample"]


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
    """

    sample: PathSample
    f: torch.Tensor
    W: torch.Tensor
    M: torch.Tensor
    F: torch.Tensor

    def __getitem__(self, idx) -> "PathReservoir":
        return PathReservoir(self.sample[idx], self.f[idx], self.W[idx], self.M[idx], self.F[idx])

    def __len__(self) -> int:
        return self.W.shape[0]

    def clone(self) -> "PathReservoir":
        return PathReservoir(self.sample.clone(), self.f.clone(), self.W.clone(), self.M.clone(), self.F.clone())

    def estimate(self) -> torch.Tensor:
        """(N, 3) f(y) W, the Disable-mode pixel estimate."""
        return self.f * self.W.unsqueeze(-1)


def resample(u: torch.Tensor, weights: list[torch.Tensor], samples: list[PathSample], fs: list[torch.Tensor]):
    """Pick one of C candidates per lane with probability w_c / sum_c w_c (streaming, one uniform).

    Args:
        u: (N,) uniforms.  weights: C tensors (N,) of resampling weights (non-finite / <= 0: never
        picked).  samples, fs: the C candidates and their integrands at the target pixel.

    Returns:
        ``(w_sum (N,), sample, f (N, 3))`` of the selected candidate (candidate 0 where w_sum = 0).
    """
    ws = [torch.where(torch.isfinite(w) & (w > 0), w, torch.zeros_like(w)) for w in weights]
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
    return total, sel_s, sel_f
