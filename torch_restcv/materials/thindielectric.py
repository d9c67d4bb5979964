"""Thin dielectric sheet (window pane), Mitsuba's ``thindielectric``.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - int_ior / ext_ior
     - float or string
     - IOR of the sheet / of the surrounding medium (Defaults: ``"bk7"`` = 1.5046, ``"air"``).
   * - specular_reflectance / specular_transmittance
     - spectrum
     - Multipliers of the reflected / transmitted part (Default: 1).

An infinitely thin slab: light bounces inside it any number of times, so the total reflectance
is the geometric series ``R = F + (1 - F)^2 F / (1 - F^2) = 2 F / (1 + F)``, ``F`` the Fresnel
reflectance at ``|cos(theta_o)|``; the rest, ``T = 1 - R``, leaves on the other side *without
bending* (the two refractions cancel), so transmission is a null lobe ``wi = -wo`` with
``eta = 1``. Both lobes are deltas chosen with probability ``R`` / ``T`` (the weights are then
the multipliers). Naturally two-sided.
"""
from __future__ import annotations

import torch

from .fresnel import fresnel_dielectric, reflect_local
from . import parse as P
from .record import BSDFSample, BSDFSpec, LobeFlags

__all__ = ["eval_pdf", "sample", "albedo", "reflectance", "BSDFS"]


def reflectance(b, cos_theta_o: torch.Tensor) -> torch.Tensor:
    """(M,) total reflectance ``2 F / (1 + F)`` of the slab at ``|cos(theta_o)|``."""
    f = fresnel_dielectric(cos_theta_o.abs(), b.ior)[0]
    return 2.0 * f / (1.0 + f)


def eval_pdf(b, wo: torch.Tensor, wi: torch.Tensor):
    """Only delta lobes: zeros."""
    return torch.zeros_like(wo), torch.zeros_like(wo[:, 0])


def sample(b, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> BSDFSample:
    """Mirror reflection when ``u1 <= R`` (pdf ``R``), else pass straight through (pdf ``1 - R``)."""
    r = reflectance(b, wo[:, 2])
    sel_r = u1 <= r
    pdf = torch.where(sel_r, r, 1.0 - r)
    valid = pdf > 0
    wi = torch.where(sel_r[:, None], reflect_local(wo), -wo)
    weight = torch.where(sel_r[:, None], b.specular, b.transmittance)
    lobe = torch.where(sel_r, int(LobeFlags.DELTA_REFLECTION), int(LobeFlags.NULL)).to(torch.int64)
    return BSDFSample(
        wi=wi, weight=torch.where(valid[:, None], weight, torch.zeros_like(weight)), pdf=pdf,
        delta=valid.clone(), lobe=torch.where(valid, lobe, torch.zeros_like(lobe)),
        eta=torch.ones_like(pdf), valid=valid)


def albedo(b, wo: torch.Tensor) -> torch.Tensor:
    """``R specular_reflectance + (1 - R) specular_transmittance`` (exact)."""
    r = reflectance(b, wo[:, 2])[:, None]
    return r * b.specular + (1.0 - r) * b.transmittance


# ---- Declarations -----------------------------------------------------------------------------
# Two-sided (albedo_below): wo below the surface is inside.
BSDFS = (BSDFSpec("THIN_DIELECTRIC", ("thindielectric",), LobeFlags.DELTA_REFLECTION | LobeFlags.NULL,
                  params=P.DIELECTRIC_PARAMS, textures=P.DIELECTRIC_TEXTURES, parse=P.dielectric,
                  eval_pdf=eval_pdf, sample=sample, albedo=albedo, albedo_below=True),)
