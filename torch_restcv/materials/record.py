"""Records and enums of the BSDF interface: :class:`MaterialKind`, :class:`LobeFlags`, :class:`BSDFSample`."""
from __future__ import annotations

import enum
from dataclasses import dataclass, fields

import torch

__all__ = ["MaterialKind", "LobeFlags", "BSDFSample"]


class MaterialKind(enum.IntEnum):
    """Per-lane BSDF model (after unwrapping ``twosided``).

    ``NONE`` is used for lanes whose material id is out of range (e.g. ``-1`` for misses):
    they evaluate to zero and never produce a valid sample. ``mask`` and ``blendbsdf`` are not
    kinds: they wrap kinds (``SurfaceBSDF.opacity`` / ``SurfaceBSDF.blend``).
    """

    NONE = 0
    DIFFUSE = 1
    ROUGH_CONDUCTOR = 2
    CONDUCTOR = 3
    ROUGH_PLASTIC = 4
    PLASTIC = 5
    DIELECTRIC = 6
    ROUGH_DIELECTRIC = 7
    THIN_DIELECTRIC = 8
    NULL = 9
    P_PLASTIC = 10
    PRINCIPLED = 11


class LobeFlags(enum.IntFlag):
    """Lobe of a sampled event (Mitsuba's ``BSDFFlags`` subset)."""

    NONE = 0
    DIFFUSE_REFLECTION = 1
    GLOSSY_REFLECTION = 2
    DELTA_REFLECTION = 4
    DIFFUSE_TRANSMISSION = 8
    GLOSSY_TRANSMISSION = 16
    DELTA_TRANSMISSION = 32
    NULL = 64   # straight pass-through (``null``, ``mask``, ``thindielectric``): wi = -wo, no vertex change
    REFLECTION = DIFFUSE_REFLECTION | GLOSSY_REFLECTION | DELTA_REFLECTION
    TRANSMISSION = DIFFUSE_TRANSMISSION | GLOSSY_TRANSMISSION | DELTA_TRANSMISSION | NULL
    DELTA = DELTA_REFLECTION | DELTA_TRANSMISSION | NULL
    SMOOTH = DIFFUSE_REFLECTION | GLOSSY_REFLECTION | DIFFUSE_TRANSMISSION | GLOSSY_TRANSMISSION


@dataclass
class BSDFSample:
    """Result of :meth:`SurfaceBSDF.sample`, in the local shading frame.

    Shapes:
        wi:     (N, 3) sampled direction towards the light / next vertex (unit, away from the surface).
        weight: (N, 3) ``eval(wo, wi) / pdf`` for non-delta lobes; for delta lobes the delta
                weight divided by the discrete lobe probability (e.g. ``F / P(reflect)``),
                i.e. exactly Mitsuba's returned ``Spectrum``. Zero where ``valid`` is False.
        pdf:    (N,) for non-delta samples: the solid-angle density of the whole sampling
                procedure at ``wi`` (equals :meth:`SurfaceBSDF.pdf`, lobe selection included);
                for delta samples: the *discrete* probability of having chosen that delta lobe
                (1 for a mirror conductor, ``F`` / ``1 - F`` for a dielectric, the specular
                selection probability for ``plastic``, ``1 - opacity`` for a mask's pass-through),
                as Mitsuba's ``bs.pdf``.
        delta:  (N,) bool, the sampled lobe is a Dirac delta (``LobeFlags.NULL`` included: a
                pass-through is a vertex whose next emitter hit gets MIS weight 1).
        lobe:   (N,) int64 :class:`LobeFlags` value of the sampled lobe (0 where invalid).
        eta:    (N,) relative IOR of the event: 1 for reflection; for refraction Mitsuba's
                ``eta_it`` (``int_ior / ext_ior`` when entering from the outside, its inverse
                when leaving).
        valid:  (N,) bool, False where no sample could be produced (below the horizon,
                zero pdf, ``MaterialKind.NONE``).
    """

    wi: torch.Tensor
    weight: torch.Tensor
    pdf: torch.Tensor
    delta: torch.Tensor
    lobe: torch.Tensor
    eta: torch.Tensor
    valid: torch.Tensor

    @staticmethod
    def invalid(n: int, device=None, dtype=torch.float32) -> "BSDFSample":
        """An all-invalid record of ``n`` lanes (zero direction, weight and pdf)."""
        z = torch.zeros(n, device=device, dtype=dtype)
        return BSDFSample(
            wi=torch.zeros(n, 3, device=device, dtype=dtype), weight=torch.zeros(n, 3, device=device, dtype=dtype),
            pdf=z, delta=torch.zeros(n, dtype=torch.bool, device=device),
            lobe=torch.zeros(n, dtype=torch.int64, device=device), eta=torch.ones_like(z),
            valid=torch.zeros(n, dtype=torch.bool, device=device))

    def __len__(self) -> int:
        return self.pdf.shape[0]

    def __getitem__(self, idx) -> "BSDFSample":
        from ..vecmath import take

        return BSDFSample(**{f.name: take(getattr(self, f.name), idx) for f in fields(self)})

    def where(self, mask: torch.Tensor, other: "BSDFSample") -> "BSDFSample":
        """Per lane: ``self`` where ``mask (N,)`` is True, ``other`` elsewhere (``torch.where`` order)."""
        out = {}
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            m = mask.reshape(mask.shape + (1,) * (a.dim() - mask.dim()))
            out[f.name] = torch.where(m, a, b)
        return BSDFSample(**out)

    def to(self, device=None, dtype=None) -> "BSDFSample":
        """Move to ``device``; floating fields are cast to ``dtype`` when given."""
        out = {}
        for f in fields(self):
            t = getattr(self, f.name)
            out[f.name] = t.to(device=device, dtype=dtype) if (dtype is not None and t.is_floating_point()) \
                else t.to(device=device)
        return BSDFSample(**out)

    def scatter_(self, idx: torch.Tensor, src: "BSDFSample") -> "BSDFSample":
        """In place: lanes ``idx (M,)`` take the values of ``src`` (M lanes). Returns ``self``."""
        for f in fields(self):
            dst = getattr(self, f.name)
            if idx.dtype == torch.int64:   # index_copy_: one pass, much cheaper than index_put_ on CPU
                dst.index_copy_(0, idx, getattr(src, f.name).to(dst.dtype))
            else:
                dst[idx] = getattr(src, f.name).to(dst.dtype)
        return self
