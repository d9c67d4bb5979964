"""Per-lane BSDF parameters and the batched BSDF interface (:class:`SurfaceBSDF`).

Everything is in the local shading frame (z = shading normal). ``wo`` points to the viewer /
previous vertex (Mitsuba's ``si.wi``), ``wi`` to the light / next vertex (Mitsuba's ``wo``);
both are unit vectors pointing away from the surface. Methods dispatch on ``kind``: lanes are
grouped by index masks and only the kinds present in the batch are evaluated (eager: ``unique`` of
the kinds, one ``nonzero`` sub-batch per kind). While ``torch.compile`` traces (or in
:func:`masked_dispatch` mode), a batch of a multi-kind material table is dispatched *masked* instead:
every kind of the table (``_scene_kinds``, a Python constant of the graph) is evaluated on all lanes,
the foreign lanes given benign parameters (:meth:`SurfaceBSDF._benign`), and each lane picks its own
kind's result with ``torch.where``: fixed shapes, no host sync (docs/performance.md, "Masked BSDF
dispatch").
"""
from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field, fields
from typing import Optional

import torch

from . import composite, registry
from . import perturb as _perturb
from ..numerics import nan_to_zero
from ..vecmath import flip_z, take
from .record import BSDFSample

__all__ = ["SurfaceBSDF", "masked_dispatch", "masked_mode"]

_MASKED = False   # explicit masked mode (masked_dispatch); tracing always uses it


@contextlib.contextmanager
def masked_dispatch(on: bool = True):
    """Within the block, eager BSDF batches of a multi-kind table dispatch masked, as they do while
    ``torch.compile`` traces (tests: the masked dispatch without the compile)."""
    global _MASKED
    old, _MASKED = _MASKED, bool(on)
    try:
        yield
    finally:
        _MASKED = old


def masked_mode() -> bool:
    """True where BSDF code must be trace-safe: while dynamo traces, or in :func:`masked_dispatch` mode
    (then the kinds dispatch masked and the kernels take their data-independent branches)."""
    return _MASKED or torch.compiler.is_compiling()


#: Benign per-lane parameters that the masked dispatch gives a kind's kernel on the lanes of other
#: kinds (valid for every kind: a rough, non-absorbing, IOR 1.5 material), so that no kernel sees
#: another kind's defaults (a conductor's eta = k = 0) and produces NaN / inf that a backward pass
#: through ``where`` would turn into NaN gradients.
_BENIGN = {"alpha_u": 0.5, "alpha_v": 0.5, "eta": 1.5, "k": 0.0, "ior": 1.5, "diffuse": 0.5, "specular": 0.5,
           "transmittance": 0.5, "spec_weight": 0.5, "r_int": 0.5, "t_avg": 0.5, "principled": 0.5,
           "opacity": 1.0, "blend_w": 0.0, "table": 0}

# Every per-kind table (kernels, delta-only, transmissive, roughness, ...) is derived from the kinds'
# declarations (``BSDFS`` of each BSDF module): ``registry.tables()``.

@dataclass
class SurfaceBSDF:
    """Struct-of-tensors BSDF batch: every per-lane field shares the leading ``(N,)``.

    Produced by :meth:`MaterialTable.gather` (texture lookups already done).

    Shapes:
        kind:          (N,) int64 :class:`MaterialKind` (after unwrapping ``twosided``; for a
                       ``twosided`` with two different BSDFs, the front one).
        twosided:      (N,) bool, flip the frame (negate z of both directions) when ``wo.z < 0``.
        ggx:           (N,) bool, GGX (True) or Beckmann microfacets.
        visible:       (N,) bool, visible-normal sampling.
        alpha_u/v:     (N,) roughness (0 for non-microfacet kinds).
        eta, k:        (N, 3) complex IOR of conductors.
        ior:           (N,) relative IOR ``int_ior / ext_ior`` of dielectric coats / glass (else 1).
        diffuse:       (N, 3) diffuse reflectance (``reflectance`` / ``diffuse_reflectance``).
        specular:      (N, 3) ``specular_reflectance``.
        transmittance: (N, 3) ``specular_transmittance`` (dielectric).
        spec_weight:   (N,) plastics' specular sampling weight.
        nonlinear:     (N,) bool, plastics' ``nonlinear``.
        r_int:         (N,) plastics' internal reflectance of the coating.
        t_avg:         (N,) plastics' cosine-averaged external transmittance (albedo only).
        opacity:       (N,) ``mask`` opacity in [0, 1] (1: opaque); read only when ``_masked``.
        blend_w:       (N,) ``blendbsdf`` weight of ``blend`` in [0, 1] (0: no blend).
        principled:    (N, P) ``principled`` parameters (:data:`.principled.PARAMS`; ``base_color`` is
                       ``diffuse``); P = 0 when the table has no principled material.
        table:         (N,) int64 row of ``tables`` (roughplastic).
        tables:        (T, 64) shared rough transmittance tables (not per lane).
        back:          optional SurfaceBSDF (N lanes) of a distinct back-side BSDF, used where
                       ``has_back & (wo.z < 0)``; ``has_back`` (N,) bool.
        blend:         optional SurfaceBSDF (N lanes) of a ``blendbsdf``'s second BSDF (with its
                       own ``back``); the BSDF is ``(1 - blend_w) self + blend_w blend``.

    A ``mask`` (``_masked`` True: some lane may have ``opacity < 1``) multiplies everything by the
    opacity and adds a null lobe of probability ``1 - opacity`` (:mod:`.composite`).

    ``perturb``: optional :class:`~torch_restcv.materials.perturb.Perturbation` (N lanes), a
    ``normalmap`` / ``bumpmap`` around everything above: ``eval_pdf``, ``sample`` and ``albedo``
    then work in the perturbed shading frame (:mod:`.perturb`).
    """

    kind: torch.Tensor
    twosided: torch.Tensor
    ggx: torch.Tensor
    visible: torch.Tensor
    alpha_u: torch.Tensor
    alpha_v: torch.Tensor
    eta: torch.Tensor
    k: torch.Tensor
    ior: torch.Tensor
    diffuse: torch.Tensor
    specular: torch.Tensor
    transmittance: torch.Tensor
    spec_weight: torch.Tensor
    nonlinear: torch.Tensor
    r_int: torch.Tensor
    t_avg: torch.Tensor
    opacity: torch.Tensor
    blend_w: torch.Tensor
    principled: torch.Tensor
    table: torch.Tensor
    tables: torch.Tensor
    back: Optional["SurfaceBSDF"] = None
    has_back: Optional[torch.Tensor] = None
    blend: Optional["SurfaceBSDF"] = None
    perturb: Optional[_perturb.Perturbation] = None
    _kinds: Optional[list] = field(default=None, repr=False, compare=False)
    # Static knowledge from the scene (``MaterialTable.specialize``): no lane is a delta kind.
    _no_delta: bool = field(default=False, repr=False, compare=False)
    # Some lane may be masked (opacity < 1): ``eval`` scales by it and ``sample`` may pass through.
    _masked: bool = field(default=False, repr=False, compare=False)
    # Static: the kind codes of the whole material table (``MaterialTable._gather_slots``), sorted; the
    # kinds the masked dispatch evaluates (None: not known, every registered kind).
    _scene_kinds: Optional[tuple] = field(default=None, repr=False, compare=False)
    # Static: ``(mode, vis)`` of the table's microfacet materials (:func:`.microfacet.hint`; traced only).
    _mf_hint: Optional[tuple] = field(default=None, repr=False, compare=False)

    _SHARED = ("tables", "back", "has_back", "blend", "perturb", "_kinds", "_no_delta", "_masked", "_scene_kinds",
               "_mf_hint")

    # ---- Struct-of-tensors plumbing ----
    def _lane_fields(self):
        return _LANE_FIELDS   # (a constant: dynamo cannot trace ``dataclasses.fields`` of an instance)

    def __len__(self) -> int:
        return self.kind.shape[0]

    def _replace(self, fn, back_fn=None, kinds=None, blend_fn=None, perturb_fn=None) -> "SurfaceBSDF":
        vals = {name: fn(name, getattr(self, name)) for name in self._lane_fields()}
        back = has_back = None
        if self.back is not None:
            back, has_back = back_fn(self.back), fn("has_back", self.has_back)
        blend = None if self.blend is None else (blend_fn or back_fn)(self.blend)
        perturb = None if (self.perturb is None or perturb_fn is None) else perturb_fn(self.perturb)
        return SurfaceBSDF(**vals, tables=self.tables, back=back, has_back=has_back, blend=blend, perturb=perturb,
                           _kinds=kinds, _no_delta=self._no_delta, _masked=self._masked,
                           _scene_kinds=self._scene_kinds, _mf_hint=self._mf_hint)

    def __getitem__(self, idx) -> "SurfaceBSDF":
        """Sub-batch by index tensor / boolean mask / slice."""
        return self._replace(lambda n, t: take(t, idx), lambda b: b[idx], perturb_fn=lambda p: p[idx])

    def gather_rows(self, idx: torch.Tensor) -> "SurfaceBSDF":
        """``self[idx]`` for an int64 index vector (K,), with one ``index_select`` per dtype (float, int64, bool)
        of a packed copy of the lane fields instead of one per field: the same values, the fields are views of
        the gathered blocks. The copy is made on first use and kept, so it pays for a batch whose rows are
        gathered many times (ReSTIR DI's V-buffer shading, once per cross evaluation of its reuse passes)."""
        packed = self.__dict__.get("_packed_rows")
        if packed is None:
            groups: dict = {}
            for name in self._lane_fields():
                groups.setdefault(getattr(self, name).dtype, []).append(name)
            packed = []
            for names in groups.values():
                cols = [getattr(self, name).reshape(len(self), -1) for name in names]
                packed.append((names, [c.shape[1] for c in cols], torch.cat(cols, 1)))
            self.__dict__["_packed_rows"] = packed
        vals = {}
        for names, widths, table in packed:
            for name, part in zip(names, table.index_select(0, idx).split(widths, 1)):
                vals[name] = part.reshape((idx.shape[0],) + getattr(self, name).shape[1:])
        return self._replace(lambda n, t: vals[n], lambda b: b[idx], perturb_fn=lambda p: p[idx])

    def where(self, mask: torch.Tensor, other: "SurfaceBSDF") -> "SurfaceBSDF":
        """Per lane ``self`` where ``mask (N,)``, else ``other`` (``torch.Tensor.where`` order).

        Both must come from the same :class:`MaterialTable` (they share ``tables``).
        """
        a, b = self._with_back(other), other._with_back(self)
        # A missing blend takes the other's as filler: its lanes have blend_w = 0
        if (a.blend is None) != (b.blend is None):
            if a.blend is None:
                a = dataclasses.replace(a, blend=b.blend)
            else:
                b = dataclasses.replace(b, blend=a.blend)

        def pick(name, t):
            o = getattr(b, name)
            return torch.where(mask.reshape(mask.shape + (1,) * (t.dim() - 1)), t, o)
        out = a._replace(pick, lambda bk: bk.where(mask, b.back), blend_fn=lambda bl: bl.where(mask, b.blend))
        out._masked = self._masked or other._masked
        if self.perturb is not None or other.perturb is not None:
            out.perturb = self._perturbation().where(mask, other._perturbation())
        return out

    def _perturbation(self) -> _perturb.Perturbation:
        """``perturb``, or unperturbed lanes."""
        if self.perturb is not None:
            return self.perturb
        return _perturb.Perturbation.identity(len(self), device=self.kind.device, dtype=self.alpha_u.dtype)

    def _with_back(self, other: "SurfaceBSDF") -> "SurfaceBSDF":
        """``self``, given (unused) back-side parameters if ``other`` has them, so both match."""
        if self.back is not None or other.back is None:
            return self
        front = dataclasses.replace(self, back=None, has_back=None, blend=None, _kinds=None)
        return dataclasses.replace(self, back=front, has_back=torch.zeros_like(self.twosided), _kinds=None)

    def to(self, device=None, dtype=None) -> "SurfaceBSDF":
        """Move to ``device``; floating fields cast to ``dtype`` when given."""
        def mv(t):
            return t.to(device=device, dtype=dtype) if (dtype is not None and t.is_floating_point()) \
                else t.to(device=device)
        out = self._replace(lambda n, t: mv(t), lambda b: b.to(device, dtype), kinds=self._kinds,
                            perturb_fn=lambda p: p.to(device, dtype))
        out.tables = mv(self.tables)
        return out

    @property
    def has_transmission(self) -> torch.Tensor:
        """(N,) bool: the lane has a transmission or null lobe (dielectrics, ``null``, a ``mask``
        with opacity < 1, a blend with such a BSDF)."""
        tab = registry.tables()
        t = _kind_in(self.kind, tab.transmissive)
        for code, lanes in tab.transmission_hooks:   # kinds of which only some lanes transmit (principled)
            v = lanes(self)
            if v is not None:
                t = t | ((self.kind == code) & v)
        if self._masked:
            t = t | (self.opacity < 1)
        if self.blend is not None:
            t = t | ((self.blend_w > 0) & self.blend.has_transmission)
        return t

    def kinds_present(self) -> list:
        """Sorted list of the :class:`MaterialKind` values present (one host sync, cached)."""
        if self._kinds is None:
            self._kinds = [int(k) for k in torch.unique(self.kind).tolist()]
        return self._kinds

    def _groups(self):
        """Yield ``(kind, idx)``: ``idx`` None when the batch is a single kind."""
        impl = registry.tables().by_code
        kinds = [k for k in self.kinds_present() if k in impl]
        if len(kinds) == 1 and len(self.kinds_present()) == 1:
            yield impl[kinds[0]], None
            return
        for k in kinds:
            yield impl[k], (self.kind == k).nonzero().squeeze(-1)

    def _masked_kinds(self):
        """The specs the masked dispatch evaluates, or None for the index dispatch (:meth:`_groups`).

        Masked only in :func:`masked_mode` and only for a batch of a table with several kinds
        (``_scene_kinds``; a single-kind table's batches carry their kind statically, today's path).
        ``_kinds`` (what an eager call saw of the batch) is not read here: under ``torch.compile`` it
        would become a guard on data.
        """
        if not masked_mode():
            return None
        impl = registry.tables().by_code
        sk = self._scene_kinds
        if (sk is None or len(sk) <= 1) and self._kinds is not None and len(self._kinds) <= 1:
            return None   # the kind is static (a single-kind table): today's path
        # (a single-kind table's batch that also holds lanes without a hit, kind NONE, as DI's V-buffer
        # does: masked over the table's kind, so that the NONE lanes keep 0 without a sub-batch)
        if sk is None:
            sk = tuple(sorted(impl))
        return tuple(impl[k] for k in sk if k in impl)

    def _benign(self, mine: torch.Tensor) -> "SurfaceBSDF":
        """The batch with :data:`_BENIGN` parameters on the lanes where ``mine (N,)`` is False (the
        lanes of other kinds), for one kind's kernels in the masked dispatch. Under ``torch.compile``
        the fields a kernel does not read are dead code."""
        def fix(name, t):
            v = _BENIGN.get(name)
            if v is None:
                return t
            m = mine.reshape(mine.shape + (1,) * (t.dim() - 1))
            return torch.where(m, t, torch.full_like(t, v))
        return self._replace(fix, lambda b: b, kinds=None)

    def _sub(self, spec, idx):
        """The lanes ``idx`` of one kind (its :class:`~.record.BSDFSpec`), for that kind's kernels: a
        :class:`_LaneView` that gathers only the fields the kernel reads (a diffuse kernel reads one of the 18)."""
        if idx is None:
            return self
        return _LaneView(self, idx, spec.code)

    def _resolve(self, wo: torch.Tensor) -> "SurfaceBSDF":
        """Swap in the back-side BSDF where one exists and ``wo`` is below the surface."""
        if self.back is None:
            return self
        use_back = self.has_back & (wo[:, 2] < 0)
        if not masked_mode() and not bool(use_back.any()):   # (traced: no host check, the where below)
            return self
        front = dataclasses.replace(self, back=None, has_back=None, blend=None, perturb=None, _kinds=None)
        out = self.back.where(use_back, front)
        out.blend, out._masked = self.blend, self._masked   # both sides share the blend and the mask
        out.perturb = self.perturb
        return out

    # ---- BSDF interface ----
    def eval_pdf(self, wo: torch.Tensor, wi: torch.Tensor):
        """BSDF times ``|cos(theta_wi)|`` and the sampling density, at once.

        Args:
            wo: (N, 3) direction to the viewer; wi: (N, 3) direction to the light.

        Returns:
            ``(f (N, 3), pdf (N,))``: ``f`` like Mitsuba's ``bsdf.eval`` (delta lobes give 0);
            ``pdf`` the solid-angle density of :meth:`sample` for its non-delta part, lobe
            selection probabilities included (0 for delta-only lanes).
        """
        if self.perturb is not None:
            f, pdf = _perturb.eval_pdf(self, wo, wi)
            return nan_to_zero(f), nan_to_zero(pdf)
        b = self._resolve(wo)
        f, pdf = b._eval_pdf_kinds(wo, wi)
        if b.blend is not None:
            f, pdf = composite.blend_eval_pdf(b, wo, wi, f, pdf)
        if b._masked:
            f, pdf = composite.mask_eval_pdf(b.opacity, f, pdf)
        return nan_to_zero(f), nan_to_zero(pdf)

    def _eval_pdf_kinds(self, wo: torch.Tensor, wi: torch.Tensor):
        """``eval_pdf`` of the per-lane kinds alone (no blend, no mask) on a resolved batch."""
        flip = self.twosided & (wo[:, 2] < 0)
        wo, wi = flip_z(wo, flip), flip_z(wi, flip)
        f = wo.new_zeros(wo.shape[0], 3)
        pdf = wo.new_zeros(wo.shape[0])
        masked = self._masked_kinds()
        if masked is not None:
            for spec in masked:
                mine = self.kind == spec.code
                fk, pk = spec.eval_pdf(self._benign(mine), wo, wi)
                f = torch.where(mine[:, None], fk.to(f.dtype), f)
                pdf = torch.where(mine, pk.to(pdf.dtype), pdf)
            return f, pdf
        for spec, idx in self._groups():
            sub = self._sub(spec, idx)
            fk, pk = spec.eval_pdf(sub, wo if idx is None else take(wo, idx), wi if idx is None else take(wi, idx))
            if idx is None:
                f, pdf = fk, pk
            else:
                f.index_copy_(0, idx, fk.to(f.dtype))
                pdf.index_copy_(0, idx, pk.to(pdf.dtype))
        return f, pdf

    def eval(self, wo: torch.Tensor, wi: torch.Tensor) -> torch.Tensor:
        """(N, 3) BSDF value times ``|cos(theta_wi)|``; see :meth:`eval_pdf`."""
        return self.eval_pdf(wo, wi)[0]

    def pdf(self, wo: torch.Tensor, wi: torch.Tensor) -> torch.Tensor:
        """(N,) solid-angle density of :meth:`sample`; see :meth:`eval_pdf`."""
        return self.eval_pdf(wo, wi)[1]

    def sample(self, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> BSDFSample:
        """Importance-sample ``wi``.

        Args:
            wo: (N, 3) direction to the viewer.
            u1: (N,) uniform number for the lobe choice (a mask, then a blend, use it first
                and pass it on rescaled to [0, 1), as Mitsuba).
            u2: (N, 2) uniform numbers for the direction.

        Returns:
            :class:`BSDFSample` (see its docstring for the meaning of ``pdf`` and ``weight``
            of delta samples).
        """
        if self.perturb is not None:
            return _perturb.sample(self, wo, u1, u2)
        b = self._resolve(wo)
        nested = second = None
        if b._masked:
            nested, u1 = composite.mask_choose(b.opacity, u1)
        if b.blend is not None:
            second, u1 = composite.blend_choose(b.blend_w, u1)
        out = b._sample_kinds(wo, u1, u2)
        if second is not None:
            out = composite.blend_sample(b, wo, u1, u2, second, out)
        if nested is not None:
            out = composite.mask_sample(b.opacity, wo, nested, out)
        out.weight = nan_to_zero(out.weight)
        out.pdf = nan_to_zero(out.pdf)
        out.valid = out.valid & (out.pdf > 0) & torch.isfinite(out.wi).all(-1)
        return out

    def _sample_kinds(self, wo: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> BSDFSample:
        """``sample`` of the per-lane kinds alone (no blend, no mask) on a resolved batch."""
        n = wo.shape[0]
        flip = self.twosided & (wo[:, 2] < 0)
        wo_l = flip_z(wo, flip)
        out = None
        masked = self._masked_kinds()
        if masked is not None:
            out = BSDFSample.invalid(n, device=wo.device, dtype=wo.dtype)
            for spec in masked:
                mine = self.kind == spec.code
                sk = spec.sample(self._benign(mine), wo_l, u1, u2)
                out = BSDFSample(*(_pick(mine, getattr(sk, name), getattr(out, name)) for name in _SAMPLE_FIELDS))
            out.wi = flip_z(out.wi, flip)
            return out
        for spec, idx in self._groups():
            sub = self._sub(spec, idx)
            if idx is None:
                out = spec.sample(sub, wo_l, u1, u2)
            else:
                if out is None:
                    out = BSDFSample.invalid(n, device=wo.device, dtype=wo.dtype)
                out.scatter_(idx, spec.sample(sub, take(wo_l, idx), take(u1, idx), take(u2, idx)))
        if out is None:
            return BSDFSample.invalid(n, device=wo.device, dtype=wo.dtype)
        out.wi = flip_z(out.wi, flip)
        return out

    def albedo(self, wo: torch.Tensor) -> torch.Tensor:
        """(N, 3) cheap directional-albedo estimate (denoiser AOV, control-variate ratios).

        Diffuse: the reflectance. Conductors: ``specular_reflectance * F(|cos(theta_o)|)``.
        Plastic: the exact albedo ``F specular + (1 - F) rho' (1 - F_dr) / eta^2``. Roughplastic:
        the same with the tabulated rough transmittance. Dielectrics: ``F R + (1 - F) T``
        (thindielectric: with its slab reflectance); null: 1. A blend mixes its two albedos, a
        mask gives ``opacity a + 1 - opacity``. Zero on the back of one-sided BSDFs and for
        ``MaterialKind.NONE``. A ``normalmap`` / ``bumpmap``: the nested BSDF's, seen in the
        perturbed frame.
        """
        if self.perturb is not None:
            return _perturb.albedo(self, wo)
        b = self._resolve(wo)
        flip = b.twosided & (wo[:, 2] < 0)
        wo_l = flip_z(wo, flip)
        a = wo.new_zeros(wo.shape[0], 3)
        masked = b._masked_kinds()
        for spec in masked or ():
            mine = b.kind == spec.code
            a = torch.where(mine[:, None], spec.albedo(b._benign(mine), wo_l).to(a.dtype), a)
        for spec, idx in (b._groups() if masked is None else ()):
            sub = b._sub(spec, idx)
            ak = spec.albedo(sub, wo_l if idx is None else take(wo_l, idx))
            if idx is None:
                a = ak.clone()
            else:
                a.index_copy_(0, idx, ak.to(a.dtype))
        # one-sided kinds have no albedo seen from below; the others' albedo answers there itself
        front = (wo_l[:, 2] > 0) | _kind_in(b.kind, registry.tables().albedo_below)
        a = torch.where(front[:, None], a, torch.zeros_like(a))
        if b.blend is not None:
            w = b.blend_w[:, None]
            a = (1.0 - w) * a + w * b.blend.albedo(wo)
        if b._masked:
            a = b.opacity[:, None] * a + (1.0 - b.opacity[:, None])
        return nan_to_zero(a)

    def roughness(self) -> torch.Tensor:
        """(N,) GGX-equivalent alpha of the least rough *non-delta* lobe.

        1 for diffuse and for smooth ``plastic`` (its only non-delta lobe is the diffuse base),
        ``sqrt(alpha_u alpha_v)`` for rough conductors, rough dielectrics and pplastic, ``alpha`` for
        roughplastic (Beckmann alpha taken as is: both distributions share ``D(0) = 1 / (pi alpha^2)``),
        0 for delta-only kinds (conductor, dielectric, thindielectric, null) and ``NONE``; principled:
        its main GGX lobe's, or its clearcoat's where sharper (:func:`.principled.roughness`). A blend
        takes the smaller non-zero value of its two BSDFs; a mask's null lobe is a delta (it does
        not change the value).
        """
        tab = registry.tables()
        # (masked / traced with several table kinds: ``_kinds`` is not read, it would be a guard on data)
        kinds = None if (self._masked_kinds() is not None) else self._kinds
        if kinds is not None and set(kinds) <= tab.diffuse_only and self.blend is None:
            # statically all diffuse, no blend partner: no per-kind selection (``_kinds`` is what an
            # earlier eval / sample / albedo call saw of *this* record; a blend's second BSDF may be rough)
            return torch.ones_like(self.alpha_u)
        r = torch.zeros_like(self.alpha_u)
        for value, codes in tab.roughness_const:
            r = torch.where(_kind_in(self.kind, codes), torch.full_like(self.alpha_u, value), r)
        if tab.roughness_alpha:
            rough = torch.sqrt(self.alpha_u * self.alpha_v).clamp(min=1e-4)
            r = torch.where(_kind_in(self.kind, tab.roughness_alpha), rough, r)
        for code, fn in tab.roughness_hooks:
            v = fn(self)
            if v is not None:
                r = torch.where(self.kind == code, v, r)
        if self.blend is not None:
            r = composite.blend_roughness(self.blend_w, r, self.blend.roughness())
        return r

    @property
    def may_have_delta(self) -> bool:
        """False when the scene is known to have no delta kinds (then :meth:`is_delta` is all False
        and callers may skip their delta masks); True otherwise."""
        return not self._no_delta

    def is_delta(self) -> torch.Tensor:
        """(N,) bool: every lobe is a Dirac delta (conductor, dielectric, thindielectric, null; a
        blend of two such; a mask of one)."""
        if self._no_delta:
            return torch.zeros_like(self.twosided)
        d = _kind_in(self.kind, registry.tables().delta_only)
        if self.blend is not None:
            w = self.blend_w
            d_b = self.blend.is_delta()
            d = torch.where(w >= 1, d_b, torch.where(w > 0, d & d_b, d))
        return d


_LANE_FIELDS = tuple(f.name for f in fields(SurfaceBSDF) if f.name not in SurfaceBSDF._SHARED)
_SAMPLE_FIELDS = tuple(f.name for f in fields(BSDFSample))   # in order (the constructor's positions)


def _pick(mine: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` on the lanes ``mine (N,)``, else ``b`` (cast to ``b``'s dtype; any trailing axes)."""
    return torch.where(mine.reshape(mine.shape + (1,) * (b.dim() - 1)), a.to(b.dtype), b)


def _kind_in(kind: torch.Tensor, kinds) -> torch.Tensor:
    """(N,) bool: ``kind`` is one of ``kinds`` (a few compares; ``isin`` is slower at these sizes)."""
    if not kinds:
        return torch.zeros_like(kind, dtype=torch.bool)
    out = kind == kinds[0]
    for k in kinds[1:]:
        out = out | (kind == k)
    return out


class _LaneView:
    """Read-only sub-batch ``bsdf[idx]`` of a single kind whose per-lane fields are gathered on first
    read (``index_select``) and kept. The BSDF kernels only read fields, so a kernel pays for the
    fields it uses instead of all of them; shared fields (``tables``) pass through.
    """

    __slots__ = ("_src", "_idx", "_kinds", "_cache")

    def __init__(self, src: SurfaceBSDF, idx: torch.Tensor, kind: int):
        self._src, self._idx, self._kinds, self._cache = src, idx, [kind], {}

    def __getattr__(self, name: str):
        cache = self._cache
        if name not in cache:
            value = getattr(self._src, name)
            if name in SurfaceBSDF._SHARED:
                if name in ("back", "has_back") and value is not None:
                    raise AttributeError(f"_LaneView.{name}: resolve the back side before dispatching on kinds")
                cache[name] = value
            else:
                cache[name] = take(value, self._idx)
        return cache[name]

    def __len__(self) -> int:
        return self._idx.shape[0]
