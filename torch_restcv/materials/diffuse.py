"""Smooth diffuse (Lambertian) BSDF, Mitsuba's ``diffuse``.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - reflectance
     - spectrum or bitmap
     - Diffuse albedo ``rho`` (Default: 0.5).

``f(wo, wi) = rho / pi`` on the upper hemisphere; ``eval`` returns ``rho cos(theta_i) / pi``,
``sample`` draws cosine-weighted directions (weight ``rho``). One-sided: zero when
``wo.z <= 0`` or ``wi.z <= 0``.

Functions take a kind-homogeneous :class:`~torch_restcv.materials.surface.SurfaceBSDF` batch
``b`` and local directions (M, 3).
"""
from __future__ import annotations

import math

import torch

from . import parse as P
from ._warp import square_to_cosine_hemisphere
from .record import BSDFSample, BSDFSpec, LobeFlags

__all__ = ["eval_pdf", "sample", "albedo", "parse", "BSDFS"]


def parse(ctx, d: dict, slot) -> None:
    """``reflectance`` -> ``slot.diffuse``."""
    slot.diffuse = P.spectrum(ctx, d, "reflectance", 0.5)


def eval_pdf(b, wo: torch.Tensor, wi: torch.Tensor):
    """``(f cos (M, 3), pdf (M,))`` of the Lambertian lobe."""
    active = (wo[:, 2] > 0) & (wi[:, 2] > 0)
    pdf = torch.where(active, wi[:, 2] * (1.0 / math.pi), torch.zeros_like(wi[:, 2]))
    return b.diffuse * pdf[:, None], pdf


def sample(b, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> BSDFSample:
    """Cosine-weighted hemisphere sampling; weight = reflectance."""
    wi = square_to_cosine_hemisphere(u2)
    pdf = wi[:, 2] * (1.0 / math.pi)
    valid = (wo[:, 2] > 0) & (pdf > 0)
    n = wo.shape[0]
    return BSDFSample(
        wi=wi, weight=torch.where(valid[:, None], b.diffuse, torch.zeros_like(b.diffuse)),
        pdf=torch.where(valid, pdf, torch.zeros_like(pdf)),
        delta=torch.zeros(n, dtype=torch.bool, device=wo.device),
        lobe=torch.where(valid, int(LobeFlags.DIFFUSE_REFLECTION), 0).to(torch.int64),
        eta=torch.ones_like(pdf), valid=valid)


def albedo(b, wo: torch.Tensor) -> torch.Tensor:
    """Directional albedo: exactly the reflectance."""
    return b.diffuse


BSDFS = (BSDFSpec(
    "DIFFUSE", ("diffuse",), LobeFlags.DIFFUSE_REFLECTION,
    params=frozenset({"reflectance"}), textures=frozenset({"reflectance"}),
    parse=parse, eval_pdf=eval_pdf, sample=sample, albedo=albedo,
    roughness=1.0, proxy=("albedo", None)),)
