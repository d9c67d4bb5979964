"""Differentiable shading of a fixed set of paths, and the spatial CV merge as a pure function.

The renderer itself is not differentiable: sampling decisions (directions, light picks, Russian
roulette, resampling) are discrete, and Embree answers ray queries on the host. What *is* smooth,
once the paths are fixed, is their shading. This module separates the two, like Mitsuba's
detached sampling:

1. :func:`trace_paths` traces the paths of a ``pt`` frame with the normal machinery (the
   Renderer's scene context, the same counter-based random numbers, the same decisions as
   :class:`~torch_restcv.integrators.PathTracer`), all detached, and records every contribution
   event: an emitter hit or an NEE connection (or an environment miss). Each event keeps its
   pixel, the material ids of the diffuse vertices before it (and at it, for NEE), the emitter it
   reached, and a detached factor with everything else (cosines, pdfs, MIS weights, RR, the weights
   of non-differentiable BSDFs).
2. :meth:`PathRecord.image` evaluates the frame as a differentiable function of a reflectance
   tensor (M, 3) and an emission tensor (G, 3):

       I(p) = 1/spp * sum_{e in p} factor_e * prod_{v in chain_e} rho[m_v] * Le[emitter_e]

   At the traced parameters this *is* the renderer's ``pt`` image for the same seed and frame
   (tested to float tolerance), so gradients are those of the real estimator with its paths held.
3. :func:`spatial_cv_merge` is the spatial control-variate merge of docs/algorithm.md 2.3 (the renderer's
   :class:`~torch_restcv.integrators.passes.CVMerge`, on dense (P, N) pair inputs) as a pure function of
   the centre weight ``k`` and the albedo-ratio clamp.

Differentiable: reflectances of untextured ``diffuse`` materials (also inside a one-BSDF
``twosided``); emitted radiance of area emitters, one parameter row per emitting shape with one
radiance; the CV merge in ``k``, the clamp and all its inputs. Not differentiable (held at their
traced values, inside ``factor``): other BSDFs' parameters (conductors, plastics, dielectrics),
textured reflectances, the environment, geometry and the camera (no edge / visibility
derivatives), and everything that only steers sampling: light-selection and MIS pdfs (they depend
on emission through the power-proportional light sampler) and the RR survival probabilities.
Materials at exactly zero reflectance get no gradient (the tracer culls paths through them).
Gradients are therefore those of the detached estimator: exact for this set of paths, and equal to
finite differences of the real renderer wherever a parameter change leaves the decisions alone
(diffuse reflectances without Russian roulette, a uniform scale of one emitter's radiance).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .cv import albedo_ratio
from .errors import ConfigError
from .tracing.bounce import Lanes, Recorder, env_select_prob, environment_hit
from .numerics import GuardStats
from .sampling import Sampler
from .vecmath import max_component

__all__ = ["PathRecord", "trace_paths", "scene_parameters", "with_parameters", "spatial_cv_merge"]


@dataclass
class PathRecord:
    """Contribution events of one traced frame. E events, chains of up to D diffuse vertices.

    Shapes:
        pixel: (E,) int64 linear pixel index.
        factor: (E, 3) detached float32: everything but reflectances and emission.
        chain: (E, D) int64 material ids of the differentiable diffuse vertices (-1: none).
        emitter: (E,) int64 row of the emission parameters (-1: environment, already in factor).
        reflectance: (M, 3) traced reflectances (0 for materials that are not differentiable).
        emission: (G, 3) traced radiance per emitter group.
        differentiable: (M,) bool, the material's reflectance is a parameter.
        emitter_of_triangle: (T,) int64 group of each triangle (-1: not emissive).
    """

    pixel: torch.Tensor
    factor: torch.Tensor
    chain: torch.Tensor
    emitter: torch.Tensor
    reflectance: torch.Tensor
    emission: torch.Tensor
    differentiable: torch.Tensor
    emitter_of_triangle: torch.Tensor
    width: int
    height: int
    spp: int

    def image(self, reflectance: torch.Tensor | None = None, emission: torch.Tensor | None = None) -> torch.Tensor:
        """The frame (H, W, 3) as a differentiable function of ``reflectance`` (M, 3) and ``emission`` (G, 3).

        Defaults are the traced values. The result takes the parameters' dtype and device; no
        in-place op touches a tensor autograd needs.
        """
        rho = self.reflectance if reflectance is None else reflectance
        le = self.emission if emission is None else emission
        M, G = self.reflectance.shape[0], self.emission.shape[0]
        if rho.shape != (M, 3) or le.shape != (G, 3):
            raise ValueError(f"PathRecord.image: expected reflectance ({M}, 3) and emission ({G}, 3), "
                             f"got {tuple(rho.shape)} and {tuple(le.shape)}")
        dtype = torch.promote_types(rho.dtype, le.dtype)
        rho, le = rho.to(dtype), le.to(dtype)
        # Product of the chain's reflectances: a row of ones stands for "no differentiable vertex".
        rho_ext = torch.cat([rho, torch.ones_like(rho[:1])], 0)
        chain = torch.where(self.chain < 0, torch.full_like(self.chain, M), self.chain)
        path_rho = rho_ext[chain].prod(dim=1) if chain.shape[1] else torch.ones(chain.shape[0], 3, dtype=dtype, device=rho.device)
        le_ext = torch.cat([le, torch.ones_like(le[:1])], 0)
        e = le_ext[torch.where(self.emitter < 0, torch.full_like(self.emitter, G), self.emitter)]
        contrib = self.factor.to(dtype) * path_rho * e
        img = torch.zeros(self.width * self.height, 3, dtype=dtype, device=rho.device).index_add(0, self.pixel, contrib)
        return (img / self.spp).view(self.height, self.width, 3)


def _diffuse_leaf(m: dict) -> dict | None:
    """The diffuse BSDF dict of a material whose reflectance can be a parameter, else None."""
    if m.get("type") == "twosided":
        inner = [v for k, v in m.items() if isinstance(v, dict) and k != "type"]
        if len(inner) != 1:
            return None
        m = inner[0]
    if m.get("type") != "diffuse":
        return None
    refl = m.get("reflectance")
    if isinstance(refl, dict) and refl.get("type") not in (None, "rgb", "spectrum"):
        return None  # bitmap textures stay fixed
    return m


def _rgb(value) -> list[float]:
    if value is None:
        return [0.5, 0.5, 0.5]   # Mitsuba's default reflectance
    if isinstance(value, dict):
        value = value.get("value", 0.5)
    if isinstance(value, (int, float)):
        return [float(value)] * 3
    v = [float(x) for x in value]
    return v * 3 if len(v) == 1 else v


def scene_parameters(scene, device="cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(reflectance (M, 3), differentiable (M,) bool, emission (G, 3), emitter_of_triangle (T,)) of ``scene``.

    Emitter groups are the distinct (shape, radiance) pairs of the emissive triangles.
    """
    rho, diff = [], []
    for m in scene.materials:
        leaf = _diffuse_leaf(m)
        diff.append(leaf is not None)
        rho.append(_rgb(leaf.get("reflectance")) if leaf is not None else [0.0, 0.0, 0.0])
    em = scene.emission.to(device, torch.float32)
    emissive = max_component(em) > 0
    tri_group = torch.full((em.shape[0],), -1, dtype=torch.int64, device=device)
    if bool(emissive.any()):
        keys = torch.cat([scene.shape_id.to(device, torch.float32)[emissive].unsqueeze(-1), em[emissive]], 1)
        uniq, inv = torch.unique(keys, dim=0, return_inverse=True)
        tri_group[emissive] = inv
        emission = uniq[:, 1:].contiguous()
    else:
        emission = torch.zeros(0, 3, device=device)
    return (torch.tensor(rho, dtype=torch.float32, device=device), torch.tensor(diff, dtype=torch.bool, device=device),
            emission, tri_group)


def with_parameters(scene, record: PathRecord, reflectance: torch.Tensor | None = None, emission: torch.Tensor | None = None):
    """A copy of ``scene`` with new diffuse reflectances (M, 3) and emitter radiances (G, 3) (e.g. after optimisation)."""
    import copy
    import dataclasses

    mats = copy.deepcopy(scene.materials)
    if reflectance is not None:
        for i, m in enumerate(mats):
            leaf = _diffuse_leaf(m)
            if leaf is not None and bool(record.differentiable[i]):
                leaf["reflectance"] = {"type": "rgb", "value": [float(x) for x in reflectance[i].detach().cpu()]}
    em = scene.emission
    if emission is not None:
        g = record.emitter_of_triangle.to(scene.emission.device)
        em = scene.emission.clone()
        sel = g >= 0
        em[sel] = emission.detach().to(em.device, em.dtype)[g[sel]]
    return dataclasses.replace(scene, materials=mats, emission=em)


def trace_paths(scene, cfg=None, frame: int = 0) -> PathRecord:
    """Trace frame ``frame`` of ``method: pt`` for ``scene`` / ``cfg`` and record its contribution events.

    Mirrors the Renderer's pt frame (pixel-centre V-buffer or jittered primaries, chunks of
    samples) and :meth:`PathTracer.trace` decision for decision, with the same random numbers,
    so :meth:`PathRecord.image` at the traced parameters equals ``Renderer(scene, cfg).render_frame(frame).color``.
    """
    from .render import Renderer
    from .scene.camera import film_position, generate_rays

    if getattr(scene, "emission_texture", None) is not None:
        raise ConfigError("trace_paths: textured area emitters are not differentiable parameters "
                          "(emission is one radiance row per emitter group here)")
    r = Renderer(scene, cfg)
    if r.cfg.method != "pt":
        raise ValueError(f"trace_paths: records the pt estimator, got method {r.cfg.method!r}")
    if r.replicas != 1:
        raise ConfigError(f"trace_paths: replicas must be 1, got {r.replicas}")
    ctx, dev, W, H, spp = r.ctx, r.device, r.width, r.height, r.cfg.spp
    rho0, diff, emission0, tri_group = scene_parameters(scene, dev)
    sampler = Sampler(r.cfg.seed, frame)
    npix = W * H
    pixel = torch.arange(npix, device=dev, dtype=torch.int64)
    centre = film_position(pixel, W, H, 0.5)
    o_c, d_c = generate_rays(r.camera, centre, W, H)
    hit_c = ctx.intersector.intersect(o_c, d_c)
    events: list[tuple] = []
    for o, d, hit, pix, smp in r.sample_chunks(sampler, o_c, d_c, hit_c, spp):
        events += _trace(r.integrator.tracer, o, d, hit, pix, smp, sampler, diff, tri_group)
    D = max([c.shape[1] for _, _, c, _ in events] + [0])
    pad = lambda c: torch.cat([c, torch.full((c.shape[0], D - c.shape[1]), -1, dtype=torch.int64, device=dev)], 1)  # noqa: E731
    cat = lambda i: torch.cat([e[i] for e in events]) if events else None  # noqa: E731
    if events:
        pix_e, factor, emitter = cat(0) % npix, cat(1), cat(3)
        chain = torch.cat([pad(e[2]) for e in events])
    else:
        pix_e, factor = torch.zeros(0, dtype=torch.int64, device=dev), torch.zeros(0, 3, device=dev)
        chain, emitter = torch.zeros(0, 0, dtype=torch.int64, device=dev), torch.zeros(0, dtype=torch.int64, device=dev)
    return PathRecord(pixel=pix_e, factor=factor, chain=chain, emitter=emitter, reflectance=rho0, emission=emission0,
                      differentiable=diff, emitter_of_triangle=tri_group, width=W, height=H, spp=spp)


class _Events(Recorder):
    """BounceEngine recorder of :func:`trace_paths`: one (row, factor, chain, emitter) tuple per
    contribution event instead of a sum.

    ``beta`` is the engine's throughput (it drives every decision: RR, termination); the recorder's
    ``bconst`` lane field is its detached part (beta divided by the reflectances of the chain's
    diffuse vertices) and ``chain`` (N, D) the diffuse material ids so far.
    """

    def __init__(self, ctx, diff: torch.Tensor, tri_group: torch.Tensor):
        self.ctx, self.diff, self.tri_group = ctx, diff, tri_group
        self.out: list[tuple] = []
        self._m = None

    def _vertex(self, si, m: int):
        """(is_diff (N,), vertex_id (N, 1)) of x_m: its material id where its reflectance is a parameter, else -1."""
        if self._m != m:
            self._is_diff = self.diff[si.material]
            self._vid = torch.where(self._is_diff, si.material, torch.full_like(si.material, -1)).unsqueeze(-1)
            self._m = m
        return self._is_diff, self._vid

    def miss(self, lanes, miss, m):
        sel = torch.nonzero(miss).flatten()
        if sel.numel():   # environment, MIS weight (detached) as pt's
            Le, w = environment_hit(self.ctx, lanes.d[sel], lanes.prev_pdf[sel], lanes.prev_delta[sel],
                                    env_select_prob(self.ctx, True))
            self.out.append((lanes.lane[sel], lanes.bconst[sel] * Le * w.unsqueeze(-1), lanes.chain[sel],
                             torch.full_like(lanes.lane[sel], -1)))

    def emission(self, lanes, si, m, ev):
        # Emitter hit, MIS weight detached; the finite test mirrors pt's emission guard.
        contrib = lanes.beta * ev.Le * ev.w.unsqueeze(-1)
        sel = torch.nonzero(ev.emits & torch.isfinite(contrib).all(-1)).flatten()
        if sel.numel():
            self.out.append((lanes.lane[sel], lanes.bconst[sel] * ev.w[sel].unsqueeze(-1), lanes.chain[sel],
                             self.tri_group[si.prim[sel]]))

    def nee(self, lanes, v, m, es, visible, mis: bool = True):
        is_diff, vid = self._vertex(v.si, m)
        val = es.value() if mis else es.f * es.ls.radiance / es.pdf_l.unsqueeze(-1)
        idx = torch.nonzero(visible & torch.isfinite(val).all(-1)).flatten()   # pt's NEE guard
        if idx.numel():
            # Diffuse: f = rho cos / pi = rho * pdf_b, so the detached part is pdf_b.
            fc = torch.where(is_diff[idx].unsqueeze(-1), es.pdf_b[idx].unsqueeze(-1).expand(-1, 3), es.f[idx])
            inv = 1.0 / ((es.pdf_l[idx] + es.pdf_b[idx]) if mis else es.pdf_l[idx]).clamp_min(1e-30)
            tri = es.ls.tri[idx]
            fac = lanes.bconst[idx] * fc * inv.unsqueeze(-1)
            # environment / delta lights (tri -1): their radiance is in the factor (group -1)
            fac = torch.where((tri < 0).unsqueeze(-1), fac * es.ls.radiance[idx], fac)
            self.out.append((lanes.lane[idx], fac, torch.cat([lanes.chain[idx], vid[idx]], 1),
                             torch.where(tri >= 0, self.tri_group[tri.clamp_min(0)], -1)))

    def delta_nee(self, lanes, v, m, es, visible):
        self.nee(lanes, v, m, es, visible, mis=False)

    def scatter(self, lanes, v, m, bs, d_new, rr_q):
        # Diffuse BSDF-sampling weight = rho (a chain entry); the others are detached.
        is_diff, vid = self._vertex(v.si, m)
        bconst = torch.where(is_diff.unsqueeze(-1), lanes.bconst, lanes.bconst * bs.weight)
        lanes.bconst = bconst if rr_q is None else bconst / rr_q.unsqueeze(-1)
        lanes.chain = torch.cat([lanes.chain, vid], 1)


def _trace(tracer, o, d, hit, pixel, sample, sampler, diff, tri_group) -> list[tuple]:
    """:meth:`PathTracer.trace` (its engine, same decisions), recording the contribution events."""
    n = o.shape[0]
    if n == 0 or tracer.max_depth == 0:
        return []
    dev = o.device
    lanes = Lanes(key=sampler.key(pixel, sample).expand(n), d=d.to(torch.float32), prev_p=o.to(torch.float32),
                  bconst=torch.ones(n, 3, device=dev), chain=torch.zeros(n, 0, dtype=torch.int64, device=dev))
    rec = _Events(tracer.ctx, diff, tri_group)
    tracer.engine.run(lanes, hit, rec, GuardStats(count=False))
    return rec.out


def spatial_cv_merge(F_i: torch.Tensor, F_j: torch.Tensor, S_i: torch.Tensor, S_j: torch.Tensor,
                     rho_i: torch.Tensor, rho_j: torch.Tensor, valid: torch.Tensor,
                     k: torch.Tensor | float, clamp: torch.Tensor | float = 2.0) -> torch.Tensor:
    """Spatial CV merge (docs/algorithm.md 2.3) as a pure, differentiable function.

        r_ij = min(rho_i / rho_j, clamp)   (non-finite -> 1; cv.albedo_ratio)
        D_ij = S_i^(j) - r_ij S_j^(i)
        F_i  <- (k F_i + sum_{j valid} [r_ij F_j + D_ij]) / (N_v + k)

    Args:
        F_i: (P, 3) the pixels' F.  F_j: (P, N, 3) the neighbours' F (before the round).
        S_i, S_j: (P, N, 3) the two-sample estimates Ŝ_i^(j) and Ŝ_j^(i) of each pair.
        rho_i: (P, 3) primary-hit albedo.  rho_j: (P, N, 3) the neighbours' albedo.
        valid: (P, N) bool, neighbour j was reused.  k: centre weight.  clamp: albedo-ratio cap.

    Returns:
        (P, 3) merged F. Differentiable in every float input, ``k`` and ``clamp`` included (a zero
        neighbour albedo gives r = 1 without a NaN gradient). A pair with a non-finite term is
        dropped, as in the renderer (:class:`~torch_restcv.integrators.passes.CVMerge`).
    """
    if F_j.dim() != 3 or F_j.shape[-1] != 3 or F_i.shape != (F_j.shape[0], 3) or valid.shape != F_j.shape[:2]:
        raise ValueError(f"spatial_cv_merge: expected F_i (P, 3), F_j (P, N, 3), valid (P, N); got "
                         f"{tuple(F_i.shape)}, {tuple(F_j.shape)}, {tuple(valid.shape)}")
    from .integrators.passes import CVMerge

    k = torch.as_tensor(k, dtype=F_i.dtype, device=F_i.device)
    clamp = torch.as_tensor(clamp, dtype=F_i.dtype, device=F_i.device)
    zero = rho_j == 0
    r = albedo_ratio(rho_i.unsqueeze(1).expand_as(rho_j), torch.where(zero, torch.ones_like(rho_j), rho_j), clamp)
    r = torch.where(zero, torch.ones_like(r), r)
    # The renderer's merge (integrators.passes.CVMerge), one neighbour column at a time.
    merge = CVMerge(F_i.shape[0], F_i.device, dtype=F_i.dtype)
    for n in range(valid.shape[1]):
        idx = torch.nonzero(valid[:, n]).flatten()
        r_n = r[idx, n]
        merge.add(idx, None, F_j[idx, n], S_i[idx, n] - r_n * S_j[idx, n], r=r_n)
    return merge.finish(F_i, k)
