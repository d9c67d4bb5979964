"""Precomputed rough-interface tables of the ``roughplastic`` model.

Mitsuba's ``roughplastic`` needs, per ``(distribution, alpha, eta)``:

* the external transmittance ``T(mu) = 1 - R(mu)`` of the rough dielectric coating, tabulated at
  ``RES = 64`` cosines ``mu_j = max(1e-6, j / 63)`` and linearly interpolated, and
* the internal diffuse reflectance ``R_int = 2 mean_j(R'(mu_j) mu_j)`` of the coating seen from
  inside (relative IOR ``1 / eta``).

Each directional quantity is an integral over visible normals,
``R(wi) = \\int F(wi.m) G1(wo, m) D_wi(m) dm`` with ``wo = reflect(wi, m)`` (and the refracted
analogue ``(1 - F) G1`` for transmission), computed like Mitsuba does: a tensor-product
Gauss-Legendre rule on the unit square (32^2 nodes when ``eta > 1``, 128^2 otherwise) pushed
through the visible-normal sampler. We evaluate it in float64 with our own
:class:`~torch_restcv.materials.microfacet.Microfacet`, so the numbers agree with Mitsuba's
float32 tables to about 1e-5. Results are cached per key.
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from .fresnel import fresnel_dielectric, reflect, refract
from .microfacet import Microfacet

__all__ = ["RES", "rough_plastic_tables"]

#: Number of cosine nodes of the transmittance table (Mitsuba's ``MI_ROUGH_TRANSMITTANCE_RES``).
RES = 64


def _directional(ggx: bool, alpha: float, eta: float, transmit: bool) -> np.ndarray:
    """``T(mu_j)`` (transmit=True) or ``R(mu_j)`` at the RES table cosines, float64 (RES,)."""
    n = 32 if eta > 1 else 128
    x, w = np.polynomial.legendre.leggauss(n)
    x = 0.5 * x + 0.5  # nodes on [0, 1]; weights get a factor 1/2 per axis below
    ux, uy = np.meshgrid(x, x, indexing="xy")
    wx, wy = np.meshgrid(w, w, indexing="xy")
    u = torch.from_numpy(np.stack([ux.ravel(), uy.ravel()], -1))              # (Q, 2)
    wq = torch.from_numpy((wx * wy).ravel() * 0.25)                              # (Q,)

    mu = np.maximum(1e-6, np.linspace(0.0, 1.0, RES))
    wi = torch.from_numpy(np.stack([np.sqrt(1 - mu * mu), np.zeros_like(mu), mu], -1))  # (RES, 3)
    q = u.shape[0]
    wi_l = wi[:, None, :].expand(RES, q, 3).reshape(-1, 3)
    u_l = u[None].expand(RES, q, 2).reshape(-1, 2)
    nl = wi_l.shape[0]
    one = torch.ones(nl, dtype=torch.float64)
    distr = Microfacet(alpha * one, alpha * one, torch.full((nl,), ggx), torch.ones(nl, dtype=torch.bool))

    # Visible normals at the quadrature nodes
    m = distr.sample_normal(wi_l, u_l)
    cos_im = (wi_l * m).sum(-1)
    f, cos_t, _, eta_ti = fresnel_dielectric(cos_im, eta * one)
    if transmit:
        wo = refract(wi_l, m, cos_t, eta_ti)
        val = distr.smith_g1(wo, m) * (1.0 - f)
        val = torch.where(wo[:, 2] * wi_l[:, 2] >= 0, torch.zeros_like(val), val)
    else:
        wo = reflect(wi_l, m)
        val = distr.smith_g1(wo, m) * f
        val = torch.where((wo[:, 2] <= 0) | (wi_l[:, 2] <= 0), torch.zeros_like(val), val)
    return (val.reshape(RES, q) * wq[None]).sum(-1).numpy()


@functools.lru_cache(maxsize=256)
def rough_plastic_tables(ggx: bool, alpha: float, eta: float):
    """Tables of the ``roughplastic`` coating.

    Args:
        ggx: GGX (True) or Beckmann (False) distribution.
        alpha: roughness (isotropic; clamped to 1e-4 like Mitsuba).
        eta: relative IOR ``int_ior / ext_ior``.

    Returns:
        ``(T_ext, R_int, T_avg)``: (RES,) float64 external transmittance table over
        ``cos(theta)``; the internal reflectance scalar (Mitsuba's ``m_internal_reflectance``);
        and ``T_avg = 2 \\int_0^1 T_ext(mu) mu dmu`` (cosine-weighted mean transmittance, only used
        by :meth:`SurfaceBSDF.albedo`).
    """
    alpha = max(float(alpha), 1e-4)
    t_ext = _directional(ggx, alpha, eta, transmit=True)
    mu = np.maximum(1e-6, np.linspace(0.0, 1.0, RES))
    r_int = float(np.mean(_directional(ggx, alpha, 1.0 / eta, transmit=False) * mu) * 2.0)
    # Cosine-weighted average of the piecewise-linear table (fine midpoint rule)
    x = (np.arange(4096) + 0.5) / 4096
    t_avg = float(2.0 * np.mean(np.interp(x, np.linspace(0.0, 1.0, RES), t_ext) * x))
    return t_ext, r_int, t_avg
