"""The scene's materials as stacked tensors: :class:`MaterialTable`.

Example::

    table = MaterialTable([{"type": "diffuse"}, {"type": "dielectric"}], names=["wall", "glass"])
    bsdf = table.gather(material_id, uv)      # (N,) int64, (N, 2) -> SurfaceBSDF
    f, pdf = bsdf.eval_pdf(wo, wi)
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..errors import SceneError
from ..sampling.warps import coordinate_system, to_local
from ..vecmath import dot, unit
from ._tables import RES, rough_plastic_tables
from .parse import AttributeSpec, PerturbSpec, Slot, TextureSpec, parse_material
from .perturb import Perturbation
from .principled import PARAMS as _PRINCIPLED_PARAMS
from . import registry
from .surface import SurfaceBSDF, masked_mode
from ..texture import BitmapTexture, MeshAttributeTexture

__all__ = ["MaterialTable"]

_TEX_FIELDS = ("diffuse", "specular", "transmittance")
_TEX_ROUGHNESS_FIELDS = ("alpha_u", "alpha_v")   # textured roughness: looked up only where some slot has one
_TEX_WEIGHT_FIELDS = ("opacity", "blend_w")      # mask opacity / blend weight: one channel, clipped to [0, 1]
_TEX_SCALAR_FIELDS = _TEX_ROUGHNESS_FIELDS + _TEX_WEIGHT_FIELDS
_VEC_FIELDS = ("eta", "k") + _TEX_FIELDS
_SCALAR_FIELDS = ("alpha_u", "alpha_v", "ior", "spec_weight", "r_int", "t_avg") + _TEX_WEIGHT_FIELDS
_BOOL_FIELDS = ("twosided", "ggx", "visible", "nonlinear")


class MaterialTable:
    """All BSDFs of a scene, validated once and stored as (S,)-stacked tensors.

    Supported types (Mitsuba 3 semantics and defaults; see each module's parameter table; the kinds
    are those declared to :mod:`.registry`):
    ``diffuse`` (:mod:`.diffuse`), ``roughconductor`` / ``conductor`` (:mod:`.conductor`),
    ``roughplastic`` / ``plastic`` (:mod:`.plastic`), ``dielectric`` (:mod:`.dielectric`),
    ``roughdielectric`` (:mod:`.roughdielectric`), ``thindielectric`` (:mod:`.thindielectric`),
    ``null`` (:mod:`.null`), ``pplastic`` (:mod:`.pplastic`), ``principled`` (:mod:`.principled`),
    ``twosided`` wrapping one BSDF (used on both sides by flipping the local frame) or two (front /
    back, first and second nested dict, e.g. ``bsdf_0`` / ``bsdf_1``), ``blendbsdf`` of two (flat or
    twosided) BSDFs and ``mask`` around any of these (:mod:`.composite`), ``normalmap`` / ``bumpmap``
    around all of that or inside a ``twosided`` (:mod:`.perturb`; the BSDF of a hit is then :meth:`at`).

    Args:
        materials: M Mitsuba ``load_dict``-style BSDF dicts (already resolved).
        names: optional M names, used in error messages.
        device, dtype: where and in which precision parameters live.

    Raises:
        SceneError: unknown type, unknown key, bad or non-finite value, naming the material
            (index and name) and the field.

    Attributes:
        kinds: set of the :class:`MaterialKind` values (codes) present.
        has_delta: some material has a delta lobe (conductor, plastic, dielectric, thindielectric,
            null, mask).
        has_glossy: some material has a microfacet lobe (principled included).
        has_mask, has_blend: some material is a ``mask`` / ``blendbsdf``.
        has_textures: some parameter is a bitmap.
        has_perturbation: some material is a ``normalmap`` / ``bumpmap`` (its BSDF needs the hit's
            ``dp_du`` / ``dp_dv``: :meth:`at`, or :meth:`gather` with :meth:`perturbed_normal`).
    """

    def __init__(self, materials: Sequence[dict], names: Sequence[str] | None = None,
                 device="cpu", dtype=torch.float32):
        self.device, self.dtype = torch.device(device), dtype
        materials = list(materials)
        if names is not None and len(names) != len(materials):
            raise SceneError(f"materials: got {len(materials)} materials but {len(names)} names")
        self.names = list(names) if names is not None else [None] * len(materials)

        # ---- Parse every material into front / back slots ----
        slots: list[Slot] = []

        def add(slot):
            if slot is None:
                return -1
            slots.append(slot)
            return len(slots) - 1

        front, back, blend_front, blend_back, perturbs = [], [], [], [], []
        for i, d in enumerate(materials):
            f, b, blend, pert = parse_material(i, self.names[i], d)
            perturbs.append(pert)
            front.append(add(f))
            back.append(add(b))
            blend_front.append(add(blend[0]) if blend is not None else -1)
            blend_back.append(add(blend[1]) if blend is not None else -1)
        none_slot = len(slots)  # target of out-of-range material ids
        slots.append(Slot(0))   # MaterialKind.NONE
        self._none_slot = none_slot
        idx = lambda v: torch.tensor(v, dtype=torch.int64, device=self.device)  # noqa: E731
        self._front, self._back = idx(front + [none_slot]), idx(back + [-1])
        self._blend_front, self._blend_back = idx(blend_front + [-1]), idx(blend_back + [-1])
        self._has_back = any(b >= 0 for b in back)
        self.has_blend = any(b >= 0 for b in blend_front)
        self._blend_has_back = any(b >= 0 for b in blend_back)
        self.has_mask = any(isinstance(s.opacity, (TextureSpec, AttributeSpec)) or s.opacity < 1.0 for s in slots)

        self.kinds = {s.kind for s in slots[:-1]}
        self._scene_kinds = tuple(sorted(int(k) for k in self.kinds))   # SurfaceBSDF's masked dispatch
        self._mf_hint = _microfacet_hint(slots[:-1])
        kinds = registry.tables()   # which kinds have delta / glossy lobes: their declarations
        self.has_delta = bool(self.kinds & kinds.has_delta) or self.has_mask
        self.has_glossy = bool(self.kinds & kinds.glossy)
        self._build(slots)
        self._build_perturbations(perturbs)
        self.specialize()

    def specialize(self, dispatch: bool = True, delta: bool = True, textures: bool = True,
                   ids_valid: bool = False) -> None:
        """Use what the scene is known to contain (``scene.features.Pipeline``); defaults: generic.

        Args:
            dispatch: False: with a single material kind, batches carry that kind statically (no
                per-batch ``unique`` and sub-batches in :class:`SurfaceBSDF`). Needs ``ids_valid``.
            delta: False: the table has no delta kinds; ``SurfaceBSDF.is_delta`` is constant.
            textures: True on a table without textures runs the (empty) texture lookups anyway:
                the generic pipeline's cost, for comparisons.
            ids_valid: every material id passed to :meth:`gather` is in range (ids come from
                the scene, whose ids were checked), so the range guard can be skipped.
        """
        single = len(self.kinds) == 1 and not (self._has_back or self.has_blend or self.has_mask)
        self._ids_valid = bool(ids_valid)
        self._static_kinds = [int(next(iter(self.kinds)))] if (not dispatch and single and ids_valid) else None
        self._no_delta = (not delta) and not self.has_delta
        self._force_tex = bool(textures) and not self.has_textures

    def __len__(self) -> int:
        return len(self.names)

    # ---- Stacking ----
    def _build(self, slots: list[Slot]) -> None:
        dev, dt = self.device, self.dtype
        # Rough transmittance tables, one row per distinct (distribution, alpha, eta)
        keys = sorted({s.table_key for s in slots if s.table_key is not None})
        rows = [np.ones(RES)]
        row_of = {}
        for key in keys:
            t_ext, r_int, t_avg = rough_plastic_tables(*key)
            row_of[key] = (len(rows), r_int, t_avg)
            rows.append(t_ext)
        for s in slots:
            if s.table_key is not None:
                _, s.r_int, s.t_avg = row_of[s.table_key]
        self._tables = torch.tensor(np.stack(rows), dtype=dt, device=dev)
        table_idx = [row_of[s.table_key][0] if s.table_key is not None else 0 for s in slots]

        # Textures: constants hold 0, a per-field index selects the bitmap
        self.textures: list[BitmapTexture | MeshAttributeTexture] = []
        self._tex_idx = {}

        def texture_ids(values: list) -> list[int]:
            """Register the textures among ``values`` (one per slot): their index, -1 for constants."""
            idx = []
            for v in values:
                if isinstance(v, (TextureSpec, AttributeSpec)):
                    idx.append(len(self.textures))
                    self.textures.append(MeshAttributeTexture(v.name, v.scale) if isinstance(v, AttributeSpec) else
                                         BitmapTexture(v.data, v.filter_type, v.wrap_mode, dev, dt, v.to_uv))
                else:
                    idx.append(-1)
            return idx

        for name in _TEX_FIELDS + _TEX_SCALAR_FIELDS:
            idx = texture_ids([getattr(s, name) for s in slots])
            for s, i in zip(slots, idx):
                if i >= 0:   # the lookup writes the lane's value over this constant
                    setattr(s, name, (0.0, 0.0, 0.0) if name in _TEX_FIELDS else 0.0)
            if name in _TEX_FIELDS or max(idx) >= 0:
                self._tex_idx[name] = torch.tensor(idx, dtype=torch.int64, device=dev)
        # principled: (S, P) columns, none when no slot is principled (then every batch has (N, 0))
        n_pr = len(_PRINCIPLED_PARAMS) if any(s.principled is not None for s in slots) else 0
        pr_rows = [list(s.principled if s.principled is not None else [0.0] * n_pr)[:n_pr] for s in slots]
        for col in range(n_pr):
            idx = texture_ids([row[col] for row in pr_rows])
            for row, i in zip(pr_rows, idx):
                if i >= 0:
                    row[col] = 0.0
            if max(idx) >= 0:
                self._tex_idx[("principled", col)] = torch.tensor(idx, dtype=torch.int64, device=dev)
        self.has_textures = bool(self.textures)
        #: names of the mesh attributes the ``mesh_attribute`` textures read
        self.attribute_names = sorted({t.name for t in self.textures if isinstance(t, MeshAttributeTexture)})

        # Parameters packed into one float and one int matrix, so that a gather is two index ops
        # (not one per field); ``_float_cols`` / ``_int_cols`` name the column ranges.
        float_cols, cols, c = {}, [], 0
        for name in _VEC_FIELDS:
            cols.append(np.array([list(getattr(s, name)) for s in slots], dtype=np.float64).reshape(len(slots), 3))
            float_cols[name] = (c, c + 3)
            c += 3
        for name in _SCALAR_FIELDS:
            cols.append(np.array([[float(getattr(s, name))] for s in slots], dtype=np.float64))
            float_cols[name] = (c, c + 1)
            c += 1
        cols.append(np.array(pr_rows, dtype=np.float64).reshape(len(slots), n_pr))
        float_cols["principled"] = (c, c + n_pr)
        c += n_pr
        self._floats = torch.tensor(np.concatenate(cols, axis=1), dtype=dt, device=dev)
        ints = [[int(s.kind), t] + [int(bool(getattr(s, b))) for b in _BOOL_FIELDS] for s, t in zip(slots, table_idx)]
        self._ints = torch.tensor(ints, dtype=torch.int64, device=dev).reshape(len(slots), 2 + len(_BOOL_FIELDS))
        self._bools = self._ints[:, 2:] != 0   # bool columns gathered as bools (no per-lane compare)
        self._float_cols = float_cols

    def _build_perturbations(self, perturbs: list) -> None:
        """Per-material ``normalmap`` / ``bumpmap`` tables ((M + 1,) rows: the last is the out-of-range id)."""
        dev, dt = self.device, self.dtype
        self.has_perturbation = any(p is not None for p in perturbs)
        self._pert_textures: list[BitmapTexture] = []
        self._pert_specs: list[PerturbSpec] = []
        if not self.has_perturbation:
            return
        tex, scale, flags = [], [], []
        for p in perturbs + [None]:
            if p is None:
                tex.append(-1)
                scale.append(0.0)
                flags.append([False, False, False])
                continue
            t = p.texture
            tex.append(len(self._pert_textures))
            self._pert_textures.append(BitmapTexture(t.data, t.filter_type, t.wrap_mode, dev, dt, t.to_uv))
            self._pert_specs.append(p)
            scale.append(p.scale)
            flags.append([p.pre_flip, p.flip_invalid, p.shadowing])
        self._pert_tex = torch.tensor(tex, dtype=torch.int64, device=dev)
        self._pert_scale = torch.tensor(scale, dtype=dt, device=dev)
        self._pert_flags = torch.tensor(flags, dtype=torch.bool, device=dev)

    # ---- Lookup ----
    def _gather_slots(self, slot: torch.Tensor, uv: torch.Tensor, kinds: list | None = None,
                      attributes: dict | None = None) -> SurfaceBSDF:
        fl = self._floats.index_select(0, slot)
        it = self._ints.index_select(0, slot)
        bl = self._bools.index_select(0, slot)
        vals = {name: (fl[:, a:b] if (b - a != 1 or name == "principled") else fl[:, a])
                for name, (a, b) in self._float_cols.items()}
        vals["kind"], vals["table"] = it[:, 0], it[:, 1]
        for j, name in enumerate(_BOOL_FIELDS):
            vals[name] = bl[:, j]
        for name, tex_of_slot in self._tex_idx.items():
            if not (self.has_textures or self._force_tex):
                break
            tex = tex_of_slot[slot]
            for t_id in torch.unique(tex[tex >= 0]).tolist():
                lanes = (tex == t_id).nonzero().squeeze(-1)
                texture = self.textures[t_id]
                value = (texture.eval(uv[lanes]) if isinstance(texture, BitmapTexture)
                         else texture.eval_attributes(attributes, lanes))
                if isinstance(name, tuple):              # a principled column: eval_1 texels
                    vals[name[0]][lanes, name[1]] = value[:, 0]
                elif name in _TEX_FIELDS:
                    vals[name][lanes] = value
                elif name in _TEX_WEIGHT_FIELDS:
                    vals[name][lanes] = value[:, 0].clamp(0.0, 1.0)
                else:                                    # roughness texels: 3 equal channels
                    vals[name][lanes] = value[:, 0]
        return SurfaceBSDF(**vals, tables=self._tables, _kinds=kinds, _no_delta=self._no_delta,
                           _masked=self.has_mask, _scene_kinds=self._scene_kinds, _mf_hint=self._mf_hint)

    def perturbed_normal(self, si, lanes: torch.Tensor | None = None, n: int | None = None) -> torch.Tensor | None:
        """The ``normalmap`` / ``bumpmap`` normal of each hit in its local shading frame, for :meth:`gather`.

        Args:
            si: M hits with ``material`` (M,), ``uv`` (M, 2), ``ns``, ``ng``, ``dp_du``, ``dp_dv`` (M, 3)
                (a :class:`~torch_restcv.tracing.surface.SurfaceInteraction` of a scene whose
                geometry has tangents, ``SceneGeometry.has_tangents``).
            lanes, n: optional: scatter the M rows to rows ``lanes`` (M,) of an ``n``-lane result
                whose other rows are unperturbed.

        Returns:
            (M, 3) (or (n, 3)) unit normals in the frame ``coordinate_system(si.ns)`` that every
            integrator builds ((0, 0, 1) for materials without a perturbation), or None when no
            material has one. The formulas are :mod:`.perturb`'s.
        """
        if not self.has_perturbation:
            return None
        if getattr(si, "dp_du", None) is None:
            raise ValueError("MaterialTable.perturbed_normal: the interaction has no dp_du / dp_dv (the geometry "
                             "was built for a scene without normal or bump maps)")
        mid = si.material.to(device=self.device, dtype=torch.int64).reshape(-1)
        mid = torch.where((mid >= 0) & (mid < len(self.names)), mid, torch.full_like(mid, len(self.names)))
        ns, ng = si.ns.to(self.dtype), si.ng.to(self.dtype)
        dp_du, dp_dv, uv = si.dp_du.to(self.dtype), si.dp_dv.to(self.dtype), si.uv.to(self.dtype)
        n_world = ns.clone()
        tex = self._pert_tex.index_select(0, mid)
        for t_id in torch.unique(tex[tex >= 0]).tolist():
            idx = (tex == t_id).nonzero().squeeze(-1)
            nsi, dpu, dpv = ns[idx], dp_du[idx], dp_dv[idx]
            if self._pert_specs[t_id].kind == "normalmap":
                v = 2.0 * self._pert_textures[t_id].eval(uv[idx]) - 1.0
                s = _uv_tangent(nsi, dpu)
                t = torch.cross(nsi, s, dim=-1)
                nw = unit(v[:, 0:1] * s + v[:, 1:2] * t + v[:, 2:3] * nsi, 1e-30)
            else:
                h = self._pert_scale[mid[idx]][:, None] * self._pert_textures[t_id].eval_grad(uv[idx])
                dpu = dpu + nsi * (h[:, 0:1] - dot(nsi, dpu)[:, None])
                dpv = dpv + nsi * (h[:, 1:2] - dot(nsi, dpv)[:, None])
                nw = unit(torch.cross(dpu, dpv, dim=-1), 1e-30)
                nw = nw * torch.where(dot(ng[idx], nw) < 0, -1.0, 1.0)[:, None]   # to the side of n_g
            n_world[idx] = nw
        s, t = coordinate_system(ns)
        local = to_local(n_world, s, t, ns)
        ok = (dot(local, local) > 0.5)[:, None]            # degenerate (zero / NaN) normal: unperturbed
        local = torch.where(ok, local, torch.tensor([0.0, 0.0, 1.0], dtype=local.dtype, device=local.device))
        if lanes is not None:
            out = torch.zeros(n, 3, dtype=local.dtype, device=local.device)
            out[:, 2] = 1.0
            local = out.index_copy(0, lanes, local)
        return local

    @property
    def traceable(self) -> bool:
        """Whether :meth:`at` builds its BSDF batch without data-dependent row selections (no texture lookups,
        ``blendbsdf`` sub-batches or normal / bump maps), so that the shading can be part of a compiled graph."""
        return not (self.has_textures or self._force_tex or self.has_blend or self.has_perturbation)

    def at(self, si, in_range: bool = False, lanes: torch.Tensor | None = None, n: int | None = None) -> SurfaceBSDF:
        """The BSDF of hits ``si`` (a :class:`~torch_restcv.tracing.surface.SurfaceInteraction`):
        :meth:`gather` of its material and uv, with its normal / bump map when the scene has any.

        ``lanes`` (M,), ``n``: return an ``n``-lane BSDF whose rows ``lanes`` are the M hits of ``si``
        and whose other rows are ``MaterialKind.NONE`` (misses).
        """
        n_rel = self.perturbed_normal(si, lanes, n)
        attrs = getattr(si, "attributes", None) if self.attribute_names else None
        if lanes is None:
            return self.gather(si.material, si.uv, in_range=in_range, n_rel=n_rel, attributes=attrs)
        material = torch.full((n,), -1, dtype=torch.int64, device=si.material.device).index_copy(
            0, lanes, si.material.to(torch.int64))
        uv = si.uv.new_zeros(n, 2).index_copy(0, lanes, si.uv)
        if attrs is not None:
            attrs = {k: a.new_zeros(n, a.shape[1]).index_copy(0, lanes, a) for k, a in attrs.items()}
        return self.gather(material, uv, n_rel=n_rel, attributes=attrs)

    def gather(self, material_id: torch.Tensor, uv: torch.Tensor | None = None, in_range: bool = False,
               n_rel: torch.Tensor | None = None, attributes: dict | None = None) -> SurfaceBSDF:
        """Per-lane BSDF parameters.

        Args:
            material_id: (N,) int64 material indices; ids outside ``[0, M)`` (e.g. -1 for
                misses) give ``MaterialKind.NONE`` lanes (black, never a valid sample).
            uv: (N, 2) texture coordinates (only read for textured materials; may be None
                when the table has no textures).
            in_range: the caller guarantees ids in ``[0, M)`` (ids read from the scene's triangles
                at real hits). With a specialised table (:meth:`specialize` with ``ids_valid``)
                the range guard is then skipped and a single-kind scene's batches carry their
                kind statically (no ``NONE`` lanes possible).
            n_rel: (N, 3) :meth:`perturbed_normal` of the lanes; required when the table has
                ``normalmap`` / ``bumpmap`` materials (:meth:`at` passes it), else ignored.
            attributes: ``{name: (N, 3)}`` interpolated mesh attributes of the lanes
                (``SurfaceInteraction.attributes``); required when some ``mesh_attribute`` texture
                is looked up (:meth:`at` passes it), else ignored.

        Returns:
            :class:`SurfaceBSDF` with N lanes, on the table's device and dtype.
        """
        mid = material_id.to(device=self.device, dtype=torch.int64).reshape(-1)
        n_mat = len(self.names)
        trusted = in_range and self._ids_valid
        if not trusted:
            mid = torch.where((mid >= 0) & (mid < n_mat), mid, torch.full_like(mid, n_mat))
        if uv is None:
            if self.has_textures:
                raise ValueError("MaterialTable.gather: uv is required, the scene has textures")
            uv = torch.zeros(mid.shape[0], 2, device=self.device, dtype=self.dtype)
        uv = uv.to(device=self.device).reshape(-1, 2)
        out = self._gather_slots(self._front.index_select(0, mid), uv, self._static_kinds if trusted else None,
                                 attributes)
        if self._has_back:
            back_slot = self._back[mid]
            has_back = back_slot >= 0
            if masked_mode() or bool(has_back.any()):   # (traced: no host check)
                out.back = self._gather_slots(torch.where(has_back, back_slot, self._front[mid]), uv,
                                              attributes=attributes)
                out.has_back = has_back
        if self.has_blend:
            # The second BSDF of blendbsdf lanes (NONE elsewhere, where the weight is 0)
            b_slot = self._blend_front[mid]
            if masked_mode() or bool((b_slot >= 0).any()):
                b_slot = torch.where(b_slot >= 0, b_slot, torch.full_like(b_slot, self._none_slot))
                out.blend = self._gather_slots(b_slot, uv, attributes=attributes)
                out.blend._masked = False   # a mask wraps the whole blend (opacity of the first BSDF)
                if self._blend_has_back:
                    b_back = self._blend_back[mid]
                    has_back = b_back >= 0
                    if masked_mode() or bool(has_back.any()):
                        out.blend.back = self._gather_slots(torch.where(has_back, b_back, b_slot), uv,
                                                            attributes=attributes)
                        out.blend.has_back = has_back
        if self.has_perturbation:
            if n_rel is None:
                raise ValueError("MaterialTable.gather: n_rel is required, the scene has normal / bump maps "
                                 "(use MaterialTable.at(si), or pass perturbed_normal(si))")
            flags = self._pert_flags.index_select(0, mid)
            out.perturb = Perturbation(n_rel.to(device=self.device, dtype=self.dtype).reshape(-1, 3),
                                       flags[:, 0], flags[:, 1], flags[:, 2])
        return out


def _microfacet_hint(slots) -> tuple | None:
    """``(mode, vis)`` of the table's microfacet materials (kinds with roughness ``alpha``): ``mode``
    ``ggx`` / ``beckmann`` / ``mixed``, ``vis`` ``all`` / ``none`` / ``mixed`` (visible-normal sampling);
    None without such materials. Static facts for traced kernels (:func:`.microfacet.hint`)."""
    codes = set(registry.tables().roughness_alpha)
    mf = [s for s in slots if int(s.kind) in codes]
    if not mf:
        return None
    def three(flags, yes, no):
        return yes if all(flags) else (no if not any(flags) else "mixed")
    return (three([bool(s.ggx) for s in mf], "ggx", "beckmann"), three([bool(s.visible) for s in mf], "all", "none"))


def _uv_tangent(ns: torch.Tensor, dp_du: torch.Tensor) -> torch.Tensor:
    """Mitsuba's UV-aligned shading tangent (``SurfaceInteraction::initialize_sh_frame``): ``dp/du`` made
    orthogonal to ``ns`` and normalised; ``coordinate_system(ns)``'s first axis where ``dp/du = 0``."""
    s = dp_du - ns * dot(ns, dp_du)[:, None]
    zero = (dp_du == 0).all(-1, keepdim=True)
    return torch.where(zero, coordinate_system(ns)[0], unit(s, 1e-30))
