"""Smooth dielectric (glass), Mitsuba's ``dielectric``.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - int_ior
     - float or string
     - Interior IOR or a name from ``_ior.DIELECTRIC_IOR`` (Default: ``"bk7"`` = 1.5046).
   * - ext_ior
     - float or string
     - Exterior IOR (Default: ``"air"`` = 1.000277).
   * - specular_reflectance
     - spectrum or bitmap
     - Multiplier of the reflected part (Default: 1).
   * - specular_transmittance
     - spectrum
     - Multiplier of the refracted part (Default: 1).

Two delta lobes chosen with probability ``F`` (reflection) and ``1 - F`` (refraction), ``F``
the unpolarised dielectric Fresnel term. Weights: ``specular_reflectance`` for reflection,
``specular_transmittance / eta_it^2`` for refraction (radiance transport: solid-angle
compression across the interface). Naturally two-sided: ``wo.z < 0`` means inside.
"""
from __future__ import annotations

import torch

from .fresnel import fresnel_dielectric, reflect_local, refract_local
from . import parse as P
from .record import BSDFSample, BSDFSpec, LobeFlags

__all__ = ["eval_pdf", "sample", "albedo", "BSDFS"]


def eval_pdf(b, wo: torch.Tensor, wi: torch.Tensor):
    """Only delta lobes: zeros."""
    return torch.zeros_like(wo), torch.zeros_like(wo[:, 0])


def sample(b, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> BSDFSample:
    """Choose reflection when ``u1 <= F``; ``pdf`` is the discrete probability F or 1 - F."""
    r, cos_t, eta_it, eta_ti = fresnel_dielectric(wo[:, 2], b.ior)
    t = 1.0 - r
    sel_r = u1 <= r
    pdf = torch.where(sel_r, r, t)
    wi = torch.where(sel_r[:, None], reflect_local(wo), refract_local(wo, cos_t, eta_ti))
    weight = torch.where(sel_r[:, None], b.specular, b.transmittance * (eta_ti * eta_ti)[:, None])
    valid = pdf > 0
    lobe = torch.where(sel_r, int(LobeFlags.DELTA_REFLECTION), int(LobeFlags.DELTA_TRANSMISSION)).to(torch.int64)
    return BSDFSample(
        wi=wi, weight=torch.where(valid[:, None], weight, torch.zeros_like(weight)), pdf=pdf,
        delta=valid.clone(), lobe=torch.where(valid, lobe, torch.zeros_like(lobe)),
        eta=torch.where(sel_r, torch.ones_like(eta_it), eta_it), valid=valid)


def albedo(b, wo: torch.Tensor) -> torch.Tensor:
    """``F specular_reflectance + (1 - F) specular_transmittance`` (no ``1/eta^2`` factor)."""
    r = fresnel_dielectric(wo[:, 2], b.ior)[0][:, None]
    return r * b.specular + (1.0 - r) * b.transmittance


# ---- Declarations -----------------------------------------------------------------------------
# Two-sided (albedo_below): wo below the surface is inside.
BSDFS = (BSDFSpec("DIELECTRIC", ("dielectric",), LobeFlags.DELTA_REFLECTION | LobeFlags.DELTA_TRANSMISSION,
                  params=P.DIELECTRIC_PARAMS, textures=P.DIELECTRIC_TEXTURES, parse=P.dielectric,
                  eval_pdf=eval_pdf, sample=sample, albedo=albedo, albedo_below=True),)
