"""Free-flight sampling and transmittance along ray segments inside one medium (batched lanes).

Both are unbiased estimators of the radiative transfer quantities of a segment [t0, t1]:

* :func:`free_flight` samples a real collision t in [t0, t1) or none, with a weight such that
  E[weight 1{t in dt}] = T(t0, t) sigma_s(t) dt and E[weight 1{none}] = T(t0, t1) (per channel), so
  that ``beta *= weight`` continues the path at a scattering vertex or at the segment's end.
  Homogeneous media sample t exactly from the exponential of a channel c chosen uniformly
  (spectral MIS over the three channels, pdf(t) = mean_c sigma_c exp(-sigma_c t)): a grey medium
  weighs a scattering by its albedo and an exit by 1, as Mitsuba's. Heterogeneous media use
  spectral delta tracking (Kutz et al. 2017, "Spectral and decomposition tracking") against the
  scalar majorant mu: tentative collisions at rate mu, each real with probability
  P_s = <q sigma_t> / (<q sigma_t> + <q sigma_n>) (q the path throughput times the tracking
  weight, <.> the mean over channels) and weighted sigma_s / (mu P_s) if real, sigma_n / (mu (1 - P_s))
  if null. For grey media this is plain delta tracking (weights albedo and 1).
* :func:`transmittance` estimates T(t0, t1) = exp(-int sigma_t) for shadow rays: exactly in
  homogeneous media, by ratio tracking (Novak et al. 2014) in heterogeneous ones, the product over
  tentative collisions at rate mu of sigma_n / mu.

Random numbers come from the lanes' counter-based ``key`` (N,) int64 streams: tentative collision j
uses slot j of the stream (``Sampler.uniform(key, j, ...)``), so results do not depend on batching.
"""
from __future__ import annotations

import torch

from ..sampling.rng import Sampler
from .medium import Medium

__all__ = ["free_flight", "transmittance", "MAX_TRACKING_STEPS"]

#: Tentative collisions per segment after which tracking stops (guard against a runaway majorant).
MAX_TRACKING_STEPS = 1 << 16


def _exp_neg(sigma: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """exp(-sigma t) per channel, (N, 3), with 0 * inf = 0 (a channel without extinction)."""
    x = torch.where(sigma > 0, sigma * t.unsqueeze(-1), torch.zeros_like(sigma))
    return torch.exp(-x)


def free_flight(medium: Medium, o: torch.Tensor, d: torch.Tensor, tmax: torch.Tensor, u: torch.Tensor,
                key: torch.Tensor, beta: torch.Tensor):
    """Sample a collision on ``o + t d``, t in the medium's part of [0, ``tmax``] (N lanes).

    Args:
        u: (N, 2) uniforms of the homogeneous sampler (channel, distance).
        key: (N,) int64 streams of the heterogeneous tracking's steps.
        beta: (N, 3) path throughputs (they steer spectral tracking's collision probabilities).
    Returns:
        ``(scattered (N,) bool, t (N,), weight (N, 3))``.
    """
    n = o.shape[0]
    t0, t1 = medium.segment(o, d, tmax)
    if medium.homogeneous:
        sigma_t, sigma_s = medium.coefficients(o[:1].expand(n, 3) if n else o)
        c = torch.clamp((u[:, 0] * 3.0).to(torch.int64), max=2)
        s_c = sigma_t.gather(1, c.unsqueeze(-1)).squeeze(-1)
        dist = -torch.log1p(-u[:, 1]) / s_c                        # inf where the channel has no extinction
        t = t0 + dist
        scattered = t < t1
        tr = _exp_neg(sigma_t, torch.where(scattered, dist, t1 - t0))
        pdf_scatter = (sigma_t * tr).mean(-1)                      # mean_c sigma_c exp(-sigma_c t)
        pdf_exit = tr.mean(-1)                                     # mean_c exp(-sigma_c (t1 - t0))
        w_s = tr * sigma_s / pdf_scatter.clamp_min(1e-30).unsqueeze(-1)
        w_e = tr / pdf_exit.clamp_min(1e-30).unsqueeze(-1)
        weight = torch.where(scattered.unsqueeze(-1), w_s, w_e)
        return scattered, torch.where(scattered, t, tmax), weight
    mu = medium.majorant
    weight = torch.ones(n, 3, dtype=o.dtype, device=o.device)
    scattered = torch.zeros(n, dtype=torch.bool, device=o.device)
    t = t0.clone()
    if mu <= 0:
        return scattered, tmax.clone(), weight
    idx = torch.nonzero(t0 < t1).flatten()
    for j in range(MAX_TRACKING_STEPS):
        if idx.numel() == 0:
            break
        uj = Sampler.uniform(key.index_select(0, idx), j, 0, 2)
        tj = t.index_select(0, idx) - torch.log1p(-uj[:, 0]) / mu
        t.index_copy_(0, idx, tj)
        inside = tj < t1.index_select(0, idx)
        x = o.index_select(0, idx) + tj.unsqueeze(-1) * d.index_select(0, idx)
        st, ss = medium.coefficients(x)
        sn = (mu - st).clamp_min(0.0)
        w = weight.index_select(0, idx)
        q = beta.index_select(0, idx) * w
        a, b = (q * st).mean(-1), (q * sn).mean(-1)
        p_s = torch.where(a + b > 0, a / (a + b).clamp_min(1e-30), torch.ones_like(a))
        real = inside & (uj[:, 1] < p_s)
        null = inside & ~real
        w_real = w * ss / (mu * p_s).clamp_min(1e-30).unsqueeze(-1)
        w_null = w * sn / (mu * (1.0 - p_s)).clamp_min(1e-30).unsqueeze(-1)
        w = torch.where(real.unsqueeze(-1), w_real, torch.where(null.unsqueeze(-1), w_null, w))
        weight.index_copy_(0, idx, w)
        scattered.index_copy_(0, idx, real)
        idx = idx[null & (w.amax(-1) > 0)]
    return scattered, torch.where(scattered, t, tmax), weight


def transmittance(medium: Medium, o: torch.Tensor, d: torch.Tensor, tmax: torch.Tensor,
                  key: torch.Tensor) -> torch.Tensor:
    """(N, 3) estimate of the transmittance of ``o + t d``, 0 <= t <= ``tmax``, through ``medium``
    (exact for homogeneous media, ratio tracking with streams ``key`` (N,) for heterogeneous)."""
    n = o.shape[0]
    t0, t1 = medium.segment(o, d, tmax)
    length = (t1 - t0).clamp_min(0.0)
    if medium.homogeneous:
        sigma_t, _ = medium.coefficients(o[:1].expand(n, 3) if n else o)
        return _exp_neg(sigma_t, length)
    mu = medium.majorant
    tr = torch.ones(n, 3, dtype=o.dtype, device=o.device)
    if mu <= 0:
        return tr
    t = t0.clone()
    idx = torch.nonzero(length > 0).flatten()
    for j in range(MAX_TRACKING_STEPS):
        if idx.numel() == 0:
            break
        uj = Sampler.uniform(key.index_select(0, idx), j, 0, 1)[:, 0]
        tj = t.index_select(0, idx) - torch.log1p(-uj) / mu
        t.index_copy_(0, idx, tj)
        inside = tj < t1.index_select(0, idx)
        x = o.index_select(0, idx) + tj.unsqueeze(-1) * d.index_select(0, idx)
        st, _ = medium.coefficients(x)
        ratio = torch.where(inside.unsqueeze(-1), (1.0 - st / mu).clamp_min(0.0), torch.ones_like(st))
        trj = tr.index_select(0, idx) * ratio
        tr.index_copy_(0, idx, trj)
        idx = idx[inside & (trj.amax(-1) > 0)]
    return tr
