"""Light sampling: power-proportional selection of emissive triangles through an alias table.

Selection costs O(1) per sample whatever the number of emissive triangles (Walker 1977; Vose 1991
construction), then a uniform point on the chosen triangle. Densities are returned in the *area*
measure; the integrator converts to solid angle with ``dist^2 / |cos theta_light|``.

Textured emitters (:mod:`torch_restcv.materials.emission`) are importance sampled by their texture:
each textured triangle is split into ``n^2`` congruent cells of a regular grid in barycentric
coordinates (cell (i, j, lower): corners (i, j), (i + 1, j), (i, j + 1) in units of 1/n; upper:
(i + 1, j + 1), (i, j + 1), (i + 1, j)), the alias table holds one entry per cell with weight
(cell area) x (the texture's mean luminance over the cell, floored), and a point is uniform in its
cell. The density of a point is then piecewise constant, p(cell) n^2 / A_triangle, and
:meth:`EmitterSampler.pdf_area` needs the point's barycentrics to find its cell. Untextured triangles
are one cell (the whole triangle, the pmf of their power).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .warps import square_to_uniform_triangle, stratified_triangle_points
from ..vecmath import dot, length

__all__ = ["AliasTable", "EmitterSampler", "LightSample", "luminance", "connect_to_light", "cell_index", "cell_point", "cell_valid",
           "TEXTURE_CELLS_MAX", "TEXTURE_CELLS_TOTAL", "MEAN_FLOOR"]

#: Floor of a textured emitter's selection weights, relative to the mean luminance they are measured
#: against (a triangle's: its texture's; a cell's: its triangle's), so that every part that can emit
#: between the estimate points stays selectable.
MEAN_FLOOR = 1e-3
#: Largest grid resolution n (n^2 cells) of a textured emitter triangle.
TEXTURE_CELLS_MAX = 16
#: Budget of cells over all textured emitter triangles: n shrinks for meshes with many of them.
TEXTURE_CELLS_TOTAL = 1 << 16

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
    bary: torch.Tensor | None = None   # (N, 2) barycentrics (b1, b2) of p (None: not a triangle point)


def cell_index(bary: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """(N,) int64 cell of barycentrics ``bary`` (N, 2) in a triangle's n x n grid (``n`` (N,) int64):
    ``2 (i n + j) + upper`` (see the module docstring)."""
    nf = n.to(bary.dtype)
    x, y = bary[:, 0] * nf, bary[:, 1] * nf
    top = n - 1
    i = torch.minimum(x.floor().to(torch.int64).clamp_min(0), top)
    j = torch.minimum(y.floor().to(torch.int64).clamp_min(0), top)
    upper = ((x - i.to(x.dtype)) + (y - j.to(y.dtype)) > 1.0) & (i + j <= n - 2)
    return 2 * (i * n + j) + upper.to(torch.int64)


def cell_valid(cell: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """(N,) bool: slot ``cell`` of an n x n grid is a cell of the triangle (lower cells need
    i + j <= n - 1, upper ones i + j <= n - 2; the other slots of the 2 n^2 stay empty)."""
    ij = cell // 2
    return ij // n + ij % n <= n - 1 - (cell % 2)


def cell_point(cell: torch.Tensor, n: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(N, 2) barycentrics of the point ``w`` (N, 2) of the unit triangle (``square_to_uniform_triangle``)
    mapped into cell ``cell`` (N,) of an n x n grid (``n`` (N,)): uniform in the cell when ``w`` is
    uniform in the unit triangle."""
    nf = n.to(w.dtype).unsqueeze(-1)
    ij = cell // 2
    corner = torch.stack([ij // n, ij % n], -1).to(w.dtype)
    upper = (cell % 2 == 1).unsqueeze(-1)
    return torch.where(upper, corner + 1.0 - w, corner + w) / nf


class EmitterSampler:
    """Samples points on the scene's emissive triangles proportionally to power (area x luminance).

    Args:
        vertices: (T, 3, 3) scene triangles.
        emission: (T, 3) emitted radiance per triangle (the selection weight: on a textured triangle
            the estimate of its mean radiance, see :mod:`torch_restcv.materials.emission`).
        textures: the scene's :class:`~torch_restcv.materials.emission.EmissionTextures` (``SceneGeometry.
            emission_textures``), or None: a sampled point's radiance is then the texture there.

    Textured emitters are sampled by texture-importance cells (module docstring): any fixed positive
    density gives an unbiased estimator as long as the density :meth:`pdf_area` reports (from the
    point's triangle and barycentrics) is the one the point was drawn with, which NEE and the MIS
    weights of emitter hits both use; only the variance depends on how well it follows the texture.
    Scenes without textured emitters never build cells (``cells`` None) and run the per-triangle code.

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
        self.cells = None
        if self.num_emitters == 0:
            # No area emitter (a scene lit by an environment or delta lights only): sampling still
            # answers, with one all-zero row (no radiance, density 0, a normal of length 0 so that the
            # cosine at the light is 0 and every connection is invalid) on scene triangle -1, so that
            # callers that sample unconditionally get exact zeros instead of an error.
            self.table = None
            self._row_tri = torch.full((1,), -1, dtype=torch.int64, device=area.device)
            self._rows = torch.zeros(1, 16, dtype=vertices.dtype, device=vertices.device)
            return
        self._row_tri = self.emissive
        self.table = AliasTable(power[self.emissive])
        self.tri_pdf[self.emissive] = self.table.pmf.to(area.dtype)
        self._pdf_area = self.tri_pdf / area.clamp_min(torch.finfo(area.dtype).tiny)   # (T,) area density
        # One row per emissive triangle, so that a light sample is one row gather:
        # [0:9] corners, [9:12] unit normal, [12:15] radiance, [15] area density.
        e = self.emissive
        self._rows = torch.cat([vertices[e].reshape(-1, 9), self._normal[e], emission[e],
                                (self.tri_pdf[e] / area[e]).unsqueeze(-1)], dim=1).contiguous()
        if textures is not None:
            self._build_cells(power)

    def _build_cells(self, power: torch.Tensor) -> None:
        """Texture-importance cells (module docstring): entries ``(row, cell)`` of the emissive rows, the
        alias table over them, and per scene triangle its grid size and first entry."""
        dev, e = self.area.device, self.emissive
        tex = self.textures.tex_id.index_select(0, e) >= 0                 # (E,) textured rows
        n_tex = int(tex.sum())
        if n_tex == 0:
            return
        n = max(1, min(TEXTURE_CELLS_MAX, int((TEXTURE_CELLS_TOTAL / n_tex) ** 0.5)))
        grid = torch.where(tex, torch.full_like(e, n), torch.ones_like(e))  # (E,) grid size per row
        slots = 2 * grid * grid                                            # lower + upper slots
        first = torch.cumsum(slots, 0) - slots                             # (E,) first entry of each row
        K = int(slots.sum())
        row = torch.repeat_interleave(torch.arange(len(e), device=dev), slots)
        cell = torch.arange(K, device=dev) - first.index_select(0, row)
        g = grid.index_select(0, row)
        valid = cell_valid(cell, g)
        # Weight of a cell: its area A / n^2 times the mean luminance over it (4 x 4 stratified points
        # in the cell, the sampler's own warp), floored like the triangles' mean estimates.
        weight = (power.to(dev).index_select(0, e) / (grid * grid).to(torch.float64)).index_select(0, row)
        t_rows = torch.nonzero(tex.index_select(0, row) & valid).flatten()
        if t_rows.numel():
            w = stratified_triangle_points(4, device=dev)
            S = w.shape[0]
            tri_of = e.index_select(0, row.index_select(0, t_rows))
            lum = torch.zeros(t_rows.numel(), dtype=torch.float64, device=dev)
            for lo in range(0, t_rows.numel(), 1 << 14):                  # bounded memory
                r = t_rows[lo:lo + (1 << 14)]
                b = cell_point(cell.index_select(0, r).repeat_interleave(S), g.index_select(0, r).repeat_interleave(S),
                               w.repeat(r.numel(), 1))
                tt = tri_of[lo:lo + (1 << 14)].repeat_interleave(S)
                Le = self.textures.eval_bary(tt, b.to(torch.float32), torch.zeros(b.shape[0], 3, device=dev))
                lum[lo:lo + r.numel()] = luminance(Le.double()).reshape(-1, S).mean(1)
            tex_mean = luminance(self._emission.double().index_select(0, tri_of))   # the triangle's mean estimate
            area_cell = (self.area.double().index_select(0, tri_of) / (g.index_select(0, t_rows) ** 2).double())
            weight[t_rows] = area_cell * torch.maximum(lum, MEAN_FLOOR * tex_mean)
        weight = torch.where(valid, weight, torch.zeros_like(weight))
        table = AliasTable(weight)
        T = self.area.shape[0]
        self.cells = {"table": table, "row": row, "cell": cell, "grid": g,
                      "pmf": table.pmf.to(dev, self.area.dtype),
                      "tri_grid": torch.ones(T, dtype=torch.int64, device=dev).index_copy(0, e, grid),
                      "tri_first": torch.zeros(T, dtype=torch.int64, device=dev).index_copy(0, e, first)}

    def _select(self, u_select: torch.Tensor) -> torch.Tensor:
        """(N,) rows of the emissive triangles chosen by (N,) uniforms (proportionally to power)."""
        if self.num_emitters == 0:
            return torch.zeros(u_select.shape, dtype=torch.int64, device=u_select.device)   # the zero row
        if self.use_cdf:
            return self.table.sample(u_select)
        # equal powers: uniform selection, no alias-table lookups
        return (u_select * self.num_emitters).to(torch.int64).clamp_(0, self.num_emitters - 1)

    def _point(self, u_select: torch.Tensor, u_pos: torch.Tensor):
        """``(row, tri, bary, pdf_area)`` of the points chosen by (N,) and (N, 2) uniforms; ``pdf_area``
        is None without texture cells (the row's density, ``_rows[:, 15]``)."""
        b = square_to_uniform_triangle(u_pos)
        if self.cells is None:
            k = self._select(u_select)
            return k, self._row_tri.index_select(0, k), b, None
        c = self.cells
        entry = c["table"].sample(u_select)
        k = c["row"].index_select(0, entry)
        g = c["grid"].index_select(0, entry)
        tri = self.emissive.index_select(0, k)
        b = cell_point(c["cell"].index_select(0, entry), g, b)
        # The density from the point's own cell lookup (not the drawn entry's): a point that float32
        # rounding puts on a cell edge gets the same density here as in every later pdf_area call.
        return k, tri, b, self.pdf_area(tri, b)

    def select(self, u_select: torch.Tensor) -> torch.Tensor:
        """(N,) scene triangles chosen by (N,) uniforms, the triangle choice of :meth:`sample` alone
        (scenes without textured emitters; with them use :meth:`point`)."""
        return self._row_tri.index_select(0, self._select(u_select))

    def point(self, u_select: torch.Tensor, u_pos: torch.Tensor):
        """``(tri, bary)``: the triangle (N,) and barycentrics (N, 2) of the points :meth:`sample` draws
        from the same uniforms (for callers that look the point up themselves; its area density is
        :meth:`pdf_area` of both)."""
        _, tri, b, _ = self._point(u_select, u_pos)
        return tri, b

    def sample(self, u_select: torch.Tensor, u_pos: torch.Tensor) -> LightSample:
        """Sample (N,) emitter points from (N,) and (N, 2) uniforms."""
        k, tri, b, pdf = self._point(u_select, u_pos)
        g = self._rows.index_select(0, k)
        b1, b2 = b[:, 0:1], b[:, 1:2]
        p = g[:, 0:3] * (1.0 - b1 - b2) + g[:, 3:6] * b1 + g[:, 6:9] * b2
        radiance = g[:, 12:15]
        if self.textures is not None:   # the texture at the sampled point (its uv from the same (b1, b2))
            radiance = self.textures.eval_bary(tri, b, radiance)
        return LightSample(p=p, n=g[:, 9:12], radiance=radiance, pdf_area=g[:, 15] if pdf is None else pdf, tri=tri,
                           bary=b)

    def pdf_area(self, tri: torch.Tensor, bary: torch.Tensor | None = None) -> torch.Tensor:
        """Area density with which :meth:`sample` produces the point ``bary`` (N, 2) of scene triangle
        ``tri`` (N,) (``bary`` is needed only with texture cells: the density is constant per cell)."""
        if self.num_emitters == 0:
            return torch.zeros(tri.shape, dtype=self.area.dtype, device=self.area.device)
        flat = tri.reshape(-1)
        pdf = self._pdf_area.index_select(0, flat)
        if self.cells is not None:
            if bary is None:
                raise ValueError("EmitterSampler.pdf_area: textured emitters need the point's barycentrics")
            c = self.cells
            g = c["tri_grid"].index_select(0, flat)
            entry = c["tri_first"].index_select(0, flat) + cell_index(bary.reshape(-1, 2), g)
            cell_pdf = c["pmf"].index_select(0, entry) * (g * g).to(pdf.dtype) / self.area.index_select(0, flat)
            pdf = torch.where(self.tri_pdf.index_select(0, flat) > 0, cell_pdf, torch.zeros_like(pdf))
        return pdf.reshape(tri.shape)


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
