"""BSDFs made of other BSDFs: Mitsuba's ``blendbsdf`` and ``mask``.

.. list-table::
   :header-rows: 1

   * - Plugin / parameter
     - Type
     - Description
   * - ``blendbsdf`` weight
     - float or bitmap (luminance)
     - Weight of the *second* nested BSDF, clipped to [0, 1] (required).
   * - ``mask`` opacity
     - float or bitmap (luminance)
     - Probability that light interacts with the nested BSDF, clipped to [0, 1] (Default: 0.5);
       the rest passes straight through (a null lobe).

Blend: ``f = (1 - w) f_0 + w f_1`` and the same mixture of the densities. Sampling picks BSDF 1
when ``u1 <= w`` (``u1`` rescaled to ``u1 / w``, else ``(u1 - w) / (1 - w)``). A non-delta
sample gets the mixture density and the weight ``f / pdf`` (both BSDFs evaluated at ``wi``),
as Mitsuba; a delta sample keeps its own weight, with its discrete probability times the
selection probability.

Mask: ``f = opacity f_nested``, ``pdf = opacity pdf_nested``. Sampling passes through
(``wi = -wo``, weight 1, discrete probability ``1 - opacity``, :class:`LobeFlags` ``NULL``)
unless ``u1 < opacity`` (then ``u1 / opacity`` goes to the nested BSDF, whose pdf is scaled by
the opacity and whose weight is unchanged). The pass-through is a path vertex, as in Mitsuba's
``path`` integrator (it counts towards ``max_depth``; see :mod:`.null`).

Functions take a resolved :class:`~torch_restcv.materials.surface.SurfaceBSDF` ``b`` (N lanes)
and local directions (N, 3).
"""
from __future__ import annotations

import torch

from ..numerics import safe_div
from ..vecmath import take
from .null import pass_through
from .record import BSDFSample

__all__ = ["blend_choose", "blend_eval_pdf", "blend_sample", "blend_roughness", "mask_choose", "mask_eval_pdf",
           "mask_sample"]


# ---- blendbsdf -------------------------------------------------------------------------------
def blend_choose(w: torch.Tensor, u1: torch.Tensor):
    """``(second (N,) bool, u1 rescaled (N,))``: BSDF 1 where ``u1 <= w`` (and ``w > 0``)."""
    second = (u1 <= w) & (w > 0)
    return second, torch.where(second, safe_div(u1, w), safe_div(u1 - w, 1.0 - w))


def blend_eval_pdf(b, wo: torch.Tensor, wi: torch.Tensor, f: torch.Tensor, pdf: torch.Tensor):
    """Mix ``(f, pdf)`` of the first BSDF with the second's, on the lanes with ``blend_w > 0``."""
    w = b.blend_w
    idx = (w > 0).nonzero().squeeze(-1)
    if idx.numel() == 0:
        return f, pdf
    fb, pb = b.blend[idx].eval_pdf(take(wo, idx), take(wi, idx))
    wk = take(w, idx)
    f, pdf = f.clone(), pdf.clone()
    f.index_copy_(0, idx, (1.0 - wk)[:, None] * take(f, idx) + wk[:, None] * fb)
    pdf.index_copy_(0, idx, (1.0 - wk) * take(pdf, idx) + wk * pb)
    return f, pdf


def blend_sample(b, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor, second: torch.Tensor,
                 out: BSDFSample) -> BSDFSample:
    """Combine the first BSDF's samples ``out`` with the second's where ``second``, then give
    non-delta samples of strict blends (0 < w < 1) the mixture density and weight."""
    idx = second.nonzero().squeeze(-1)
    if idx.numel() > 0:
        out.scatter_(idx, b.blend[idx].sample(take(wo, idx), take(u1, idx), take(u2, idx)))
    w = b.blend_w
    # Delta samples: the discrete probability includes the selection
    out.pdf = torch.where(out.delta, out.pdf * torch.where(second, w, 1.0 - w), out.pdf)
    mix = ((w > 0) & (w < 1) & out.valid & ~out.delta).nonzero().squeeze(-1)
    if mix.numel() > 0:
        wo_m, wi_m, wk = take(wo, mix), take(out.wi, mix), take(w, mix)
        f0, p0 = b[mix]._eval_pdf_kinds(wo_m, wi_m)
        f1, p1 = b.blend[mix].eval_pdf(wo_m, wi_m)
        p = (1.0 - wk) * p0 + wk * p1
        f = (1.0 - wk)[:, None] * f0 + wk[:, None] * f1
        out.pdf = out.pdf.index_copy(0, mix, p)
        out.weight = out.weight.index_copy(0, mix, safe_div(f, p[:, None]))
        out.valid = out.valid.index_copy(0, mix, take(out.valid, mix) & (p > 0))
    return out


def blend_roughness(w: torch.Tensor, r0: torch.Tensor, r1: torch.Tensor) -> torch.Tensor:
    """Roughness of the least rough non-delta lobe of the blend (0 means delta-only)."""
    both = torch.where(r0 == 0, r1, torch.where(r1 == 0, r0, torch.minimum(r0, r1)))
    return torch.where(w >= 1, r1, torch.where(w > 0, both, r0))


# ---- mask ------------------------------------------------------------------------------------
def mask_choose(opacity: torch.Tensor, u1: torch.Tensor):
    """``(nested (N,) bool, u1 rescaled (N,))``: the nested BSDF where ``u1 < opacity``."""
    nested = u1 < opacity
    return nested, torch.where(nested, safe_div(u1, opacity), u1)


def mask_eval_pdf(opacity: torch.Tensor, f: torch.Tensor, pdf: torch.Tensor):
    """Scale the nested BSDF's ``(f, pdf)`` by the opacity."""
    return f * opacity[:, None], pdf * opacity


def mask_sample(opacity: torch.Tensor, wo: torch.Tensor, nested: torch.Tensor, out: BSDFSample) -> BSDFSample:
    """The nested samples ``out`` (pdf times opacity) where ``nested``, the pass-through elsewhere."""
    out.pdf = out.pdf * opacity
    return out.where(nested, pass_through(wo, 1.0 - opacity))
