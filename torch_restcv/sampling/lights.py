"""Light sampling: power-proportional selection of emissive triangles through an alias table.

Selection costs O(1) per sample whatever the number of emissive triangles (Walker 1977; Vose 1991
construction), then a uniform point on the chosen triangle. Densities are returned in the *area*
measure; the integrator converts to solid angle with ``dist^2 / |cos theta_light|``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .warps import square_to_uniform_triangle
from ..vecmath import dot, length

__all__ = ["AliasTable", "EmitterSampler", "LightSample", "luminance", "connect_to_light"]

_LUM = (0.2126, 0.7152, 0.0722)  # Rec. 709 luminance weights


def luminance(rgb: torch.Tensor) -> torch.Tensor:
    """Rec. 709 luminance of (*, 3) linear RGB -> (*)."""
    return rgb[..., 0] * _LUM[0] + rgb[..., 1] * _LUM[1] + rgb[..., 2] * _LUM[2]


class AliasTable:
    """Discrete distribution over n outcomes with O(1) sampling.

    Args:
        weights: (n,) non-negative finite weights, not all zero.

    ``sample(u)`` maps (N,) uniforms to indices (N,) int64; ``pmf`` (n,) holds the normalised weights.
    """

    def __init__(self, weights: torch.Tensor):
        w = weights.detach().to("cpu", torch.float64).numpy()
        if w.ndim != 1 or w.size == 0 or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError("AliasTable: weights must be a non-empty 1-D array of finite values >= 0 with a positive sum")
        n = w.size
        pmf = w / w.sum()
        scaled = pmf * n
        prob = np.ones(n)
        alias = np.arange(n)
        small = list(np.nonzero(scaled < 1.0)[0][::-1])
        large = list(np.nonzero(scaled >= 1.0)[0][::-1])
        # Vose's stable construction: pair each under-full bucket with an over-full donor.
        while small and large:
            s, g = small.pop(), large.pop()
            prob[s], alias[s] = scaled[s], g
            scaled[g] = (scaled[g] + scaled[s]) - 1.0
            (small if scaled[g] < 1.0 else large).append(g)
        dev = weights.device
        self.n = n
        self.pmf = torch.as_tensor(pmf, dtype=torch.float32, device=dev)
        self.prob = torch.as_tensor(prob, dtype=torch.float32, device=dev)
        self.alias = torch.as_tensor(alias, dtype=torch.int64, device=dev)

    def sample(self, u: torch.Tensor) -> torch.Tensor:
        x = u * self.n
        i = x.to(torch.int64).clamp_(0, self.n - 1)
        frac = x - i.to(x.dtype)
        flat = i.reshape(-1)
        prob, alias = self.prob.index_select(0, flat).view(i.shape), self.alias.index_select(0, flat).view(i.shape)
        return torch.where(frac < prob, i, alias)


@dataclass
class LightSample:
    """A sampled point on an emitter. Shapes: (N, 3) vectors, (N,) scalars."""

    p: torch.Tensor         # position
    n: torch.Tensor         # unit emitting-side normal (winding normal)
    radiance: torch.Tensor  # emitted radiance towards the emitting side
    pdf_area: torch.Tensor  # density of p in the area measure (selection included)
    tri: torch.Tensor       # (N,) int64 scene triangle index


class EmitterSampler:
    """Samples points on the scene's emissive triangles proportionally to power (area x luminance).

    Args:
        vertices: (T, 3, 3) scene triangles.
        emission: (T, 3) emitted radiance per triangle (the selection weight: on a textured triangle
            the estimate of its mean radiance, see :mod:`torch_restcv.materials.emission`).
        textures: the scene's :class:`~torch_restcv.materials.emission.EmissionTextures` (``SceneGeometry.
            emission_textures``), or None: a sampled point's radiance is then the texture there.

    Textured emitters keep this pmf (area x luminance of the mean estimate) and the uniform point on
    the triangle: any fixed positive per-triangle pmf gives an unbiased estimator as long as the
    density :meth:`pdf_area` reports is the one the point was drawn with, which NEE and the MIS
    weights of emitter hits both use; only the variance depends on how well it follows the texture.

    Attributes:
        emissive: (E,) int64 indices of emissive triangles in the scene.
        tri_pdf: (T,) selection probability of every scene triangle (0 when not emissive), for MIS.
        use_cdf: select through the alias table (True), or uniformly (False; exact only when all
            emissive triangles have the same power, which ``scene.features`` checks before it
            turns the CDF off).
    """

    def __init__(self, vertices: torch.Tensor, emission: torch.Tensor, textures=None):
        self.textures = textures
        e1 = vertices[:, 1] - vertices[:, 0]
        e2 = vertices[:, 2] - vertices[:, 0]
        cr = torch.cross(e1, e2, dim=-1)
        area = 0.5 * length(cr)
        # In float64: area x radiance overflows float32 for emitters brighter than ~1e38 / area.
        power = area.double() * luminance(emission.double()).clamp_min(0.0)
        self.emissive = torch.nonzero(power > 0).flatten()
        self.num_emitters = int(self.emissive.numel())
        self.area = area
        self.tri_pdf = torch.zeros_like(area)
        self._vertices = vertices
        self._emission = emission
        self._normal = cr / area.clamp_min(torch.finfo(area.dtype).tiny).unsqueeze(-1) * 0.5
        self.use_cdf = True
        if self.num_emitters == 0:
            self.table = None
            return
        self.table = AliasTable(power[self.emissive])
        self.tri_pdf[self.emissive] = self.table.pmf.to(area.dtype)
        self._pdf_area = self.tri_pdf / area.clamp_min(torch.finfo(area.dtype).tiny)   # (T,) area density
        # One row per emissive triangle, so that a light sample is one row gather:
        # [0:9] corners, [9:12] unit normal, [12:15] radiance, [15] area density.
        e = self.emissive
        self._rows = torch.cat([vertices[e].reshape(-1, 9), self._normal[e], emission[e],
                                (self.tri_pdf[e] / area[e]).unsqueeze(-1)], dim=1).contiguous()

    def _select(self, u_select: torch.Tensor) -> torch.Tensor:
        """(N,) rows of the emissive triangles chosen by (N,) uniforms (proportionally to power)."""
        if self.use_cdf:
            return self.table.sample(u_select)
        # equal powers: uniform selection, no alias-table lookups
        return (u_select * self.num_emitters).to(torch.int64).clamp_(0, self.num_emitters - 1)

    def select(self, u_select: torch.Tensor) -> torch.Tensor:
        """(N,) scene triangles chosen by (N,) uniforms, the triangle choice of :meth:`sample` alone
        (for callers that look up the point themselves; its area density is :meth:`pdf_area`)."""
        return self.emissive.index_select(0, self._select(u_select))

    def sample(self, u_select: torch.Tensor, u_pos: torch.Tensor) -> LightSample:
        """Sample (N,) emitter points from (N,) and (N, 2) uniforms."""
        k = self._select(u_select)
        tri = self.emissive.index_select(0, k)
        g = self._rows.index_select(0, k)
        b = square_to_uniform_triangle(u_pos)
        b1, b2 = b[:, 0:1], b[:, 1:2]
        p = g[:, 0:3] * (1.0 - b1 - b2) + g[:, 3:6] * b1 + g[:, 6:9] * b2
        radiance = g[:, 12:15]
        if self.textures is not None:   # the texture at the sampled point (its uv from the same (b1, b2))
            radiance = self.textures.eval_bary(tri, b, radiance)
        return LightSample(p=p, n=g[:, 9:12], radiance=radiance, pdf_area=g[:, 15], tri=tri)

    def pdf_area(self, tri: torch.Tensor) -> torch.Tensor:
        """Area density with which :meth:`sample` produces a point on scene triangle ``tri`` (N,)."""
        if self.num_emitters == 0:
            return torch.zeros(tri.shape, dtype=self.area.dtype, device=self.area.device)
        return self._pdf_area.index_select(0, tri.reshape(-1)).reshape(tri.shape)


def connect_to_light(ls: LightSample, p: torch.Tensor):
    """Connection from shading points ``p`` (N, 3) to the sampled light points ``ls``.

    Returns ``(wi, dist2, cos_l, pdf_sa)``: unit directions towards the light (N, 3), squared
    distances (N,), cosines at the light on its emitting side (N,; <= 0 means the light faces away),
    and the light density converted to solid angle at ``p``, ``pdf_area * dist^2 / cos_l`` (N,).
    """
    dvec = ls.p - p
    dist2 = dot(dvec, dvec)
    wi = dvec / torch.sqrt(dist2).clamp_min(1e-20).unsqueeze(-1)
    cos_l = -dot(ls.n, wi)
    pdf_sa = ls.pdf_area * dist2 / cos_l.clamp_min(1e-12)
    return wi, dist2, cos_l, pdf_sa
