"""Shading of DI light samples at primary hits: the integrand, the target p̂ and the CV proxy.

A DI sample ``y`` is a point on an emissive triangle, ``{"tri": (N,) int64, "bary": (N, 2)}``
(barycentrics (b1, b2) as in :class:`~torch_restcv.accel.Hit`). It can be re-evaluated at any
pixel's primary hit, so the DI "shift" is the identity on the light point and the Jacobian is 1
(all densities are in the area measure of the emitters).

Where the scene has a samplable environment map (the :class:`LightTable` holds it), a sample can
also be a direction w to the environment, a point at infinity: ``tri`` = :data:`ENV_TRI` and the
payload's third field ``"dir": (N, 3)`` the unit world direction (``bary`` unused). Its measure is the
solid angle: the same formulas hold with ``G = 1`` and ``Le = Le_env(w)``, the shift between pixels
keeps w (Jacobian 1 in solid angle), and its visibility is a ray towards w with no end
(:func:`visibility`). Light points and directions are disjoint parts of one sample space, each with
its own measure, so RIS, the reuse passes and the CV treat them alike. Without an environment the
payload has no ``"dir"`` and none of this runs.

Where DI resamples the scene's delta lights (point / spot / directional; the table holds them), a
sample can also be "delta light k": ``tri`` = :data:`DELTA_TRI` and the payload field
``"light": (N,) int64`` = k. Its measure is the counting measure over the lights: at a surface x the
same formulas hold with ``G = 1`` and ``Le = Li_k(x)``, the light's own incident radiance-equivalent
(``I s(theta) / d^2`` for point and spot, ``E`` for directional, :meth:`DeltaLights.connect`); the
shift between pixels keeps k (Jacobian 1), its BSDF-sampling density is 0 (no BSDF sample reaches a
delta light), and its visibility is the segment to the light's position, or for a directional light a
ray towards it without end. Without such lights the payload has no ``"light"``.

At a surface x with BSDF f_s, for the light point y with normal n_y and radiance Le(y):

* ``G(x, y) = max(0, -n_y . w) / |y - x|^2`` with w = (y - x) / |y - x|;
* the unshadowed integrand ``c(y) = f_s(wo, w) |cos| Le(y) G`` (RGB, what ``pt`` at max_depth 2
  integrates; f_s includes the cosine at x, ``SurfaceBSDF.eval``);
* the target p̂ (scalar): ``luminance(c)``, or the paper's scalar proxy
  ``p̂ = lum(Le) G B̂`` with ``B̂ = mix Lambert + (1 - mix) GGX`` (albedo-normalised lobes,
  supplement eq. 10; docs/algorithm.md 5 "Scalar proxies"), see :func:`proxy_lobes`;
* the control-variate integrand ``g(y) = (|cos_x| / pi) Le(y) G`` (RGB): the albedo-normalised
  diffuse proxy lobe B̂_d with the *full-spectrum* light (supplement eq. 12). The auxiliary
  function of the CV is ``Ḋ = cv_scale * g * V`` with ``cv_scale = (ρ / ρ̂) mix``.

Visibility is never part of these functions; callers trace it and multiply.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, fields

import torch

from ...accel import Hit, offset_ray_origin
from ...materials import MaterialKind, SurfaceBSDF, registry
from ...materials.fresnel import fresnel_dielectric
from ...sampling import coordinate_system, to_local
from ...sampling.delta_lights import DIRECTIONAL
from ...sampling.lights import luminance
from ...shift import PrimaryHits
from ...vecmath import dot, flip_z, put_, take, unit
from ..vbuffer import primary_interaction

__all__ = ["DIShading", "LightEval", "LightTable", "ENV_TRI", "DELTA_TRI", "evaluate", "evaluate_visible", "proxy_lobes",
           "proxy_weights", "visibility", "evaluate_rows", "PROXY_TERMS"]

_INV_PI = 1.0 / math.pi
MIX_EPS = 1e-7        # release: diffuseSpecularMix guard (dw + sw <= 1e-7 -> mix 1)
FRESNEL_EPS = 1e-8    # release: specularWeight < 1e-8 -> no specular proxy lobe
ALPHA_MIN = 1e-4      # release: ROUGHNESS_THRESHOLD 0.01 on linear roughness -> alpha = 1e-4
K = MaterialKind
#: The proxy weight terms :func:`proxy_weights` computes (``BSDFSpec.proxy`` names them).
PROXY_TERMS = registry.PROXY_TERMS
#: ``y["tri"]`` of an environment sample (a direction ``y["dir"]``); -1 is "no sample".
ENV_TRI = -2
#: ``y["tri"]`` of a delta-light sample (the light ``y["light"]``).
DELTA_TRI = -3
#: tmax of an environment shadow ray (unbounded, as Embree's default).
_RAY_INF = 3.0e38


def _take(t, idx):
    """Rows ``idx`` of a per-lane field (tensor, :class:`SurfaceBSDF` or the :class:`PrimaryHits`)."""
    return t[idx] if isinstance(t, (SurfaceBSDF, PrimaryHits)) else take(t, idx)


#: The V-buffer fields (of :class:`PrimaryHits`) that :func:`evaluate` and :func:`visibility` read.
VBUFFER_FIELDS = ("valid", "p", "ng", "ns")
#: The :class:`DIShading` fields that :func:`evaluate` and :func:`visibility` read (the V-buffer's first).
SHADING_FIELDS = VBUFFER_FIELDS + ("smooth", "s", "t", "wo", "flip", "dw", "sw", "alpha", "bsdf")


@dataclass
class DIShading:
    """ReSTIR DI's shading of the V-buffer: the :class:`PrimaryHits` ``hits`` of one frame's pixel
    centres and what DI evaluates light samples with there (struct of tensors, N lanes).

    Lanes without a hit have ``valid`` False and placeholder values (material ``NONE``). The V-buffer's
    fields read through (``valid``, ``p``, ``ng``, ``ns``, ``prim``, ``bary``), so the reuse passes
    take a DIShading as their V-buffer; its ``depth`` is the ray distance ``hits.t`` (DI's rejection
    depth; ReSTIR PT's is ``hits.depth`` = |p - o|, see :class:`PrimaryHits`).

    Shapes:
        hits:   :class:`PrimaryHits` (N lanes).
        s, t:   (N, 3) shading frame with ``hits.ns``.
        wo:     (N, 3) direction to the camera *of that frame*, in the local shading frame.
        emission: (N, 3) radiance emitted towards the camera (0 unless an emitter faces it).
        bsdf:   :class:`SurfaceBSDF` of N lanes.
        rho:    (N, 3) directional albedo ``bsdf.albedo(wo)`` (ρ).
        flip:   (N,) bool, two-sided frame flip (``wo.z < 0`` on a two-sided BSDF).
        dw, sw: (N,) diffuse / specular weights of the proxy (luminances).
        alpha:  (N,) GGX alpha of the proxy specular lobe.
        smooth: (N,) bool, the BSDF has a non-delta lobe (p̂ may be > 0).
        cv_scale: (N, 3) ρ mix: coefficient of the CV proxy (0 where the CV is not used).
        material: (N,) int64 material id (-1 without a hit).  uv: (N, 2) texture coordinates.
    """

    hits: PrimaryHits
    s: torch.Tensor
    t: torch.Tensor
    wo: torch.Tensor
    emission: torch.Tensor
    bsdf: SurfaceBSDF
    rho: torch.Tensor
    flip: torch.Tensor
    dw: torch.Tensor
    sw: torch.Tensor
    alpha: torch.Tensor
    smooth: torch.Tensor
    cv_scale: torch.Tensor
    material: torch.Tensor
    uv: torch.Tensor

    # ---- the V-buffer's fields ---------------------------------------------------------------------
    valid = property(lambda self: self.hits.valid, doc="(N,) bool, the camera ray hit a surface.")
    p = property(lambda self: self.hits.p, doc="(N, 3) hit position.")
    ng = property(lambda self: self.hits.ng, doc="(N, 3) geometric (winding) normal.")
    ns = property(lambda self: self.hits.ns, doc="(N, 3) shading normal.")
    prim = property(lambda self: self.hits.prim, doc="(N,) int64 triangle of the hit.")
    bary = property(lambda self: self.hits.bary, doc="(N, 2) its barycentrics.")
    depth = property(lambda self: self.hits.t, doc="(N,) DI's rejection depth: the ray distance of the hit.")

    def __len__(self) -> int:
        return len(self.hits)

    def __getitem__(self, idx) -> "DIShading":
        """Sub-batch by index tensor (``index_select``), boolean mask or slice."""
        return DIShading(**{f.name: _take(getattr(self, f.name), idx) for f in fields(self)})

    def shading_rows(self, idx: torch.Tensor) -> "DIShading":
        """Rows ``idx`` (K,) holding only what :func:`evaluate` and :func:`visibility` read
        (:data:`SHADING_FIELDS`; the other fields, and those of ``hits``, are None): for the cross
        evaluations of reuse.

        The float32 and bool fields are gathered by one ``index_select`` of a (N, C) float32 copy
        packed once per surface (bools as 0 / 1) instead of one gather per field, the BSDF by one per dtype
        (:meth:`SurfaceBSDF.gather_rows`); the values are exactly those of ``self[idx]``.
        """
        packed = self.__dict__.get("_shading_packed")
        if packed is None:
            names = [n for n in SHADING_FIELDS if n != "bsdf" and getattr(self, n).dtype in (torch.float32, torch.bool)]
            cols = [getattr(self, n).reshape(len(self), -1).to(torch.float32) for n in names]
            packed = (names, [c.shape[1] for c in cols], torch.cat(cols, -1))
            self.__dict__["_shading_packed"] = packed
        names, widths, table = packed
        out = {name: None for name in SHADING_FIELDS}
        for name, part in zip(names, table.index_select(0, idx).split(widths, -1)):
            ref = getattr(self, name)
            part = part.reshape((idx.shape[0],) + ref.shape[1:])
            out[name] = part > 0.5 if ref.dtype == torch.bool else part
        out["bsdf"] = self.bsdf.gather_rows(idx)
        for name in SHADING_FIELDS:
            if out[name] is None:
                out[name] = _take(getattr(self, name), idx)
        return _shading_batch(out)

    def evaluation_rows(self, idx: torch.Tensor) -> "DIShading":
        """Rows ``idx`` (K,) of what :func:`evaluate` and :func:`visibility` read, one gather per field (the other
        fields None), as :meth:`shading_rows` gives them. For a compiled graph (:func:`evaluate_rows`), whose
        kernels read each gathered field where they use it; eager, :meth:`shading_rows`' packed gather is cheaper."""
        return _shading_batch({n: _take(getattr(self, n), idx) for n in SHADING_FIELDS})

    def to(self, device) -> "DIShading":
        return DIShading(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    @staticmethod
    def from_hits(ctx, hit: Hit, o: torch.Tensor, d: torch.Tensor, primary: tuple | None = None) -> "DIShading":
        """The V-buffer of all N camera rays (``o``, ``d`` (N, 3) origins and unit directions, ``hit`` their
        hits, :func:`~torch_restcv.integrators.vbuffer.primary_interaction`, or ``primary``: what it returned,
        already built this frame) and its shading."""
        hits, si, idx = primary_interaction(ctx, hit, o, d) if primary is None else primary
        n, dev = d.shape[0], d.device
        valid = hits.valid
        z3 = torch.zeros(n, 3, device=dev)
        emission = z3.clone()
        material = torch.full((n,), -1, dtype=torch.int64, device=dev)
        uv = torch.zeros(n, 2, device=dev)
        put_(material, idx, si.material), put_(uv, idx, si.uv)
        # Emission seen directly (emitters are one-sided: the winding side faces the camera).
        facing = (-dot(si.ng, take(d, idx)) > 0).unsqueeze(-1)
        put_(emission, idx, torch.where(facing, si.emission, torch.zeros_like(si.emission)))
        s, t = coordinate_system(hits.ns)
        wo = to_local(hits.wo, s, t, hits.ns)
        bsdf = ctx.materials.at(si, lanes=idx, n=n)
        rho = torch.where(valid[:, None], bsdf.albedo(wo).to(torch.float32), z3)
        flip = bsdf.twosided & (wo[:, 2] < 0)
        dw, sw, alpha = proxy_weights(bsdf, wo, rho)
        smooth = valid & ~bsdf.is_delta() & (bsdf.kind != int(K.NONE))
        mix = _mix(dw, sw)
        cv_scale = torch.where(smooth[:, None], rho * mix[:, None], z3)
        return DIShading(hits=hits, s=s, t=t, wo=wo, emission=emission, bsdf=bsdf, rho=rho, flip=flip, dw=dw, sw=sw,
                         alpha=alpha, smooth=smooth, cv_scale=cv_scale, material=material, uv=uv)


_HIT_NAMES = tuple(f.name for f in fields(PrimaryHits))
_SHADING_NAMES = tuple(f.name for f in fields(DIShading))


def _shading_batch(rows: dict) -> DIShading:
    """The DIShading of the :data:`SHADING_FIELDS` ``rows`` (name -> gathered rows), every other field None (constant
    field lists: dynamo cannot trace ``dataclasses.fields``)."""
    hits = PrimaryHits(**{n: rows.get(n) if n in VBUFFER_FIELDS else None for n in _HIT_NAMES})
    return DIShading(hits=hits, **{n: rows.get(n) for n in _SHADING_NAMES if n != "hits"})


@dataclass
class LightEval:
    """A light sample evaluated at N surfaces (everything unshadowed).

    Shapes:
        q, n_l: (N, 3) light point and its emitting-side normal.  Le: (N, 3) its radiance.
        dist: (N,) |q - p|.  G: (N,) geometry term |cos_l| / dist^2 (0 on the back of the emitter).
        c: (N, 3) integrand ``f_s Le G`` (area measure; solid angle for directions).  p_hat: (N,) target p̂.
        g: (N, 3) CV integrand ``B̂_d Le G`` (0 outside the support of p̂).  pdf_b: (N,) BSDF-sampling density of q (area measure).
        ok: (N,) bool, p̂ > 0 (the sample is in the target's support).
        w: (N, 3) unit world direction from the surface to the sample.
        env: (N,) bool, environment samples (q, n_l meaningless, dist inf, G 1, densities in solid
            angle); all False where the payload holds no directions.
        delta: (N,) bool, delta-light samples (q the light position or, directional, a point beyond
            the scene; n_l = -w; G 1; Le the incident Li; pdf_b 0); all False without a ``"light"`` field.
        far: (N,) bool, visibility is a ray towards ``w`` without end (environment and directional).
    """

    q: torch.Tensor
    n_l: torch.Tensor
    Le: torch.Tensor
    dist: torch.Tensor
    G: torch.Tensor
    c: torch.Tensor
    p_hat: torch.Tensor
    g: torch.Tensor
    pdf_b: torch.Tensor
    ok: torch.Tensor
    w: torch.Tensor
    env: torch.Tensor
    delta: torch.Tensor = None
    far: torch.Tensor = None

    def __post_init__(self):
        if self.delta is None:
            self.delta = torch.zeros_like(self.env)
        if self.far is None:
            self.far = self.env


class LightTable:
    """Per-triangle data a light point needs, one contiguous (T, 3) table per quantity.

    Shapes: ``v0`` corners, ``e1`` / ``e2`` edges v1 - v0 and v2 - v0, ``normal`` winding normals,
    ``emission`` radiance, each (T, 3); ``area`` (T,) triangle areas (for the Jacobian of a light point
    whose triangle was scaled). Separate tables, gathered with ``index_select``: the lookups and the
    arithmetic on them run on contiguous rows (several times cheaper on CPU than slices of one packed
    row table read through advanced indexing).

    ``environment``: the scene's :class:`~torch_restcv.sampling.environment.Environment` where DI
    samples may be environment directions (``tri`` = :data:`ENV_TRI`), else None.
    ``delta``: the scene's :class:`~torch_restcv.sampling.delta_lights.DeltaLights` where DI samples
    may be delta lights (``tri`` = :data:`DELTA_TRI`), else None.
    """

    def __init__(self, geometry, environment=None, delta=None):
        self.environment = environment
        self.delta = delta
        v = geometry.vertices
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        self.geometry = geometry
        self.v0, self.e1, self.e2 = v[:, 0].contiguous(), e1.contiguous(), e2.contiguous()
        self.normal, self.emission = geometry.face_normal.contiguous(), geometry.emission.contiguous()
        self.area = 0.5 * torch.linalg.norm(torch.cross(e1, e2, dim=-1), dim=-1)

    def point(self, y: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Position, emitting-side normal and radiance (each (N, 3)) of light samples ``y``.

        Rows with ``tri < 0`` (no sample) get zero radiance; callers mask them.
        """
        tri = y["tri"]
        row = tri.clamp_min(0)
        b1, b2 = y["bary"].unbind(-1)
        q = self.v0.index_select(0, row) + self.e1.index_select(0, row) * b1[:, None] \
            + self.e2.index_select(0, row) * b2[:, None]
        Le = self.emission.index_select(0, row)
        if self.geometry.emission_textures is not None:   # textured emitters: the texture at the light point
            Le = self.geometry.emission_textures.eval_bary(row, y["bary"], Le)
        Le = torch.where((tri >= 0)[:, None], Le, torch.zeros_like(Le))
        return q, self.normal.index_select(0, row), Le


def _mix(dw: torch.Tensor, sw: torch.Tensor) -> torch.Tensor:
    """Diffuse fraction of the proxy, ``dw / (dw + sw)``, 1 if ``dw + sw <= 1e-7`` (release guard)."""
    tot = dw + sw
    return torch.where(tot > MIX_EPS, dw / torch.where(tot > MIX_EPS, tot, torch.ones_like(tot)), torch.ones_like(tot))


def proxy_weights(bsdf: SurfaceBSDF, wo: torch.Tensor, rho: torch.Tensor):
    """Diffuse and specular weights ``(dw, sw)`` and alpha of the scalar proxy BSDF, each (N,).

    From our BSDF models (``PrepareSurfaceData.cs.slang`` uses Falcor's diffuse / specular albedos).
    Each kind declares its two weights (``BSDFSpec.proxy``) as one of the terms of
    :data:`PROXY_TERMS` or none (0): ``albedo`` = ``lum(ρ)`` (diffuse: dw; rough conductor: sw),
    ``coat`` = the coating's Fresnel reflectance ``lum(specular) F(cos_o)`` (roughplastic's sw; the smooth
    ``plastic``'s coat is a delta lobe handled outside the reservoirs) and ``albedo-coat`` = the rest of
    ``lum(ρ)`` (the plastics' dw); delta-only BSDFs get 0 and 0. ``alpha = max(roughness, 1e-4)``.
    """
    kind = bsdf.kind
    lum_rho = luminance(rho).clamp_min(0.0)
    cos_o = wo[:, 2].abs().clamp(0.0, 1.0)
    coat = fresnel_dielectric(cos_o, bsdf.ior)[0] * luminance(bsdf.specular).clamp_min(0.0)
    terms = {"albedo": lum_rho, "coat": coat, "albedo-coat": (lum_rho - coat).clamp_min(0.0)}
    weights = {}
    for role, groups in registry.tables().proxy.items():   # role: "diffuse" / "specular"
        w = torch.zeros_like(lum_rho)
        for term, codes in groups:   # the kinds' groups are disjoint: the order does not matter
            in_group = kind == codes[0]
            for c in codes[1:]:
                in_group = in_group | (kind == c)
            w = torch.where(in_group, terms[term], w)
        weights[role] = w
    dw, sw = weights["diffuse"], weights["specular"]
    alpha = bsdf.roughness().clamp_min(ALPHA_MIN)
    return dw, sw, alpha


def proxy_lobes(wo: torch.Tensor, wi: torch.Tensor, dw: torch.Tensor, sw: torch.Tensor, alpha: torch.Tensor):
    """The scalar proxy BSDF (times cos) and its diffuse lobe, for local directions (*, 3) with z up.

    ``B̂ = mix |cos_i| / pi + (1 - mix) D G F / (4 cos_o)`` where ``mix = dw / (dw + sw)``, D and G are
    isotropic GGX with ``alpha``, and F is Schlick's Fresnel with ``F0 = sw`` divided by ``sw`` (so
    both lobes are albedo-normalised; ``EvalContext.slang``). Returns ``(B̂ (*,), B̂_d (*,))`` with
    ``B̂_d = |cos_i| / pi`` (albedo 1). Both 0 unless ``wo.z > 0`` and ``wi.z > 0``.
    """
    cos_o, cos_i = wo[..., 2], wi[..., 2]
    front = (cos_o > 0) & (cos_i > 0)
    lam = torch.where(front, cos_i * _INV_PI, torch.zeros_like(cos_i))
    h = wo + wi
    h = unit(h)
    a2 = alpha * alpha
    cos_h = h[..., 2].clamp_min(0.0)
    den = cos_h * cos_h * (a2 - 1.0) + 1.0
    D = a2 / (math.pi * den * den).clamp_min(1e-30)

    def g1(c):
        c = c.clamp_min(0.0)
        return 2.0 * c / (c + torch.sqrt(a2 + (1.0 - a2) * c * c)).clamp_min(1e-30)

    oh = dot(wo, h)
    f0 = sw.clamp(0.0, 1.0)
    schlick = f0 + (1.0 - f0) * (1.0 - oh.clamp(0.0, 1.0)) ** 5
    f_norm = torch.where(sw > FRESNEL_EPS, schlick / sw.clamp_min(FRESNEL_EPS), torch.zeros_like(sw))
    spec = D * g1(cos_o) * g1(cos_i) * f_norm / (4.0 * cos_o.clamp_min(1e-12))
    spec = torch.where(front & (oh > 0) & torch.isfinite(spec), spec.clamp_min(0.0), torch.zeros_like(spec))
    mix = _mix(dw, sw)
    return mix * lam + (1.0 - mix) * spec, lam


def _repeat_bsdf(bsdf: SurfaceBSDF, k: int) -> SurfaceBSDF:
    """Every lane of ``bsdf`` repeated ``k`` times in a row (lane ``i * k + r``).

    The kinds present are those of ``bsdf`` (a host sync over its N lanes, not the N k copies).
    """
    if k == 1:
        return bsdf
    # (traced, the kinds are the scene's: the masked dispatch reads ``_scene_kinds``, not these)
    kinds = bsdf._kinds if torch.compiler.is_compiling() else bsdf.kinds_present()
    rows = torch.arange(len(bsdf), device=bsdf.kind.device).repeat_interleave(k)
    return dataclasses.replace(bsdf[rows], _kinds=kinds)


def evaluate(surf: DIShading, y: dict, lights: LightTable, target: str = "luminance", need_g: bool = True,
             per_surface: int = 1) -> LightEval:
    """Evaluate light samples ``y`` at surfaces ``surf`` (N lanes), unshadowed.

    Args:
        surf: N surfaces.
        y: ``{"tri": (N k,), "bary": (N k, 2)}``, ``k = per_surface`` samples per surface, pixel-major
            (row ``i * k + r`` pairs with lane i); ``tri < 0`` means no sample (everything 0).
        lights: the scene's :class:`LightTable`.
        target: ``"luminance"`` (p̂ = lum(c)) or ``"proxy"`` (the paper's scalar proxy).
        need_g: compute the CV integrand ``g`` (else it is left 0).
        per_surface: k. The surface data is broadcast over the k samples (k candidates of one pixel
            share its hit point, frame and BSDF; only the BSDF is copied, for its per-lane kernels).

    Returns:
        :class:`LightEval` of N k rows.
    """
    if target not in ("luminance", "proxy"):
        raise ValueError(f"di.target: expected 'luminance' or 'proxy', got {target!r}")
    n, k = len(surf), int(per_surface)

    def lanes(t):   # (N, ...) surface data -> (N, 1, ...), broadcast over the k samples
        return t.unsqueeze(1)

    tri = y["tri"].view(n, k)
    q, n_l, Le = (v.view(n, k, 3) for v in lights.point(y))
    dvec = q - lanes(surf.p)
    dist2 = dot(dvec, dvec)
    dist = torch.sqrt(dist2)
    w = dvec / dist.clamp_min(1e-20).unsqueeze(-1)
    cos_l = -dot(n_l, w)
    live = lanes(surf.valid & surf.smooth) & (tri >= 0) & (cos_l > 0) & (dist2 > 0)
    G = torch.where(live, cos_l / dist2.clamp_min(1e-30), torch.zeros_like(dist2))
    env = None
    if lights.environment is not None and "dir" in y:
        # Environment directions: solid-angle measure, G = 1, the radiance arriving along w.
        env = tri == ENV_TRI
        e3 = env.unsqueeze(-1)
        w = torch.where(e3, y["dir"].view(n, k, 3), w)
        Le = torch.where(e3, lights.environment.eval(y["dir"]).view(n, k, 3), Le)
        dist = torch.where(env, torch.full_like(dist, math.inf), dist)
        env_live = lanes(surf.valid & surf.smooth) & env
        live = live | env_live
        G = torch.where(env_live, torch.ones_like(G), G)
    delta = None
    if lights.delta is not None and "light" in y:
        # Delta lights: counting measure, G = 1, Le = Li_k at this surface point (falloff and 1/d^2 in it).
        delta = tri == DELTA_TRI
        ds = lights.delta.connect(lanes(surf.p).expand(n, k, 3).reshape(n * k, 3), y["light"].clamp_min(0))
        d3 = delta.unsqueeze(-1)
        wi_d, q_d, Li = ds.wi.view(n, k, 3), ds.q.view(n, k, 3), ds.Li.view(n, k, 3)
        w = torch.where(d3, wi_d, w)
        q = torch.where(d3, q_d, q)
        n_l = torch.where(d3, -wi_d, n_l)
        Le = torch.where(d3, Li, Le)
        directional = delta & (lights.delta.kind.index_select(0, y["light"].clamp_min(0)).view(n, k) == DIRECTIONAL)
        dist = torch.where(directional, torch.full_like(dist, math.inf),
                           torch.where(delta, torch.linalg.norm(q_d - lanes(surf.p), dim=-1), dist))
        delta_live = lanes(surf.valid & surf.smooth) & delta
        live = live | delta_live
        G = torch.where(delta_live, torch.ones_like(G), G)
    wi = to_local(w, lanes(surf.s), lanes(surf.t), lanes(surf.ns))
    wo = lanes(surf.wo).expand(n, k, 3)
    f, pdf = _repeat_bsdf(surf.bsdf, k).eval_pdf(wo.reshape(n * k, 3), wi.reshape(n * k, 3))
    f, pdf = f.view(n, k, 3), pdf.view(n, k)
    c = f.to(torch.float32) * Le * G[..., None]
    p_hat = luminance(c).clamp_min(0.0)
    if target == "proxy" or need_g:
        # Two-sided BSDFs flip the frame so that wo.z > 0 (as the materials do).
        flip = lanes(surf.flip)
        wo_p, wi_p = flip_z(wo, flip), flip_z(wi, flip)
    if target == "proxy":
        B, _ = proxy_lobes(wo_p, wi_p, lanes(surf.dw), lanes(surf.sw), lanes(surf.alpha))
        p_prox = luminance(Le).clamp_min(0.0) * G * B
        # Support guard: wherever the true integrand is non-zero the target must be too.
        p_hat = torch.where(p_prox > 0, p_prox, p_hat)
    p_hat = torch.where(live & torch.isfinite(p_hat), p_hat, torch.zeros_like(p_hat))
    pdf_b = torch.where(live, pdf * G, torch.zeros_like(G))
    if delta is not None:   # a BSDF sample never reaches a delta light
        pdf_b = torch.where(delta, torch.zeros_like(pdf_b), pdf_b)
    ok = p_hat > 0
    if need_g:
        lam = torch.where((wo_p[..., 2] > 0) & (wi_p[..., 2] > 0), wi_p[..., 2] * _INV_PI, torch.zeros_like(G))
        g = (lam * G)[..., None] * Le
        # g is restricted to the target's support, so that every estimate of its integral (initial,
        # temporal, spatial, and the residual) covers the same domain.
        g = torch.where(ok[..., None], g, torch.zeros_like(g))
    else:
        g = torch.zeros_like(c)
    m = n * k
    env = torch.zeros_like(ok.view(m)) if env is None else env.view(m)
    far = env
    if delta is not None:
        delta = delta.view(m)
        far = env | directional.view(m)
    return LightEval(q=q.view(m, 3), n_l=n_l.view(m, 3), Le=Le.view(m, 3), dist=dist.view(m), G=G.view(m),
                     c=c.view(m, 3), p_hat=p_hat.view(m), g=g.view(m, 3), pdf_b=pdf_b.view(m), ok=ok.view(m),
                     w=w.view(m, 3), env=env, delta=delta, far=far)


def visibility(intersector, surf: DIShading, ev: LightEval, need: torch.Tensor, timings: dict | None = None,
               directions: bool = False) -> torch.Tensor:
    """(N,) bool: the segment surface -> light point is free, traced only where ``need`` (else False).

    ``directions``: the samples may be environment directions or directional lights (``ev.far``, a
    payload with ``dir`` or ``light``). Such a sample is visible when the ray from the surface towards
    its direction ``ev.w`` leaves the scene (no tmax): one more ray batch over the same rows. Point and
    spot lights take the segment batch, to the light's position ``ev.q``.

    ``intersector``: an :class:`~torch_restcv.accel.EmbreeIntersector` (eager: the rows ``need`` are
    compacted first, one host sync; ``timings``: a stage-timing dict whose ``di.shadow`` gets the seconds), or
    its ``id`` (an int: the fixed-shape form of a compiled stage, every row in the batch and the others
    masked; Embree skips a masked ray before traversal, and the answers are those of the compacted batch).
    Both trace through the ``torch_restcv`` ray-query ops of accel/ops.py.
    """
    if isinstance(intersector, int):
        return _trace_visibility(intersector, surf.p, surf.ng, ev.q, ev.n_l, ev.w, ev.far if directions else None, need)
    t0 = time.perf_counter()
    out = torch.zeros_like(need)
    idx = torch.nonzero(need).flatten()
    if idx.numel():
        far = take(ev.far, idx) if directions else None
        put_(out, idx, _trace_visibility(intersector, take(surf.p, idx), take(surf.ng, idx), take(ev.q, idx),
                                         take(ev.n_l, idx), take(ev.w, idx), far))
    if timings is not None:
        timings["di.shadow"] = timings.get("di.shadow", 0.0) + (time.perf_counter() - t0)
    return out


def _trace_visibility(scene, p, ng, q, n_l, w, far=None, need=None) -> torch.Tensor:
    """The shadow rays of :func:`visibility` for the rows given (all of them where ``need`` is None): the
    segments p -> q, and with ``far`` (rows whose sample is a direction) the rays towards ``w`` without
    end in a second batch; each batch masks the rows that are not its own (``tmax = -1``)."""
    from ...accel.ops import occluded, visible

    if far is None:
        return visible(scene, p, ng, q, n_l, mask=need)
    seg = ~far if need is None else need & ~far
    far = far if need is None else need & far
    vis = visible(scene, p, ng, q, n_l, mask=seg)
    tmax = torch.where(far, torch.full_like(w[:, 0], _RAY_INF), torch.full_like(w[:, 0], -1.0))
    free = ~occluded(scene, offset_ray_origin(p, ng, w), w, tmax) & far
    return vis | free


def evaluate_visible(ctx, surf: DIShading, y: dict, lights: LightTable, target: str, need_g: bool,
                     need: torch.Tensor, directions: bool = False, timings: dict | None = None,
                     scene_id: int | None = None):
    """:func:`evaluate` of samples ``y`` at ``surf`` (N rows) and their :func:`visibility` where ``need`` and
    p̂ > 0: ``(ev, p̂ V (N,))``. Eager (``scene_id`` None) the rows to trace are compacted (their seconds go to
    ``timings``); inside a compiled graph (:func:`evaluate_rows`, the ``di_evaluate_rows`` stage) every row is in
    the ray batch and the others are masked, through the ``torch_restcv::occluded`` query."""
    ev = evaluate(surf, y, lights, target, need_g=need_g)
    vis = visibility(ctx.intersector if scene_id is None else scene_id, surf, ev, need & ev.ok, timings,
                     directions=directions)
    return ev, torch.where(vis, ev.p_hat, torch.zeros_like(ev.p_hat))


def evaluate_rows(ctx, dst: torch.Tensor, surfaces: DIShading, y: dict, src: torch.Tensor, lights: LightTable,
                  target: str, need_g: bool, directions: bool = False, visible: bool = True,
                  scene_id: int | None = None):
    """The light samples of the rows ``src`` (m,) of the payload table ``y`` evaluated at the rows ``dst`` (m,) of
    ``surfaces``, with their visibility (``visible``, :func:`evaluate_visible`) or without: ``(g (m, 3), p̂ V
    (m,))`` (p̂ alone without ``visible``). The reuse passes' cross evaluations as the ``di_evaluate_rows`` stage
    of ``ctx.stages`` (integrators/compiled.py), compiled only: one fixed-shape graph whose kernels read the
    gathered rows where they use them (eager, ``ReSTIRDI._cross_at`` gathers them packed, which is cheaper)."""
    surf = surfaces.evaluation_rows(dst)
    ys = {k: take(v, src) for k, v in y.items()}
    if not visible:
        ev = evaluate(surf, ys, lights, target, need_g=need_g)
        return ev.g, ev.p_hat
    need = torch.ones_like(dst, dtype=torch.bool)
    ev, pv = evaluate_visible(ctx, surf, ys, lights, target, need_g, need, directions, scene_id=scene_id)
    return ev.g, pv
