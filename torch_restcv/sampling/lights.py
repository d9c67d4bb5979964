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
        return torch.where(frac < self.prob[i], i, self.alias[i])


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
        emission: (T, 3) emitted radiance per triangle.

    Attributes:
        emissive: (E,) int64 indices of emissive triangles in the scene.
        tri_pdf: (T,) selection probability of every scene triangle (0 when not emissive), for MIS.
    """

    def __init__(self, vertices: torch.Tensor, emission: torch.Tensor):
        e1 = vertices[:, 1] - vertices[:, 0]
        e2 = vertices[:, 2] - vertices[:, 0]
        cr = torch.cross(e1, e2, dim=-1)
        area = 0.5 * torch.linalg.norm(cr, dim=-1)
        power = area * luminance(emission).clamp_min(0.0)
        self.emissive = torch.nonzero(power > 0).flatten()
        self.num_emitters = int(self.emissive.numel())
        self.area = area
        self.tri_pdf = torch.zeros_like(area)
        self._vertices = vertices
        self._emission = emission
        self._normal = cr / area.clamp_min(torch.finfo(area.dtype).tiny).unsqueeze(-1) * 0.5
        if self.num_emitters == 0:
            self.table = None
            return
        self.table = AliasTable(power[self.emissive])
        self.tri_pdf[self.emissive] = self.table.pmf.to(area.dtype)

    def sample(self, u_select: torch.Tensor, u_pos: torch.Tensor) -> LightSample:
        """Sample (N,) emitter points from (N,) and (N, 2) uniforms."""
        k = self.table.sample(u_select)
        tri = self.emissive[k]
        v = self._vertices[tri]
        b = square_to_uniform_triangle(u_pos)
        p = v[:, 0] * (1.0 - b[:, 0:1] - b[:, 1:2]) + v[:, 1] * b[:, 0:1] + v[:, 2] * b[:, 1:2]
        pdf = self.tri_pdf[tri] / self.area[tri]
        return LightSample(p=p, n=self._normal[tri], radiance=self._emission[tri], pdf_area=pdf, tri=tri)

    def pdf_area(self, tri: torch.Tensor) -> torch.Tensor:
        """Area density with which :meth:`sample` produces a point on scene triangle ``tri`` (N,)."""
        return self.tri_pdf[tri] / self.area[tri].clamp_min(torch.finfo(self.area.dtype).tiny)


def connect_to_light(ls: LightSample, p: torch.Tensor):
    """Connection from shading points ``p`` (N, 3) to the sampled light points ``ls``.

    Returns ``(wi, dist2, cos_l, pdf_sa)``: unit directions towards the light (N, 3), squared
    distances (N,), cosines at the light on its emitting side (N,; <= 0 means the light faces away),
    and the light density converted to solid angle at ``p``, ``pdf_area * dist^2 / cos_l`` (N,).
    """
    dvec = ls.p - p
    dist2 = (dvec * dvec).sum(-1)
    wi = dvec / torch.sqrt(dist2).clamp_min(1e-20).unsqueeze(-1)
    cos_l = -(ls.n * wi).sum(-1)
    pdf_sa = ls.pdf_area * dist2 / cos_l.clamp_min(1e-12)
    return wi, dist2, cos_l, pdf_sa
