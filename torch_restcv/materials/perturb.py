"""Shading-normal perturbations: Mitsuba 3's ``normalmap`` and ``bumpmap`` BSDF adapters.

.. list-table::
   :header-rows: 1

   * - Plugin / parameter
     - Type
     - Description
   * - ``normalmap`` normalmap
     - bitmap, 3 channels (use ``raw``)
     - Tangent-space normals: texel ``c`` is the normal ``2 c - 1`` in the unperturbed shading frame
       (x along the surface's ``dp/du``, z the shading normal), normalised.
   * - ``bumpmap`` (nested texture)
     - bitmap (luminance)
     - Height field h(u, v); only its gradient is used (``BitmapTexture.eval_grad``).
   * - ``bumpmap`` scale
     - float
     - Height scale (Default: 1).
   * - flip_invalid_normals
     - bool
     - Rotate the perturbed normal by 180 degrees about the shading normal where the viewer would
       see its back, ``cos(theta_o) (wo . n') <= 0`` (Default: true).
   * - use_shadowing_function
     - bool
     - Multiply the value by Estevez et al.'s (Ray Tracing Gems, 2019) bump-terminator shadowing
       ``G = 2 / (1 + sqrt(1 + a^2 tan^2 theta_i))``, ``a^2 = min(tan^2(theta_n') / 8, 1)``
       (Default: true).

The perturbed normal (Mitsuba's ``frame``), in world space, from the surface's ``dp/du``, ``dp/dv``
(:class:`~torch_restcv.tracing.surface.SceneGeometry`), shading normal ``n_s`` and geometric
normal ``n_g``:

* normal map: ``n' = normalize(x s + y t + z n_s)``, ``(x, y, z) = 2 c - 1``, with the UV-aligned
  tangent ``s = normalize(dp/du - n_s (n_s . dp/du))`` and ``t = n_s x s``;
* bump map: with ``(h_u, h_v) = scale grad h``, the displaced tangents are
  ``dp/du' = dp/du + n_s (h_u - n_s . dp/du)`` (and the same for v), ``n' = normalize(dp/du' x dp/dv')``,
  turned to the side of ``n_g``.

The nested BSDF is then evaluated in the frame of ``n'`` (tangent ``normalize(x - n' n'_x)`` in the
unperturbed frame; only anisotropic nested BSDFs see the tangent), and, as Mitsuba, a direction
``wi`` counts only where it is on the same side of both frames, ``cos theta_i cos theta_i' > 0``
(for ``eval``, ``pdf`` and ``sample``). All of it is a deterministic function of the hit
(triangle, barycentrics) and ``wo``, so every integrator and shift that re-evaluates a vertex gets
the same BSDF.

Everything here works in the *caller's* local frame: :class:`Perturbation` holds ``n'`` expressed
in it (``MaterialTable.perturbed_normal``); the functions take local ``wo`` / ``wi`` (N, 3).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ..sampling.warps import to_local, to_world
from ..numerics import safe_div
from ..vecmath import dot, flip_z, normalize, take

__all__ = ["Perturbation", "eval_pdf", "sample", "albedo", "shadow_terminator"]


@dataclass
class Perturbation:
    """Per-lane shading-normal perturbation. Shapes: ``n`` (N, 3), the rest (N,) bool.

    ``n``: unit perturbed normal in the caller's local frame before the viewer-dependent flip
    ((0, 0, 1): unperturbed lane, which the functions below leave exactly as it is);
    ``pre_flip``: mirror ``wo``, ``wi`` to the front first when ``wo`` is below (a perturbation inside
    a ``twosided``); ``flip_invalid`` / ``shadowing``: Mitsuba's ``flip_invalid_normals`` /
    ``use_shadowing_function``.
    """

    n: torch.Tensor
    pre_flip: torch.Tensor
    flip_invalid: torch.Tensor
    shadowing: torch.Tensor

    @staticmethod
    def identity(n: int, device=None, dtype=torch.float32) -> "Perturbation":
        """``n`` unperturbed lanes."""
        z = torch.zeros(n, 3, device=device, dtype=dtype)
        z[:, 2] = 1.0
        f = torch.zeros(n, dtype=torch.bool, device=device)
        return Perturbation(z, f, f, f)

    def __len__(self) -> int:
        return self.n.shape[0]

    def __getitem__(self, idx) -> "Perturbation":
        return Perturbation(*(take(getattr(self, f.name), idx) for f in dataclasses.fields(self)))

    def where(self, mask: torch.Tensor, other: "Perturbation") -> "Perturbation":
        """Per lane ``self`` where ``mask (N,)``, else ``other``."""
        return Perturbation(torch.where(mask[:, None], self.n, other.n.to(self.n.dtype)),
                            *(torch.where(mask, getattr(self, k), getattr(other, k))
                              for k in ("pre_flip", "flip_invalid", "shadowing")))

    def to(self, device=None, dtype=None) -> "Perturbation":
        return Perturbation(self.n.to(device=device, dtype=dtype or self.n.dtype), self.pre_flip.to(device),
                            self.flip_invalid.to(device), self.shadowing.to(device))


def _frame(p: Perturbation, wo: torch.Tensor):
    """``(pre (N,) bool, s, t, n (N, 3))``: the mirrored lanes and the perturbed frame seen from ``wo``
    (already mirrored where ``pre``), in the caller's local coordinates."""
    pre = p.pre_flip & (wo[:, 2] < 0)
    wo = flip_z(wo, pre)
    n = p.n.to(wo.dtype)
    # flip_invalid_normals: (x, y, z) -> (-x, -y, z) where wo would see the perturbed surface's back
    flip = p.flip_invalid & (wo[:, 2] * dot(wo, n) <= 0)
    sign = (1.0 - 2.0 * flip.to(n.dtype))[:, None]
    n = torch.cat([n[:, :2] * sign, n[:, 2:]], dim=-1)
    # Tangent: the local x axis made orthogonal to n (x itself when unperturbed); y where n ~ +-x
    ex = torch.zeros_like(n)
    ex[:, 0] = 1.0
    s = ex - n * n[:, 0:1]
    ey = torch.zeros_like(n)
    ey[:, 1] = 1.0
    bad = (dot(s, s) < 1e-12)[:, None].to(n.dtype)
    s = normalize(s * (1.0 - bad) + (ey - n * n[:, 1:2]) * bad)
    t = torch.cross(n, s, dim=-1)
    return pre, s, t, n


def _tan2(v: torch.Tensor) -> torch.Tensor:
    """``tan^2 theta`` of (N, 3) unit vectors (0 where ``cos theta = 0``: only met where the value is 0)."""
    z2 = v[:, 2] * v[:, 2]
    return safe_div((1.0 - z2).clamp_min(0.0), z2)


def shadow_terminator(n: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(N,) Estevez et al.'s shadowing of direction ``w`` on a surface whose normal was bent to ``n``
    (both unit, in the unperturbed frame): ``2 / (1 + sqrt(1 + a^2 tan^2 theta_w))``, ``a^2 =
    min(tan^2(theta_n) / 8, 1)``; 1 for an unperturbed normal."""
    a2 = (0.125 * _tan2(n)).clamp(max=1.0)
    return 2.0 / (1.0 + torch.sqrt(1.0 + a2 * _tan2(w)))


def _same_side(wi: torch.Tensor, wi_p: torch.Tensor) -> torch.Tensor:
    """(N,) bool: ``wi`` is on the same side of the unperturbed and the perturbed surface."""
    return wi[:, 2] * wi_p[:, 2] > 0


def eval_pdf(bsdf, wo: torch.Tensor, wi: torch.Tensor):
    """``(f, pdf)`` of ``bsdf`` (a SurfaceBSDF with ``perturb``) for local ``wo``, ``wi`` (N, 3)."""
    p = bsdf.perturb
    inner = dataclasses.replace(bsdf, perturb=None)
    pre, s, t, n = _frame(p, wo)
    wo, wi = flip_z(wo, pre), flip_z(wi, pre)
    wi_p = to_local(wi, s, t, n)
    f, pdf = inner.eval_pdf(to_local(wo, s, t, n), wi_p)
    ok = _same_side(wi, wi_p).to(f.dtype)
    g = torch.where(p.shadowing, shadow_terminator(n, wi), torch.ones_like(ok))
    return f * (ok * g)[:, None], pdf * ok


def sample(bsdf, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor):
    """``BSDFSample`` of ``bsdf`` (with ``perturb``): the nested BSDF's sample in the perturbed frame,
    brought back to the caller's, rejected where it changes side, weighted by the shadowing."""
    p = bsdf.perturb
    inner = dataclasses.replace(bsdf, perturb=None)
    pre, s, t, n = _frame(p, wo)
    wo = flip_z(wo, pre)
    bs = inner.sample(to_local(wo, s, t, n), u1, u2)
    wi = to_world(bs.wi, s, t, n)
    ok = _same_side(wi, bs.wi) & bs.valid
    g = torch.where(p.shadowing, shadow_terminator(n, wi), torch.ones_like(bs.pdf))
    okf = ok.to(bs.weight.dtype)
    bs.weight = bs.weight * (okf * g)[:, None]
    bs.pdf = bs.pdf * okf
    bs.valid = ok
    bs.wi = flip_z(wi, pre)
    return bs


def albedo(bsdf, wo: torch.Tensor) -> torch.Tensor:
    """(N, 3) the nested BSDF's albedo seen from ``wo`` in the perturbed frame."""
    inner = dataclasses.replace(bsdf, perturb=None)
    pre, s, t, n = _frame(bsdf.perturb, wo)
    return inner.albedo(to_local(flip_z(wo, pre), s, t, n))
