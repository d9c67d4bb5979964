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
from ._tables import RES, rough_plastic_tables
from .parse import Slot, TextureSpec, parse_material
from .record import MaterialKind
from .surface import SurfaceBSDF
from .texture import BitmapTexture

__all__ = ["MaterialTable"]

_TEX_FIELDS = ("diffuse", "specular", "transmittance")
_TEX_SCALAR_FIELDS = ("alpha_u", "alpha_v")   # textured roughness: looked up only where some slot has one
_VEC_FIELDS = ("eta", "k") + _TEX_FIELDS
_SCALAR_FIELDS = ("alpha_u", "alpha_v", "ior", "spec_weight", "r_int", "t_avg")
_BOOL_FIELDS = ("twosided", "ggx", "visible", "nonlinear")


class MaterialTable:
    """All BSDFs of a scene, validated once and stored as (S,)-stacked tensors.

    Supported types (Mitsuba 3 semantics and defaults; see each module's parameter table):
    ``diffuse`` (:mod:`.diffuse`), ``roughconductor`` / ``conductor`` (:mod:`.conductor`),
    ``roughplastic`` / ``plastic`` (:mod:`.plastic`), ``dielectric`` (:mod:`.dielectric`) and
    ``twosided`` wrapping one BSDF (used on both sides by flipping the local frame) or two
    (front / back, first and second nested dict, e.g. ``bsdf_0`` / ``bsdf_1``).

    Args:
        materials: M Mitsuba ``load_dict``-style BSDF dicts (already resolved).
        names: optional M names, used in error messages.
        device, dtype: where and in which precision parameters live.

    Raises:
        SceneError: unknown type, unknown key, bad or non-finite value, naming the material
            (index and name) and the field.

    Attributes:
        kinds: set of :class:`MaterialKind` present.
        has_delta: some material has a delta lobe (conductor, plastic, dielectric).
        has_glossy: some material has a microfacet lobe.
        has_textures: some parameter is a bitmap.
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
        front, back = [], []
        for i, d in enumerate(materials):
            f, b = parse_material(i, self.names[i], d)
            front.append(len(slots))
            slots.append(f)
            if b is not None:
                back.append(len(slots))
                slots.append(b)
            else:
                back.append(-1)
        none_slot = len(slots)  # target of out-of-range material ids
        slots.append(Slot(MaterialKind.NONE))
        self._none_slot = none_slot
        self._front = torch.tensor(front + [none_slot], dtype=torch.int64, device=self.device)
        self._back = torch.tensor(back + [-1], dtype=torch.int64, device=self.device)
        self._has_back = any(b >= 0 for b in back)

        self.kinds = {s.kind for s in slots[:-1]}
        self.has_delta = bool(self.kinds & {MaterialKind.CONDUCTOR, MaterialKind.PLASTIC, MaterialKind.DIELECTRIC})
        self.has_glossy = bool(self.kinds & {MaterialKind.ROUGH_CONDUCTOR, MaterialKind.ROUGH_PLASTIC})
        self._build(slots)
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
        single = len(self.kinds) == 1 and not self._has_back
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
        self.textures: list[BitmapTexture] = []
        self._tex_idx = {}
        for name in _TEX_FIELDS + _TEX_SCALAR_FIELDS:
            idx = []
            for s in slots:
                v = getattr(s, name)
                if isinstance(v, TextureSpec):
                    idx.append(len(self.textures))
                    self.textures.append(BitmapTexture(v.data, v.filter_type, v.wrap_mode, dev, dt, v.to_uv))
                    setattr(s, name, (0.0, 0.0, 0.0) if name in _TEX_FIELDS else 0.0)
                else:
                    idx.append(-1)
            if name in _TEX_FIELDS or max(idx) >= 0:
                self._tex_idx[name] = torch.tensor(idx, dtype=torch.int64, device=dev)
        self.has_textures = bool(self.textures)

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
        self._floats = torch.tensor(np.concatenate(cols, axis=1), dtype=dt, device=dev)
        ints = [[int(s.kind), t] + [int(bool(getattr(s, b))) for b in _BOOL_FIELDS] for s, t in zip(slots, table_idx)]
        self._ints = torch.tensor(ints, dtype=torch.int64, device=dev).reshape(len(slots), 2 + len(_BOOL_FIELDS))
        self._bools = self._ints[:, 2:] != 0   # bool columns gathered as bools (no per-lane compare)
        self._float_cols = float_cols

    # ---- Lookup ----
    def _gather_slots(self, slot: torch.Tensor, uv: torch.Tensor, kinds: list | None = None) -> SurfaceBSDF:
        fl = self._floats.index_select(0, slot)
        it = self._ints.index_select(0, slot)
        bl = self._bools.index_select(0, slot)
        vals = {name: (fl[:, a:b] if b - a > 1 else fl[:, a]) for name, (a, b) in self._float_cols.items()}
        vals["kind"], vals["table"] = it[:, 0], it[:, 1]
        for j, name in enumerate(_BOOL_FIELDS):
            vals[name] = bl[:, j]
        for name, tex_of_slot in self._tex_idx.items():
            if not (self.has_textures or self._force_tex):
                break
            tex = tex_of_slot[slot]
            for t_id in torch.unique(tex[tex >= 0]).tolist():
                lanes = (tex == t_id).nonzero().squeeze(-1)
                val = self.textures[t_id].eval(uv[lanes])
                vals[name][lanes] = val if vals[name].dim() == 2 else val[:, 0]   # scalar texels: 3 equal channels
        return SurfaceBSDF(**vals, tables=self._tables, _kinds=kinds, _no_delta=self._no_delta)

    def gather(self, material_id: torch.Tensor, uv: torch.Tensor | None = None, in_range: bool = False) -> SurfaceBSDF:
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
        out = self._gather_slots(self._front.index_select(0, mid), uv, self._static_kinds if trusted else None)
        if self._has_back:
            back_slot = self._back[mid]
            has_back = back_slot >= 0
            if bool(has_back.any()):
                out.back = self._gather_slots(torch.where(has_back, back_slot, self._front[mid]), uv)
                out.has_back = has_back
        return out
