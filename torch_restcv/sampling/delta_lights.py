"""Delta lights: Mitsuba 3's ``point``, ``spot``, ``projector`` and ``directional`` emitters.

They are reached only by emitter sampling (a BSDF sample hits them with probability 0, so there is
no MIS): NEE picks one of the L lights uniformly and adds f(wi) Li |cos| / (1 / L) where

* point (intensity I at x_l): Li = I / |x_l - p|^2, wi towards x_l;
* spot (point light along the local +z axis of ``to_world``): Li = I s(theta) T(uv) / |x_l - p|^2 with
  Mitsuba's falloff s = 1 for theta <= beam_width, (cutoff - theta) / (cutoff - beam_width) up to
  cutoff_angle, 0 beyond, and T its optional projected ``texture`` (1 without one): Mitsuba's spot
  looks the texture up at the local direction d = to_world^-1 (p - x_l) (unnormalised) projected over
  the cone, uv = 1/2 + (d_x, d_y) / (2 d_z tan(cutoff)) (the cone's edge touches the unit square's
  sides), and multiplies it into the intensity;
* projector (a pinhole projecting its ``irradiance`` image E along the local +z axis): with
  l = to_world^-1 (p - x_l) (local, unnormalised), uv = 1/2 - (l_x sx, l_y sy) / l_z, sx = 1 / (2 tan_x),
  sy = 1 / (2 tan_y) (Mitsuba's perspective projection of an image of the texture's aspect ratio over
  the x field of view), and Li = pi E(uv) / (l_z^2 cos) with cos the angle at the light between its
  axis and the direction to p (Mitsuba's projector ``sample_direction``, irradiance E at distance 1
  on axis); 0 outside the image (uv outside [0, 1]^2) and behind the light (l_z <= 0);
* directional (irradiance E propagating along ``direction``, the local +z of ``to_world``):
  Li = E, wi = -direction, the shadow ray ends outside the scene.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .lights import luminance
from ..texture import BitmapTexture
from ..vecmath import dot, unit

__all__ = ["DeltaLights", "DeltaSample", "POINT", "SPOT", "DIRECTIONAL", "PROJECTOR"]

POINT, SPOT, DIRECTIONAL, PROJECTOR = 0, 1, 2, 3


@dataclass
class DeltaSample:
    """One delta light connected to each of N points: ``wi`` (N, 3) unit towards it, ``q`` (N, 3) the far
    end of the shadow segment, ``Li`` (N, 3) incident radiance-equivalent (see module docstring),
    ``pdf_select`` (N,) selection probability 1 / L."""

    wi: torch.Tensor
    q: torch.Tensor
    Li: torch.Tensor
    pdf_select: torch.Tensor


class DeltaLights:
    """L delta lights as struct-of-tensors (built by the loader on the host; :meth:`to` moves them).

    Args:
        kind: (L,) int64 POINT / SPOT / DIRECTIONAL / PROJECTOR.
        position: (L, 3) light position (directional: unused).
        axis: (L, 3) unit spot axis / direction of propagation of a directional light.
        value: (L, 3) intensity (point, spot), irradiance (directional) or irradiance scale (projector).
        cutoff, beam: (L,) spot cutoff angle and beam width in radians (others: pi).
        to_local: (L, 3, 3) inverse of each light's ``to_world`` linear part (used by textured spots).
        tex_id: (L,) int64 index into ``textures`` of each spot's or projector's image, -1 for none.
        textures: the spot / projector textures (:class:`~torch_restcv.texture.BitmapTexture`).
        frustum: (L, 2) projector scales (sx, sy) = 1 / (2 tan(half fov x, y)) (others: unused).
    """

    def __init__(self, kind, position, axis, value, cutoff, beam, to_local=None, tex_id=None, textures=(),
                 frustum=None):
        self.kind, self.position, self.axis, self.value = kind, position, axis, value
        self.cutoff, self.beam = cutoff, beam
        L = kind.shape[0]
        self.to_local = torch.eye(3, dtype=position.dtype, device=position.device).expand(L, 3, 3) \
            if to_local is None else to_local
        self.tex_id = torch.full((L,), -1, dtype=torch.int64, device=kind.device) if tex_id is None else tex_id
        self.textures = list(textures)
        self.frustum = torch.ones(L, 2, dtype=position.dtype, device=position.device) if frustum is None else frustum
        self.center = torch.zeros(3, device=position.device)
        self.radius = 1.0

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def to(self, device, vertices: torch.Tensor | None = None) -> "DeltaLights":
        """A copy on ``device``; ``vertices`` give the scene's bounding sphere (directional shadow rays)."""
        f = lambda x: x.to(device)  # noqa: E731
        out = DeltaLights(f(self.kind), f(self.position).float(), f(self.axis).float(), f(self.value).float(),
                          f(self.cutoff).float(), f(self.beam).float(), f(self.to_local).float(), f(self.tex_id),
                          [t.to(device, torch.float32) for t in self.textures], f(self.frustum).float())
        if vertices is not None and vertices.numel():
            v = vertices.reshape(-1, 3).to(device, torch.float32)
            lo, hi = v.amin(0), v.amax(0)
            out.center, out.radius = 0.5 * (lo + hi), max(float(0.5 * (hi - lo).norm()), 1e-4)
        return out

    def pick(self, u: torch.Tensor) -> torch.Tensor:
        """(N,) int64 index of the light that :meth:`sample` chooses for the uniforms ``u`` (N,)."""
        L = len(self)
        return (u * L).to(torch.int64).clamp_(0, L - 1)

    def sample(self, p: torch.Tensor, u: torch.Tensor) -> DeltaSample:
        """Pick a light uniformly by ``u`` (N,) and connect it to the points ``p`` (N, 3)."""
        return self.connect(p, self.pick(u))

    def connect(self, p: torch.Tensor, k: torch.Tensor) -> DeltaSample:
        """Connect light ``k`` (N,) int64 to the points ``p`` (N, 3) (``pdf_select``: the uniform 1 / L
        of :meth:`sample`; callers with another light choice use their own probability)."""
        L = len(self)
        kind = self.kind.index_select(0, k)
        pos, axis = self.position.index_select(0, k), self.axis.index_select(0, k)
        value = self.value.index_select(0, k)
        directional = (kind == DIRECTIONAL).unsqueeze(-1)
        to_light = pos - p
        dist2 = dot(to_light, to_light).clamp_min(1e-30)
        wi = torch.where(directional, -axis, unit(to_light))
        far = p - axis * (2.0 * (self.radius + (p - self.center).norm(dim=-1, keepdim=True)))
        q = torch.where(directional, far, pos)
        # Spot falloff from the angle between the axis and the direction from the light to p
        cos_t = dot(-wi, axis).clamp(-1.0, 1.0)
        theta = torch.acos(cos_t)
        cutoff, beam = self.cutoff.index_select(0, k), self.beam.index_select(0, k)
        ramp = (cutoff - theta) / (cutoff - beam).clamp_min(1e-12)
        s = torch.where(cos_t >= torch.cos(beam), torch.ones_like(cos_t), ramp)
        s = torch.where(cos_t > torch.cos(cutoff), s, torch.zeros_like(s))
        s = torch.where(kind == SPOT, s, torch.ones_like(s))
        Li = torch.where(directional, value, value * (s / dist2).unsqueeze(-1))
        if self.has_projectors:
            Li = torch.where((kind == PROJECTOR).unsqueeze(-1), value * self._projector_factor(k, p - pos, cos_t), Li)
        if self.textures:
            Li = Li * self._projected_texture(k, -wi, cutoff)
        return DeltaSample(wi=wi, q=q, Li=Li, pdf_select=torch.full_like(cos_t, 1.0 / L))

    @property
    def has_projectors(self) -> bool:
        """Whether any light is a projector (fixed at load time; a host flag, no sync per frame)."""
        flag = getattr(self, "_has_projectors", None)
        if flag is None:
            flag = self._has_projectors = bool((self.kind == PROJECTOR).any())
        return flag

    def _projector_uv(self, k: torch.Tensor, local: torch.Tensor):
        """(uv (N, 2), inside (N,)) of the local directions ``local`` (N, 3) for projectors ``k``."""
        z = local[:, 2:3]
        safe = torch.where(z > 0, z, torch.ones_like(z))
        uv = 0.5 - self.frustum.index_select(0, k) * local[:, :2] / safe
        inside = (z[:, 0] > 0) & (uv >= 0).all(-1) & (uv <= 1).all(-1)
        return uv, inside

    def _projector_factor(self, k: torch.Tensor, d: torch.Tensor, cos_t: torch.Tensor) -> torch.Tensor:
        """(N, 1) pi / (l_z^2 cos) of projectors ``k`` at the offsets ``d`` = p - x_l (N, 3), 0 outside
        the projected image (see the module docstring; the image itself is :meth:`_projected_texture`)."""
        local = (self.to_local.index_select(0, k) @ d.unsqueeze(-1)).squeeze(-1)
        _, inside = self._projector_uv(k, local)
        z2 = (local[:, 2] ** 2).clamp_min(1e-30)
        f = math.pi / (z2 * cos_t.clamp_min(1e-12))
        return torch.where(inside & (cos_t > 0), f, torch.zeros_like(f)).unsqueeze(-1)

    def _projected_texture(self, k: torch.Tensor, d: torch.Tensor, cutoff: torch.Tensor) -> torch.Tensor:
        """(N, 3) factor of the textured spots ``k`` (N,) in the world directions ``d`` (N, 3) from the
        light (1 for the other lights): the texture at uv = 1/2 + (l_x, l_y) / (2 l_z tan(cutoff)),
        l = to_local d (see the module docstring). Where l_z <= 0 the falloff is already 0; the uv
        there is kept finite. Every texture is looked up on all lanes and selected per lane (no host
        sync; a scene has few spot textures)."""
        local = (self.to_local.index_select(0, k) @ d.unsqueeze(-1)).squeeze(-1)
        z = local[:, 2:3] * torch.tan(cutoff).unsqueeze(-1)
        z = torch.where(z > 0, z, torch.ones_like(z))
        uv = 0.5 + 0.5 * local[:, :2] / z
        if self.has_projectors:
            uv = torch.where((self.kind.index_select(0, k) == PROJECTOR).unsqueeze(-1), self._projector_uv(k, local)[0], uv)
        tid = self.tex_id.index_select(0, k).unsqueeze(-1)
        out = torch.ones_like(d)
        for j, tex in enumerate(self.textures):
            out = torch.where(tid == j, tex.eval(uv).to(d.dtype), out)
        return out

    def power(self) -> torch.Tensor:
        """(L,) float64 luminance power of each light, for a power-proportional light choice.

        Point: 4 pi I; spot: I times the solid angle of a cone of half-angle (cutoff + beam) / 2
        (the linear falloff's midpoint), 2 pi (1 - cos); directional: E times the cross-section
        pi r^2 of the scene's bounding sphere (set by :meth:`to` with the vertices).
        """
        lum = luminance(self.value.double()).clamp_min(0.0)
        half = 0.5 * (self.cutoff.double() + self.beam.double())
        cone = 2.0 * math.pi * (1.0 - torch.cos(half))
        area = math.pi * self.radius ** 2
        solid = torch.where(self.kind == SPOT, cone, torch.full_like(cone, 4.0 * math.pi))
        # projector: pi E over the image's extent on the plane at distance 1 (4 tan_x tan_y = 1 / (sx sy))
        frust = self.frustum.double().to(lum.device)
        solid = torch.where(self.kind == PROJECTOR, math.pi / (frust[:, 0] * frust[:, 1]), solid)
        # A projected texture scales the spot by about its mean luminance (the selection weight only)
        means = torch.tensor([1.0] + [t.mean for t in self.textures], dtype=lum.dtype, device=lum.device)
        lum = lum * means.index_select(0, (self.tex_id + 1).to(lum.device))
        return lum * torch.where(self.kind == DIRECTIONAL, torch.full_like(cone, area), solid)

    @staticmethod
    def from_list(lights: list[dict]) -> "DeltaLights":
        """From the loader's dicts: ``{"kind", "position", "axis", "value", "cutoff", "beam"}`` (radians),
        optionally ``"to_local"`` (3 x 3), a projector's ``"frustum"`` (sx, sy) and a spot's or projector's
        ``"texture"`` (a validated
        :class:`~torch_restcv.materials.parse.TextureSpec`)."""
        t = lambda key, dt=torch.float64: torch.tensor([l[key] for l in lights], dtype=dt)  # noqa: E731
        eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        to_local = torch.tensor([l.get("to_local", eye) for l in lights], dtype=torch.float64)
        specs = [l["texture"] for l in lights if l.get("texture") is not None]
        ids, n = [], 0
        for l in lights:
            ids.append(n if l.get("texture") is not None else -1)
            n += l.get("texture") is not None
        textures = [BitmapTexture(sp.data, sp.filter_type, sp.wrap_mode, dtype=torch.float64, to_uv=sp.to_uv)
                    for sp in specs]
        frustum = torch.tensor([l.get("frustum", [1.0, 1.0]) for l in lights], dtype=torch.float64)
        return DeltaLights(t("kind", torch.int64), t("position"), t("axis"), t("value"), t("cutoff"), t("beam"),
                           to_local, torch.tensor(ids, dtype=torch.int64), textures, frustum)


def spot_angles(cutoff_deg: float, beam_deg: float | None) -> tuple[float, float]:
    """(cutoff, beam) in radians with Mitsuba's default beam width 3/4 of the cutoff angle."""
    cutoff = math.radians(cutoff_deg)
    beam = cutoff * 0.75 if beam_deg is None else math.radians(beam_deg)
    return cutoff, min(beam, cutoff)
