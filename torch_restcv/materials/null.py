"""The invisible surface, Mitsuba's ``null`` (no parameters).

Every ray passes straight through: a single null lobe ``wi = -wo`` with weight 1, discrete
probability 1 and ``eta = 1``; ``eval`` and ``pdf`` are 0. As in Mitsuba's ``path`` integrator,
the crossing is a path vertex (it counts towards ``max_depth``) whose sampled lobe is a delta,
so the next emitter hit gets MIS weight 1 and no emitter sampling happens at it; shadow rays
treat the surface as opaque (which the delta MIS weight makes consistent).
"""
from __future__ import annotations

import torch

from .record import BSDFSample, BSDFSpec, LobeFlags

__all__ = ["eval_pdf", "sample", "albedo", "pass_through", "BSDFS"]


def pass_through(wo: torch.Tensor, prob: torch.Tensor) -> BSDFSample:
    """The null lobe chosen with discrete probability ``prob (M,)``: ``wi = -wo``, weight 1."""
    valid = prob > 0
    return BSDFSample(
        wi=-wo, weight=valid.to(wo.dtype)[:, None].expand_as(wo).clone(), pdf=torch.where(valid, prob, 0.0 * prob),
        delta=valid.clone(), lobe=torch.where(valid, int(LobeFlags.NULL), 0).to(torch.int64),
        eta=torch.ones_like(prob), valid=valid)


def eval_pdf(b, wo: torch.Tensor, wi: torch.Tensor):
    """Only the null lobe: zeros."""
    return torch.zeros_like(wo), torch.zeros_like(wo[:, 0])


def sample(b, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> BSDFSample:
    """Pass straight through with probability 1."""
    return pass_through(wo, torch.ones_like(wo[:, 0]))


def albedo(b, wo: torch.Tensor) -> torch.Tensor:
    """All energy continues: 1."""
    return torch.ones_like(wo)


def _parse(ctx, d: dict, slot) -> None:
    """No parameters."""


BSDFS = (BSDFSpec(
    "NULL", ("null",), LobeFlags.NULL, params=frozenset(), textures=frozenset(),
    parse=_parse, eval_pdf=eval_pdf, sample=sample, albedo=albedo, albedo_below=True),)
