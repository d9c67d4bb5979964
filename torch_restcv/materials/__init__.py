"""BSDFs of torch_restcv: Mitsuba 3's diffuse, (rough)conductor, (rough)plastic, pplastic,
(rough / thin) dielectric, principled and null models, and the twosided, blendbsdf and mask wrappers,
batched in PyTorch.

Public API::

    table = MaterialTable(materials, names=None, device="cpu", dtype=torch.float32)
    bsdf = table.gather(material_id, uv)          # SurfaceBSDF, N lanes
    f, pdf = bsdf.eval_pdf(wo, wi)                 # local frame, (N, 3), (N,)
    bs = bsdf.sample(wo, u1, u2)                   # BSDFSample

Each BSDF kind is declared once, in its module (``BSDFS``, :class:`BSDFSpec`), and collected by
:mod:`.registry`, from which every per-kind table is derived (docs/adding-a-bsdf.md).
"""
from .record import BSDFSample, BSDFSpec, LobeFlags
from .registry import MaterialKind, register, unregister
from .surface import SurfaceBSDF
from .table import MaterialTable

__all__ = ["MaterialTable", "SurfaceBSDF", "BSDFSample", "MaterialKind", "LobeFlags", "BSDFSpec", "register",
           "unregister"]
