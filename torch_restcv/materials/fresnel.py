"""Fresnel equations, reflection and refraction in the local frame (Mitsuba's ``fresnel.h`` models).

All functions are batched over a leading ``(N,)`` (or ``(N, 3)`` for spectral conductor terms)
and follow the input dtype/device.
"""
from __future__ import annotations

import torch

from ..numerics import safe_sqrt
from ..vecmath import dot

__all__ = ["fresnel_dielectric", "fresnel_conductor", "fresnel_diffuse_reflectance", "reflect",
           "reflect_local", "refract", "refract_local"]


def fresnel_dielectric(cos_theta_i: torch.Tensor, eta: torch.Tensor):
    """Unpolarised Fresnel reflectance of a dielectric interface.

    The normal points to the side of lower density when ``eta > 1``; a negative ``cos_theta_i``
    means the ray arrives from the inside. Total internal reflection gives ``F = 1``.

    Args:
        cos_theta_i: (*,) cosine between the normal and the incident direction.
        eta: (*,) relative IOR ``int_ior / ext_ior`` (broadcastable).

    Returns:
        ``(F, cos_theta_t, eta_it, eta_ti)``, each (*,):
        ``F`` reflectance; ``cos_theta_t`` signed cosine of the refracted direction (opposite
        sign to ``cos_theta_i``, 0 under TIR); ``eta_it`` relative IOR along the direction of
        travel; ``eta_ti = 1 / eta_it`` (scale of the tangential components on refraction).
    """
    eta = torch.as_tensor(eta, dtype=cos_theta_i.dtype, device=cos_theta_i.device).expand_as(cos_theta_i)
    outside = cos_theta_i >= 0
    eta_it = torch.where(outside, eta, 1.0 / eta)
    eta_ti = torch.where(outside, 1.0 / eta, eta)

    # Snell's law: squared cosine of the transmitted direction
    cos_t_sqr = 1.0 - (1.0 - cos_theta_i * cos_theta_i) * eta_ti * eta_ti
    cos_i = cos_theta_i.abs()
    cos_t = safe_sqrt(cos_t_sqr)

    # Amplitudes of the s- and p-polarised reflected waves
    den_s = cos_i + eta_it * cos_t
    den_p = cos_t + eta_it * cos_i
    special = (eta == 1) | (cos_i == 0)
    a_s = (cos_i - eta_it * cos_t) / torch.where(special, torch.ones_like(den_s), den_s)
    a_p = (cos_t - eta_it * cos_i) / torch.where(special, torch.ones_like(den_p), den_p)
    r = 0.5 * (a_s * a_s + a_p * a_p)
    # Index-matched interfaces transmit everything; grazing incidence reflects everything
    r = torch.where(special, torch.where(eta == 1, torch.zeros_like(r), torch.ones_like(r)), r)

    cos_theta_t = torch.where(cos_theta_i >= 0, -cos_t, cos_t)
    return r, cos_theta_t, eta_it, eta_ti


def fresnel_conductor(cos_theta_i: torch.Tensor, eta: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Unpolarised Fresnel reflectance of a conductor with complex IOR ``eta + i k``.

    Uses the closed form of K. D. Moeller, *Optics* (1988) with
    ``a^2 + b^2 = sqrt((eta^2 - k^2 - sin^2)^2 + 4 eta^2 k^2)``; assumes light arrives from the
    outside (``cos_theta_i >= 0``).

    Args:
        cos_theta_i: (N, 1) or (N,) cosine of the incident angle.
        eta, k: (N, 3) real and imaginary parts of the relative IOR.

    Returns:
        (N, 3) reflectance in [0, 1].
    """
    c = cos_theta_i if cos_theta_i.dim() == eta.dim() else cos_theta_i[..., None]
    c2 = c * c
    s2 = 1.0 - c2
    s4 = s2 * s2
    t1 = eta * eta - k * k - s2
    a2pb2 = safe_sqrt(t1 * t1 + 4.0 * eta * eta * k * k)
    a = safe_sqrt(0.5 * (a2pb2 + t1))
    # Perpendicular (s) component
    term1 = a2pb2 + c2
    term2 = 2.0 * c * a
    r_s = (term1 - term2) / torch.clamp(term1 + term2, min=torch.finfo(c.dtype).tiny)
    # Parallel (p) component relative to r_s
    term3 = a2pb2 * c2 + s4
    term4 = term2 * s2
    r_p = r_s * (term3 - term4) / torch.clamp(term3 + term4, min=torch.finfo(c.dtype).tiny)
    return 0.5 * (r_s + r_p)


def fresnel_diffuse_reflectance(eta: float) -> float:
    """Hemispherically averaged Fresnel reflectance ``F_dr`` for a relative IOR ``eta`` (scalar).

    Same fits as Mitsuba: Egan & Hilgeman (1973) for ``eta < 1`` and d'Eon & Irving (2011), a
    fifth-order polynomial in ``1 / eta``, otherwise.
    """
    inv = 1.0 / eta
    if eta < 1.0:
        return 0.0636 * inv + 0.6681 + eta * (0.7099 - 1.4399 * eta)
    coeffs = (0.919317, -3.4793, 6.75335, -7.80989, 4.98554, -1.36881)
    acc = 0.0
    for c in reversed(coeffs):  # Horner in 1/eta
        acc = acc * inv + c
    return acc


def reflect_local(w: torch.Tensor) -> torch.Tensor:
    """Mirror ``w (N, 3)`` about the local normal (0, 0, 1)."""
    return torch.cat([-w[..., :2], w[..., 2:]], dim=-1)


def reflect(w: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Mirror ``w (N, 3)`` about the microfacet normal ``m (N, 3)``: ``2 (w.m) m - w``."""
    return 2.0 * dot(w, m).unsqueeze(-1) * m - w


def refract_local(w: torch.Tensor, cos_theta_t: torch.Tensor, eta_ti: torch.Tensor) -> torch.Tensor:
    """Refract ``w (N, 3)`` through the local normal given :func:`fresnel_dielectric`'s outputs."""
    return torch.stack([-eta_ti * w[..., 0], -eta_ti * w[..., 1], cos_theta_t], dim=-1)


def refract(w: torch.Tensor, m: torch.Tensor, cos_theta_t: torch.Tensor, eta_ti: torch.Tensor) -> torch.Tensor:
    """Refract ``w (N, 3)`` through the microfacet normal ``m (N, 3)``.

    ``t = m ((w.m) eta_ti + cos_theta_t) - w eta_ti`` (Walter et al. 2007, Eq. 40 rearranged).
    """
    wm = dot(w, m).unsqueeze(-1)
    return m * (wm * eta_ti[..., None] + cos_theta_t[..., None]) - w * eta_ti[..., None]
