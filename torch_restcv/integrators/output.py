"""The frame's output colour: what happens to negative radiance (``RenderConfig.negative``).

The control-variate estimators (``restcv_di``, ``stcv``, ``restcv``, ``const_ratio``; docs/algorithm.md 2.2-2.4, 5)
output F_i, a sum of unbiased estimates *and differences* D̂ of estimates, so a pixel can come out
negative where a neighbour's or last frame's sample was much brighter than this pixel's (a tiny bright
light, a near-mirror, coincident surfaces). The unbiased estimate is then negative with some
probability, and a denoiser's log / PU transform, tone mapping and most losses break on it.

Policy, decided from the ReSTCV release: the release never clamps the reservoir's accumulated
contribution F (clamping it would bias every later frame and neighbour that reuses it), writes the raw
F to its colour output (only NaN / inf -> 0), and clamps to ``max(0, .)`` only the radiance it hands to
the denoiser (its NRD outputs). ``frame.color`` is what users hand to denoisers and losses, so here

* ``negative: clamp`` (default): ``frame.color = max(0, F)`` per channel, applied once to the finished
  frame, never to F or any reservoir (the estimator state stays unbiased);
* ``negative: keep``: ``frame.color`` is the raw, unbiased estimate (may be negative);
* the raw estimate is also available as ``frame.aovs["color_raw"]`` when ``"color_raw"`` is in
  ``RenderConfig.aovs`` (EXR layer ``color_raw.R/G/B``), with either policy, on every frame;
* ``frame.stats["negative"]`` counts what was (or, with ``keep``, would be) changed.

Bias of ``clamp``: per channel E[max(0, X)] - E[X] = E[max(0, -X)] >= 0, exactly the expected negative
mass that the stats report (``mass``), so the clamped image is biased *upwards* by that amount and
never downwards. Measured values: docs/negative-pixels.md (test: tests/test_steady_state.py).

Example:
    >>> import torch
    >>> c, raw, st = resolve_negative(torch.tensor([[[0.5, -0.25, 1.0]], [[-1.0, -1.0, 2.0]]]), "clamp")
    >>> c.tolist(), st["pixels"], st["channels"], st["mass"], st["min"]
    ([[[0.5, 0.0, 1.0]], [[0.0, 0.0, 2.0]]], 2, 3, 2.25, -1.0)
"""
from __future__ import annotations

import torch

__all__ = ["NEGATIVE_POLICIES", "resolve_negative"]

#: Values of ``RenderConfig.negative``.
NEGATIVE_POLICIES = ("clamp", "keep")


def resolve_negative(color: torch.Tensor, policy: str = "clamp") -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Apply the negative-radiance policy to a finished frame.

    Args:
        color: (*, 3) raw colour estimate (finite: the integrators' guards have run).
        policy: ``"clamp"`` (max(0, .) per channel) or ``"keep"`` (unchanged).

    Returns:
        ``(color_out, color_raw, stats)``: the output colour (*, 3), the raw input (the same tensor), and
        ``stats`` = {``policy``, ``pixels`` (pixels with a negative channel), ``channels`` (negative
        channels), ``mass`` (sum of max(0, -x): what clamping adds to the image total), ``positive``
        (sum of max(0, x)), ``min`` (the most negative raw value, 0 if none)}. One host sync.
    """
    if policy not in NEGATIVE_POLICIES:
        raise ValueError(f"negative: expected one of {NEGATIVE_POLICIES}, got {policy!r}")
    neg = color < 0
    x = color.detach().double()
    lo = x.min() if x.numel() else x.new_zeros(())
    counts = torch.stack([neg.any(-1).sum().double(), neg.sum().double(), (-x).clamp_min(0).sum(),
                          x.clamp_min(0).sum(), lo.clamp_max(0)]).tolist()
    stats = {"policy": policy, "pixels": int(counts[0]), "channels": int(counts[1]), "mass": counts[2],
             "positive": counts[3], "min": counts[4]}
    out = color.clamp_min(0.0) if policy == "clamp" else color
    return out, color, stats
