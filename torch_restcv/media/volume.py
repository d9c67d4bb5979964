"""Volumes: the spatially varying quantities of a medium (Mitsuba's ``constvolume`` and ``gridvolume``).

A volume maps world points to RGB values. Both kinds have Mitsuba's ``to_world`` (the volume's unit
cube [0, 1]^3 in world space) and ``bbox`` (the world bounding box of that cube: a heterogeneous
medium exists only inside its ``sigma_t``'s box, as Mitsuba's ``intersect_aabb``).

``gridvolume`` lookups follow Dr.Jit's ``Texture3f`` with ``wrap_mode = clamp``, which Mitsuba uses:
with the local point u in [0, 1]^3 and a resolution R per axis,

* ``trilinear``: x = u R - 1/2, i = floor(x), f = x - i, the 8 cells i + {0, 1} clamped to
  [0, R - 1], weighted by (1 - f) / f per axis (cell centres at (i + 1/2) / R);
* ``nearest``: the cell floor(u R), clamped.

One-channel grids are grey (the value in all three channels), as Mitsuba's RGB variants read them.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["ConstVolume", "GridVolume", "unit_cube_bbox"]


def unit_cube_bbox(to_world: np.ndarray) -> np.ndarray:
    """(2, 3) world bounding box of the unit cube under the affine ``to_world`` (4, 4)."""
    corners = np.array([[x, y, z, 1.0] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
    w = corners @ np.asarray(to_world, np.float64).T
    return np.stack([w[:, :3].min(0), w[:, :3].max(0)])


class ConstVolume:
    """A constant RGB ``value`` (3,) everywhere; ``bbox``: its unit cube in world space (Mitsuba's)."""

    kind = "constvolume"

    def __init__(self, value, to_world: np.ndarray | None = None, device="cpu"):
        self.value = torch.as_tensor(np.asarray(value, np.float32).reshape(3), device=device)
        self.to_world = np.eye(4) if to_world is None else np.asarray(to_world, np.float64)
        self.bbox = unit_cube_bbox(self.to_world)
        self._max = float(self.value.max())

    def to(self, device) -> "ConstVolume":
        return ConstVolume(self.value.cpu().numpy(), self.to_world, device)

    def max(self) -> float:
        """Largest value over channels (Mitsuba's ``Volume::max``)."""
        return self._max

    def eval(self, p: torch.Tensor) -> torch.Tensor:
        """(N, 3) values at world points ``p`` (N, 3)."""
        return self.value.to(p.dtype).expand(p.shape[0], 3)


class GridVolume:
    """A voxel grid ``data`` (Z, Y, X, C), C in {1, 3}, looked up as Mitsuba's ``gridvolume``.

    Args:
        data: the grid, C order ``[z, y, x, channel]`` (as in the ``.vol`` file).
        to_world: (4, 4) map of the unit cube onto world space (with ``use_grid_bbox`` the loader has
            already folded the file's box into it).
        filter_type: ``trilinear`` or ``nearest``.
    """

    kind = "gridvolume"

    def __init__(self, data, to_world: np.ndarray | None = None, filter_type: str = "trilinear", device="cpu"):
        d = torch.as_tensor(np.asarray(data, np.float32), device=device)
        if d.dim() == 3:
            d = d.unsqueeze(-1)
        if d.shape[-1] == 1:
            d = d.expand(*d.shape[:3], 3)
        self.data = d.contiguous()                      # (Z, Y, X, 3)
        self.to_world = np.eye(4) if to_world is None else np.asarray(to_world, np.float64)
        self.to_local = torch.as_tensor(np.linalg.inv(self.to_world), dtype=torch.float32, device=device)
        self.filter_type = filter_type
        self.bbox = unit_cube_bbox(self.to_world)
        self._max = float(self.data.max()) if self.data.numel() else 0.0
        z, y, x = self.data.shape[:3]
        self._res = torch.tensor([x, y, z], device=device, dtype=torch.int64)
        self._flat = self.data.reshape(-1, 3)

    def to(self, device) -> "GridVolume":
        return GridVolume(self.data.cpu().numpy(), self.to_world, self.filter_type, device)

    def max(self) -> float:
        """Largest value over voxels and channels (Mitsuba's ``Volume::max``, the majorant's source)."""
        return self._max

    def local(self, p: torch.Tensor) -> torch.Tensor:
        """(N, 3) unit-cube coordinates of world points ``p`` (N, 3)."""
        m = self.to_local.to(p.dtype)
        return p @ m[:3, :3].T + m[:3, 3]

    def _fetch(self, ijk: torch.Tensor) -> torch.Tensor:
        """(N, 3) cells at integer (x, y, z) indices ``ijk`` (N, 3), clamped to the grid."""
        r = self._res
        c = torch.minimum(torch.clamp(ijk, min=0), r - 1)
        flat = (c[:, 2] * r[1] + c[:, 1]) * r[0] + c[:, 0]
        return self._flat.index_select(0, flat)

    def eval(self, p: torch.Tensor) -> torch.Tensor:
        """(N, 3) values at world points ``p`` (N, 3)."""
        u = self.local(p)
        res = self._res.to(p.dtype)
        if self.filter_type == "nearest":
            return self._fetch(torch.floor(u * res).to(torch.int64)).to(p.dtype)
        x = u * res - 0.5
        i0 = torch.floor(x)
        f = x - i0
        i0 = i0.to(torch.int64)
        out = torch.zeros(p.shape[0], 3, dtype=p.dtype, device=p.device)
        for dz in (0, 1):
            wz = f[:, 2] if dz else 1.0 - f[:, 2]
            for dy in (0, 1):
                wy = f[:, 1] if dy else 1.0 - f[:, 1]
                for dx in (0, 1):
                    wx = f[:, 0] if dx else 1.0 - f[:, 0]
                    off = torch.tensor([dx, dy, dz], device=p.device, dtype=torch.int64)
                    out = out + (wx * wy * wz).unsqueeze(-1) * self._fetch(i0 + off).to(p.dtype)
        return out
