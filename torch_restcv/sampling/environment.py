"""The environment: radiance arriving from infinitely far away (``constant`` and ``envmap`` emitters).

One home for the light of rays that leave the scene. :class:`Environment` is built once per
Renderer on its device and answers, for unit world directions ``d`` (pointing away from the scene):

* :meth:`Environment.eval` -- radiance L_e(d), (N, 3);
* :meth:`Environment.sample` -- a direction drawn proportionally to (approximately) luminance,
  with its radiance and solid-angle density (:meth:`Environment.sample_direction`: without the radiance);
* :meth:`Environment.pdf` -- that density for given directions (0 for a constant environment,
  which is not sampled: its misses are BSDF-sampled with MIS weight 1).

Mitsuba 3 ``envmap`` conventions (src/emitters/envmap.cpp), followed exactly for :meth:`eval`:

* local direction v = to_world^-1 d; latitude-longitude coordinates
  u = atan2(v_x, -v_z) / (2 pi) (mod 1), t = acos(v_y) / pi -- +y is up, row 0 is the zenith;
* the bitmap (H, W) is padded with a copy of its first column (periodic in u) and looked up
  bilinearly: column coordinate x = ((u - 1/(2W)) mod 1) W, i.e. texel centres at u = (i + 1/2) / W,
  row coordinate y = t (H - 1), i.e. the first and last rows sit exactly on the poles;
* ``scale`` multiplies the interpolated radiance.

Sampling is our own piecewise-constant distribution over the W x (H - 1) bilinear cells: cell
(y, x) has weight (mean luminance of its 4 texels) x (its solid angle
Omega_y = (2 pi / W)(cos theta_y - cos theta_{y+1})), i.e. luminance x sin(theta) integrated over the
cell; a cell is chosen through one flat CDF (``cumsum`` + ``searchsorted``) and the direction is
uniform in solid angle inside it, so the density p(d) = P(cell) / Omega_y is bounded (no 1/sin(theta)
pole). A cell whose 4 texels are black has P = 0 and radiance 0 everywhere inside (bilinear
interpolation of non-negative RGB), so the sampler covers the support of L_e.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import SceneError
from ..vecmath import unit
from .lights import luminance

__all__ = ["EnvironmentMap", "Environment", "load_envmap", "split_light_choice"]


@dataclass
class EnvironmentMap:
    """Scene-side description of an ``envmap`` emitter (host tensors; :class:`Environment` is the device part).

    Attributes:
        data: (H, W, 3) float32 linear RGB radiance of the lat-long bitmap (before ``scale``).
        scale: radiance scale factor.
        to_world: (4, 4) float64 emitter-to-world transform (only its rotation is used).
        filename: where ``data`` came from, for messages.
    """

    data: torch.Tensor
    scale: float = 1.0
    to_world: torch.Tensor | None = None
    filename: str = "<array>"


def load_envmap(path: str | Path, scale: float = 1.0, to_world: np.ndarray | None = None,
                where: str = "envmap") -> EnvironmentMap:
    """Read and validate an environment bitmap: EXR, PFM, Radiance ``.hdr`` (:mod:`torch_restcv.io.rgbe`), or an
    8/16-bit image decoded from sRGB, as Mitsuba does.

    Raises:
        SceneError: unreadable file, NaN/Inf or negative values, fewer than 2 x 3 pixels, a
            ``to_world`` that is not a rotation (times a uniform scale), or a bad ``scale``.
    """
    from ..io.errors import ImageIOError
    from ..io.images import read_image
    from ..io.rgbe import read_rgbe

    path = Path(path)
    try:
        if path.suffix.lower() == ".hdr" and path.is_file():
            data = read_rgbe(path)    # RGBE decodes to finite values >= 0
        else:
            data = read_image(path)   # (H, W, 3) float32 linear; SceneError on missing file / NaN / Inf
    except (SceneError, ImageIOError) as e:
        raise SceneError(f"{where}: envmap: {e}") from None
    if (data < 0).any():
        bad = int((data < 0).any(axis=-1).sum())
        raise SceneError(f"{where}: '{path}': environment map has {bad} pixels with negative values")
    return make_envmap(data, scale, to_world, where, str(path))


def make_envmap(data, scale: float = 1.0, to_world=None, where: str = "envmap",
                filename: str = "<array>") -> EnvironmentMap:
    """Validate an in-memory (H, W, 3) radiance array into an :class:`EnvironmentMap`."""
    try:
        arr = np.asarray(data, dtype=np.float32)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: '{filename}': environment map data must be an (H, W, 3) array of numbers") from None
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise SceneError(f"{where}: '{filename}': environment map must be (H, W, 3), got {arr.shape}")
    if arr.shape[0] < 3 or arr.shape[1] < 2:
        raise SceneError(f"{where}: '{filename}': environment map must be at least 2 x 3 pixels (W x H), "
                         f"got {arr.shape[1]} x {arr.shape[0]}")
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise SceneError(f"{where}: '{filename}': environment map values must be finite and >= 0")
    scale = float(scale)
    if not (math.isfinite(scale) and scale >= 0):
        raise SceneError(f"{where}: envmap 'scale' must be a finite number >= 0, got {scale!r}")
    m = np.eye(4) if to_world is None else np.asarray(to_world, dtype=np.float64)
    lin = m[:3, :3]
    s = np.cbrt(abs(np.linalg.det(lin)))
    if not (s > 0 and np.allclose(lin.T @ lin, (s * s) * np.eye(3), rtol=1e-4, atol=1e-6 * s * s)):
        raise SceneError(f"{where}: envmap 'to_world' must be a rotation (times a uniform scale), "
                         f"got {m[:3, :3].tolist()}")
    return EnvironmentMap(data=torch.from_numpy(np.ascontiguousarray(arr)), scale=scale,
                          to_world=torch.from_numpy(m.copy()), filename=filename)


class Environment:
    """Device-side environment emitter (see module docstring). Build with :meth:`constant` / :meth:`from_map`.

    Attributes:
        samplable: :meth:`sample` / :meth:`pdf` are meaningful (a bitmap with non-zero luminance).
            A constant environment is not sampled (pdf 0: BSDF sampling alone, MIS weight 1).
        center, radius: bounding sphere of the scene, for the far end of environment shadow rays.
    """

    def __init__(self, device, constant: torch.Tensor | None = None, envmap: EnvironmentMap | None = None,
                 center: torch.Tensor | None = None, radius: float = 1.0):
        self.device = torch.device(device)
        self.center = torch.zeros(3, device=self.device) if center is None else center.to(self.device, torch.float32)
        self.radius = float(radius)
        self.samplable = False
        self._const = None
        if envmap is None:
            self._const = torch.as_tensor(constant, dtype=torch.float32).reshape(3).to(self.device)
            return
        self.filename = envmap.filename
        data = envmap.data.to(torch.float32)
        H, W = int(data.shape[0]), int(data.shape[1])
        self.H, self.W = H, W
        # Padded (H, W + 1, 3): the extra column repeats column 0 (periodic in u); scale folded in.
        tex = torch.cat([data, data[:, :1]], dim=1) * float(envmap.scale)
        self._tex = tex.reshape(-1, 3).contiguous().to(self.device)          # (H (W+1), 3)
        m = envmap.to_world if envmap.to_world is not None else torch.eye(4, dtype=torch.float64)
        lin = m[:3, :3].to(torch.float64)
        lin = lin / torch.linalg.det(lin).abs().pow(1.0 / 3.0)              # pure rotation
        self._R = lin.to(self.device, torch.float32)                         # world = R local
        # ---- Sampling distribution over the (H - 1) x W bilinear cells (float64 build) ------------
        lum = luminance(tex.double()).clamp_min(0.0)                         # (H, W + 1)
        cell_lum = 0.25 * (lum[:-1, :-1] + lum[:-1, 1:] + lum[1:, :-1] + lum[1:, 1:])   # (H - 1, W)
        cos_row = torch.cos(torch.arange(H, dtype=torch.float64) * (math.pi / (H - 1)))  # (H,)
        omega = (2.0 * math.pi / W) * (cos_row[:-1] - cos_row[1:]).clamp_min(0.0)        # (H - 1,)
        w = (cell_lum * omega[:, None]).reshape(-1)
        total = float(w.sum())
        self._cos_row = cos_row.to(self.device, torch.float32)
        if total > 0:
            self.samplable = True
            cdf = torch.cumsum(w, 0) / total
            cdf[-1] = 1.0
            pmf = w / total
            self._cdf = cdf.to(self.device)                                  # (C,) float64, C = (H-1) W
            self._pdf_cell = (pmf / omega.repeat_interleave(W).clamp_min(1e-300)).to(self.device, torch.float32)

    # ---- Construction ----------------------------------------------------------------------------
    @classmethod
    def constant(cls, radiance: torch.Tensor, device=None) -> "Environment":
        """Uniform radiance (3,) from every direction (Mitsuba ``constant``)."""
        return cls(radiance.device if device is None else device, constant=radiance)

    @classmethod
    def from_map(cls, envmap: EnvironmentMap, device, vertices: torch.Tensor | None = None) -> "Environment":
        """A bitmap environment; ``vertices`` (..., 3) give the scene's bounding sphere (shadow rays)."""
        center, radius = None, 1.0
        if vertices is not None and vertices.numel():
            v = vertices.reshape(-1, 3).to(torch.float32)
            lo, hi = v.amin(0), v.amax(0)
            center, radius = 0.5 * (lo + hi), max(float(0.5 * (hi - lo).norm()), 1e-4)
        return cls(device, envmap=envmap, center=center, radius=radius)

    @classmethod
    def of_scene(cls, scene, device, vertices: torch.Tensor | None = None) -> "Environment | None":
        """The scene's environment (its ``envmap``, else its constant ``env_radiance``), or None."""
        em = getattr(scene, "envmap", None)
        if em is not None:
            return cls.from_map(em, device, scene.vertices if vertices is None else vertices)
        if scene.env_radiance is not None:
            return cls.constant(scene.env_radiance.to(torch.float32), device)
        return None

    # ---- Lat-long mapping ------------------------------------------------------------------------
    def _uv(self, d: torch.Tensor):
        """(x, y) continuous texel coordinates (N,) of world directions (N, 3), Mitsuba's mapping."""
        v = unit(d @ self._R)                                  # local = R^T d (rows: d^T R)
        u = torch.atan2(v[:, 0], -v[:, 2]) * (0.5 / math.pi)
        t = torch.acos(v[:, 1].clamp(-1.0, 1.0)) * (1.0 / math.pi)
        x = torch.remainder(u - 0.5 / self.W, 1.0) * self.W
        return x, t * (self.H - 1)

    def eval(self, d: torch.Tensor) -> torch.Tensor:
        """(N, 3) radiance arriving from unit world directions ``d`` (N, 3) (bilinear, times ``scale``)."""
        if self._const is not None:
            return self._const.to(d.dtype).expand(d.shape[0], 3)
        x, y = self._uv(d.to(torch.float32))
        ix = x.floor().clamp(0, self.W - 1)
        iy = y.floor().clamp(0, self.H - 2)
        fx, fy = (x - ix).unsqueeze(-1), (y - iy).unsqueeze(-1)
        i = iy.to(torch.int64) * (self.W + 1) + ix.to(torch.int64)
        tex = self._tex
        v00, v10 = tex.index_select(0, i), tex.index_select(0, i + 1)
        v01, v11 = tex.index_select(0, i + self.W + 1), tex.index_select(0, i + self.W + 2)
        top = v00 + fx * (v10 - v00)
        bot = v01 + fx * (v11 - v01)
        return (top + fy * (bot - top)).to(d.dtype)

    def pdf(self, d: torch.Tensor) -> torch.Tensor:
        """(N,) solid-angle density with which :meth:`sample` draws unit world directions ``d`` (N, 3)."""
        if not self.samplable:
            return torch.zeros(d.shape[0], dtype=d.dtype, device=d.device)
        x, y = self._uv(d.to(torch.float32))
        ix = x.floor().clamp(0, self.W - 1).to(torch.int64)
        iy = y.floor().clamp(0, self.H - 2).to(torch.int64)
        return self._pdf_cell.index_select(0, iy * self.W + ix).to(d.dtype)

    def sample(self, u: torch.Tensor):
        """Draw directions from (N, 3) uniforms: ``(d, radiance, pdf)``, (N, 3) unit world, (N, 3), (N,).

        ``u[:, 0]`` picks the cell through the CDF, ``u[:, 1:3]`` place the direction uniformly in
        solid angle inside it (cos theta linear in u1, phi linear in u2). Only for ``samplable``.
        """
        d, pdf = self.sample_direction(u)
        return d, self.eval(d), pdf

    def sample_direction(self, u: torch.Tensor):
        """:meth:`sample` without the radiance lookup: ``(d (N, 3), pdf (N,))``, for callers that
        evaluate the radiance later themselves (ReSTIR DI's candidates)."""
        C = self._cdf.shape[0]
        k = torch.searchsorted(self._cdf, u[:, 0].to(torch.float64).unsqueeze(-1), right=True).squeeze(-1)
        k = k.clamp_(0, C - 1)
        iy, ix = k // self.W, k % self.W
        c0, c1 = self._cos_row.index_select(0, iy), self._cos_row.index_select(0, iy + 1)
        cos_t = (c0 + u[:, 1] * (c1 - c0)).clamp(-1.0, 1.0)
        sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp_min(0.0))
        phi = (2.0 * math.pi) * ((ix.to(u.dtype) + u[:, 2] + 0.5) / self.W)
        local = torch.stack([torch.sin(phi) * sin_t, cos_t, -torch.cos(phi) * sin_t], dim=-1)
        d = unit(local @ self._R.T)
        return d, self._pdf_cell.index_select(0, k)

    def far_point(self, p: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """(N, 3) end point of a shadow ray from ``p`` towards the environment along ``d``: outside the scene."""
        r = self.radius + (p - self.center).norm(dim=-1, keepdim=True)
        return p + d * (2.0 * r)


def split_light_choice(u: torch.Tensor, env_select: float):
    """Split uniforms ``u`` (N,) between the environment (``u < env_select``) and the area emitters.

    Returns ``(pick_env (N,) bool, u_env (N,), u_area (N,))``: each part rescaled to [0, 1), so that
    the chosen sampler sees a uniform variable (the other one's is a placeholder). ``env_select`` in
    (0, 1]; with 1 every sample is an environment one.
    """
    below = 1.0 - 2.0 ** -24
    pick_env = u < env_select
    u_env = (u / env_select).clamp(max=below)
    if env_select >= 1:
        return pick_env, u_env, torch.zeros_like(u)
    return pick_env, u_env, ((u - env_select) / (1.0 - env_select)).clamp(0.0, below)
