"""Control-variate modes of ReSTIR PT (docs/algorithm.md 3) and the centre-weight variance model (2.5).

:class:`CVMode` names the five modes of the release (``ReSTIRCVMode``); :func:`cv_rules` is the one
place that says what each mode does. The reuse passes (``integrators/passes.py`` with ReSTIR PT's
domain ``integrators/restir_pt/reuse.py``) only read the returned :class:`CVRules` switches.

Unbiasedness (tested in ``tests/test_restcv.py``). Every per-pixel estimate F_i is a fixed-weight
combination of unbiased estimates of the pixel integral I_i: the fresh F⁰, F_p + D̂_t (temporal) and
r_ij F_j + D̂_ij (spatial), where D̂ are two-sample MIS difference estimators whose ω / ω̄ fallbacks
keep each side a partition of unity. The blend weights (M's, k, N_v, r_ij) depend only on geometry
(the V-buffers, reprojection, rejection, albedos) and candidate counts, never on sampled values, so


* ``decoupled``, ``restcv`` and ``stcv`` are unbiased;
* ``const_ratio`` is unbiased for ``spatial_update_rounds = 1`` (r_ij ≡ 1 in both F_j and D̂_ij),
  and **biased** for U > 1: as in the release, the update rounds apply the albedo ratio to F_j
  while the stored differences D̂_ij were formed with r_ij = 1, so E[r F_j + D̂_ij] = I_i + (r - 1) I_j.

Why M must not depend on sampled values. A weighted combination Σ_s w_s X_s of unbiased estimates
X_s is unbiased when the weights are fixed numbers summing to 1; for random weights it needs
E[w_s X_s] = E[w_s] I, i.e. weights independent of the estimates they weight. The same holds for
the MIS weights of resampling (Talbot's m_k = M_k p̂_k / Σ_l M_l p̂_l, pairwise m̄_ij, m_j): they are a
partition of unity for *any fixed* M's, and GRIS is unbiased conditionally on the M's only if the
inputs' contribution weights stay unbiased given them. Counting a neighbour's M only when it holds
a sample (p̂ > 0, W > 0; the former ``reservoir.confidence``) breaks this: with one neighbour k,
M_p = 1 + [k non-empty], and given "k empty" pixel p's reuse lost technique k's share, so
E[f W_p | k empty] = I - Δ, E[f W_p | k non-empty] = I + Δ' (P_e Δ = P_n Δ'). Next frame, Talbot
with a static target gives the history the weight M_p / (M_p + M_c): 1/2 when empty, 2/3 when not,
so the mean is I + P_e Δ (2/3 - 1/2) > 0, a brightening bias while M is below the history cap (the
first frames, and dark or shadowed regions with many empty neighbours). The DI CV merge, which
weights F_j by M_j, is biased the same way. So a merge adds every accepted neighbour's M, empty or
not (M = M_i + Σ_j M_j over the neighbours that passed the V-buffer rejection), as docs/algorithm.md
2.3 specifies. ``tests/test_confidence.py`` checks that M does not change when the sampled values
do (same geometry and seed; black and mirror materials, so that DI reservoirs are empty under any
target), and that a spatial merge adds one per accepted neighbour;
``tests/test_reservoir.py::test_confidence_rule_leaves_the_next_frame_unbiased`` renders the
brightening that the old rule gives (z +9.5 to +11.6 over 2048 replicas) and its absence.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import torch

__all__ = ["CVMode", "CVRules", "cv_rules", "CenterWeight", "center_weight_closed_form", "albedo_ratio"]


class CVMode(str, Enum):
    """ReSTIR PT control-variate mode; the value is the ``RenderConfig.method`` name."""

    DISABLE = "restir_pt"       #: plain ReSTIR PT, output f(y) W
    DECOUPLED = "decoupled"     #: output the MIS-weighted contributions of all reused samples
    RESTCV = "restcv"           #: ReSTCV: spatio-temporal CV with albedo ratio and centre weight k
    CONST_RATIO = "const_ratio"  #: ReSTCV with r_ij = 1 in the first spatial round
    STCV = "stcv"               #: CV only: no resampling, the reservoir keeps its fresh sample


@dataclass(frozen=True)
class CVRules:
    """What one mode does, read by the reuse passes.

    Attributes:
        output_F: the pixel value is F (else f(y) W).
        resample: temporal / spatial reuse resample the reservoir sample (False: keep the fresh
            sample and its W; M still accumulates).
        decoupled: F is the MIS-weighted contribution of the reused samples (no history, no CV).
        control: F is updated with the difference estimators D̂ (temporal F_p + D̂_t, spatial
            r_ij F_j + D̂_ij).
        ratio_round0: apply the albedo ratio r_ij in the first spatial update.
        ratio_update: apply r_ij to F_j in the update rounds u >= 1.
        center_k: the spatial centre weight is k (else 1).
        track_variance: the variance recursion of docs/algorithm.md 2.5 advances after spatial passes.
    """

    output_F: bool
    resample: bool
    decoupled: bool
    control: bool
    ratio_round0: bool
    ratio_update: bool
    center_k: bool
    track_variance: bool


#: The switches of every mode (docs/algorithm.md 3, table of modes), in CVRules' field order:
#: output_F, resample, decoupled, control, ratio_round0, ratio_update, center_k, track_variance.
_MODE_RULES = {
    CVMode.DISABLE: CVRules(False, True, False, False, False, False, False, False),
    CVMode.DECOUPLED: CVRules(True, True, True, False, False, False, False, False),
    CVMode.RESTCV: CVRules(True, True, False, True, True, True, True, True),
    CVMode.CONST_RATIO: CVRules(True, True, False, True, False, True, True, True),
    CVMode.STCV: CVRules(True, False, False, True, True, True, False, True),
}


def cv_rules(mode: CVMode | str) -> CVRules:
    """The switches of ``mode``: the only place that says what a mode does (a ValueError names an
    unknown mode)."""
    return _MODE_RULES[CVMode(mode)]


def center_weight_closed_form(n_hat: float) -> tuple[float, float]:
    """Fixed point of the variance model, supplement eq. (7) and (8): (k, Var(F) / Var(D)).

    ``n_hat`` is the effective neighbour count (0.8 x neighbours with feature rejection). With no
    neighbours (n_hat = 0) k = 1 and the variance ratio is unbounded (inf): nothing is averaged.
    ReSTIR DI uses k with n_hat = 0.8 x ``di.neighbors``; ReSTIR PT runs the recursion of
    :class:`CenterWeight`, whose fixed point this is.
    """
    s = math.sqrt(1.0 + 6.0 * n_hat + n_hat * n_hat)
    k = 0.5 * (s - n_hat + 1.0)
    return k, (k / n_hat if n_hat > 0 else math.inf)


class CenterWeight:
    """The global centre weight k of the spatial CV merge (docs/algorithm.md 2.5; supplement eq. 1-8).

    Var(F) = ``var_F`` and Var(F_j + D̂_ij) = var_F + var_D with var_D = 1. A temporal pass adds
    var_D (eq. 1); each spatial or update pass uses k = (var_F + var_D) / var_F (eq. 5) and, when
    ``track`` is on, sets var_F to eq. (4) with N = ``n_hat``. The fixed point is eq. (7) / (8).
    ``fixed`` replaces k by a constant (the recursion still runs, for the record).
    """

    def __init__(self, n_hat: float, history: float = 20.0, fixed: float | None = None, track: bool = True):
        self.n_hat = float(n_hat)
        self.var_D = 1.0
        self.initial = 1.5 * float(history)
        self.fixed = fixed
        self.track = track
        self.var_F = self.initial

    def reset(self) -> None:
        """First frame, option change, no temporal reuse: var_F = 1.5 H."""
        self.var_F = self.initial

    def temporal_pass(self) -> None:
        self.var_F += self.var_D

    def spatial_pass(self) -> float:
        """k for this pass; advances the recursion (eq. 4)."""
        v, n = self.var_F, self.n_hat
        k = (v + self.var_D) / v
        if self.track:
            self.var_F = v * (k / (k + n)) ** 2 + n * (v + self.var_D) / (k + n) ** 2
        return float(self.fixed) if self.fixed is not None else k


def albedo_ratio(rho_i: torch.Tensor, rho_j: torch.Tensor, clamp: float = 2.0) -> torch.Tensor:
    """r_ij = min(ρ_i / ρ_j, 2) per channel, non-finite -> 1 (docs/algorithm.md 2.3, 7). (N, 3) -> (N, 3)."""
    r = rho_i / rho_j
    r = torch.where(torch.isfinite(r), r, torch.ones_like(r))
    return r.clamp_max(clamp)
