"""Numerical guards, in one place (ALGORITHM.md section 7 lists the reference guards they mirror).

Every guard returns the cleaned tensor; ``GuardStats`` counts what each guard caught so that
``frame.stats["nonfinite"]`` shows trouble instead of a silently clamped image.
"""
from __future__ import annotations

from collections import defaultdict

import torch

__all__ = ["safe_div", "finite_or_zero", "GuardStats"]


def safe_div(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a / b, with 0 where b == 0 or the quotient is not finite (release: finalizeRIS p_hat = 0 -> W = 0)."""
    b_ok = b != 0
    q = a / torch.where(b_ok, b, torch.ones_like(b))
    return torch.where(b_ok & torch.isfinite(q), q, torch.zeros_like(q))


class GuardStats:
    """Per-frame counters of values caught by guards, keyed by guard site name."""

    def __init__(self, count: bool = True):
        self.count = count
        self.counts: dict[str, torch.Tensor | int] = defaultdict(int)

    def add(self, site: str, n: torch.Tensor) -> None:
        # Kept as a device tensor: no host sync inside a frame; read once at the end.
        self.counts[site] = self.counts[site] + n

    def as_dict(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.counts.items()}


def finite_or_zero(x: torch.Tensor, stats: GuardStats | None = None, site: str = "value") -> torch.Tensor:
    """Replace NaN/Inf entries (any channel) of (N, C) or (N,) ``x`` by 0 for the whole row."""
    bad = ~torch.isfinite(x)
    if x.dim() > 1:
        bad = bad.any(dim=-1, keepdim=True)
    if stats is not None and stats.count:
        stats.add(site, bad.sum())
    return torch.where(bad, torch.zeros_like(x), x)
