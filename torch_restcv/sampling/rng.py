"""Counter-based random numbers: every sample is a pure function of where it is used.

A uniform number is ``hash(seed, frame, sample, pixel, bounce, dim)``, so any path can be replayed
exactly (random-replay shifts, temporal re-tracing) without storing random state, and results do not
depend on batch order, compaction or device (pbrt-v4's ``MixBits`` idea, here with a low-bias 32-bit
integer hash on 32-bit words, carried in int64 because torch has no uint32). Keys are folded one at a
time, ``h = mix32(h ^ key)``; a weaker single-multiply hash left measurable correlations between
pixels whose keys differ in a few bits.
"""
from __future__ import annotations

from enum import IntEnum

import torch

__all__ = ["Dim", "Stream", "Sampler", "hash_uniform", "mix32"]

_MASK = 0xFFFFFFFF


class Dim(IntEnum):
    """Named dimension slots of one path vertex. Bounce ``b`` uses slots ``b * STRIDE + Dim``."""

    CAMERA_X = 0
    CAMERA_Y = 1
    LIGHT_SELECT = 2
    LIGHT_U = 3
    LIGHT_V = 4
    BSDF_LOBE = 5
    BSDF_U = 6
    BSDF_V = 7
    RR = 8
    RESERVOIR = 9  # candidate selection in streaming RIS
    EXTRA0 = 10
    EXTRA1 = 11
    EXTRA2 = 12
    EXTRA3 = 13
    EXTRA4 = 14
    EXTRA5 = 15
    STRIDE = 16


class Stream(IntEnum):
    """Named RNG streams beside the paths' own: ``Sampler.key(pixel, Stream.X)`` (or a frame / seed
    offset). A path of pixel p uses ``key(p, sample)`` with sample < spp <= 2^20, so sample indices
    from 2^20 on (and frames from 2^30, seeds from 2^31, both beyond what a config accepts) never
    collide with a path's stream.
    """

    CANDIDATE_MERGE = 1 << 20   #: ReSTIR PT: choice among a pixel's K candidate paths
    SPATIAL_REUSE = 1 << 21     #: ReSTIR PT spatial reuse, + the round index (< 2^20)
    TEMPORAL_REUSE = 1 << 22    #: ReSTIR PT temporal reuse
    APERTURE = 1 << 23          #: thin-lens aperture sample of a primary ray: ``key(p, APERTURE + sample)``,
                                #: slots ``CAMERA_X``, ``CAMERA_Y`` of vertex 0 (its own stream: a path's
                                #: 16 slots of vertex 0 are all taken, and perspective renders stay as they were)
    REFERENCE_FRAME = 1 << 30   #: frame keys of ``render_reference`` passes: 2^30 + pass index
    DI_SEED_OFFSET = 1 << 31    #: seed offset of ReSTIR DI's direct light beside the path reuse


def mix32(x: torch.Tensor | int) -> torch.Tensor | int:
    """Bijective 32-bit hash with low bias ("lowbias32", C. Wellons 2018: xor-shift / multiply rounds).

    ``x``: int64 tensor holding uint32 values, or a host integer (the same bits, no tensor op). Tensor
    products may wrap past 2^63; only the low 32 bits are kept, which two's-complement wrapping leaves exact.
    """
    x = x & _MASK
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _MASK
    return x ^ (x >> 16)


def hash_uniform(*keys: torch.Tensor | int) -> torch.Tensor:
    """Uniform float32 in [0, 1) from a tuple of integer keys (tensors broadcast together).

    Keys are folded one at a time, ``h = mix32(h ^ key)``; the result keeps 24 bits so it is exact in
    float32 and strictly below 1.
    """
    h = None
    for k in keys:
        k = k & _MASK if isinstance(k, torch.Tensor) else int(k) & _MASK
        h = mix32(torch.as_tensor(k, dtype=torch.int64) if h is None else (h ^ k))
    return (h >> 8).to(torch.float32) * (1.0 / (1 << 24))


class Sampler:
    """Replayable per-pixel random numbers for one frame.

    Args:
        seed: base seed of the run.
        frame: frame index in the sequence.
        band_seeds: optional seeds of the replica bands (``RenderConfig.replica_seeds``): pixel
            ``p`` of band ``r = p // band_pixels`` then draws exactly the numbers that pixel
            ``p mod band_pixels`` of a single render with seed ``band_seeds[r]`` draws, so a replica
            is bit for bit that render (None: one seed, bands keyed by their pixel index).
        band_pixels: pixels of one band (width x view height); required with ``band_seeds``.

    ``sampler.get(pixel, sample, bounce, dim, n)`` returns (N, n) uniforms for the ``n`` consecutive
    dimension slots starting at ``dim`` of vertex ``bounce``. ``pixel`` (N,) int64 is the linear pixel
    index, ``sample`` an int or (N,) tensor with the sample index inside the pixel.
    """

    def __init__(self, seed: int, frame: int, band_seeds: list[int] | None = None, band_pixels: int | None = None):
        self.seed = int(seed)
        self.frame = int(frame)
        self.band_seeds = None if band_seeds is None else [int(b) for b in band_seeds]
        self.band_pixels = None if band_pixels is None else int(band_pixels)
        # Fold the (seed, frame) prefix once on the host.
        self._prefix = self._fold(self.seed, self.frame)
        self._band_prefix = None
        if self.band_seeds is not None:
            if self.band_pixels is None or self.band_pixels <= 0:
                raise ValueError("Sampler: band_seeds need band_pixels > 0")
            self._band_prefix = torch.tensor([self._fold(b, self.frame) for b in self.band_seeds], dtype=torch.int64)

    @staticmethod
    def _fold(seed: int, frame: int) -> int:
        # On host integers: no tensor ops or int() reads for two scalars (a Sampler is made several times a frame).
        return mix32(mix32(seed & _MASK) ^ (frame & _MASK))

    def with_seed_offset(self, offset: int) -> "Sampler":
        """The sampler of the same frame with every seed (the bands' too) moved by ``offset``: an
        independent stream family, e.g. ReSTIR DI's beside the path reuse."""
        bands = None if self.band_seeds is None else [b + int(offset) for b in self.band_seeds]
        return Sampler(self.seed + int(offset), self.frame, bands, self.band_pixels)

    def key(self, pixel: torch.Tensor, sample) -> torch.Tensor:
        """(N,) int64 stream key of (pixel, sample) in this frame; pass it to :meth:`uniform`.

        Integrators compute it once per path and carry it along (cheaper than re-hashing the
        pixel for every dimension).
        """
        s = sample if isinstance(sample, int) else sample.to(torch.int64)
        pixel = pixel.to(torch.int64)
        if self._band_prefix is None:
            return mix32(mix32(pixel ^ self._prefix) ^ s)
        # (N,) or any shape: the band's prefix gathered per pixel (the device copy is cached)
        if self._band_prefix.device != pixel.device:
            self._band_prefix = self._band_prefix.to(pixel.device)
        prefix = self._band_prefix[pixel // self.band_pixels]
        return mix32(mix32((pixel % self.band_pixels) ^ prefix) ^ s)

    @staticmethod
    def uniform(key: torch.Tensor, bounce, dim: int, n: int = 1) -> torch.Tensor:
        """(N, n) uniforms of dimension slots ``dim .. dim + n - 1`` of vertex ``bounce`` for stream ``key``."""
        if isinstance(bounce, int):
            # All n slots in one (N, n) hash: one op chain instead of n chains and a stack.
            slot = bounce * int(Dim.STRIDE) + int(dim)
            slots = torch.arange(slot, slot + n, dtype=torch.int64, device=key.device) & _MASK
            h = mix32(key.unsqueeze(-1) ^ slots)
            return (h >> 8).to(torch.float32) * (1.0 / (1 << 24))
        slot = bounce.to(torch.int64) * int(Dim.STRIDE) + int(dim)
        cols = []
        for i in range(n):
            h = mix32(key ^ ((slot + i) & _MASK))
            cols.append((h >> 8).to(torch.float32) * (1.0 / (1 << 24)))
        return torch.stack(cols, dim=-1)

    def get(self, pixel: torch.Tensor, sample, bounce, dim: int, n: int = 1) -> torch.Tensor:
        return self.uniform(self.key(pixel, sample), bounce, dim, n)
