"""Screen-space plumbing of reuse: neighbour patterns, reprojection and geometric rejection.

All functions are batched over pixels (linear index ``i = y * width + x``) and deterministic given
their random inputs.
"""
from __future__ import annotations

import math
from functools import lru_cache

import torch

from ...scene.camera import project_to_film
from ...vecmath import dot

__all__ = ["disk_offsets", "spatial_neighbors", "reproject", "similar", "center_weight"]

PLASTIC = 1.32471795724474602596  # the plastic number, root of x^3 = x + 1 (R2 sequence)


@lru_cache(maxsize=4)
def _disk_table(n: int) -> torch.Tensor:
    a1, a2 = 1.0 / PLASTIC, 1.0 / (PLASTIC * PLASTIC)
    pts = []
    i = 0
    while len(pts) < n:
        x = 2.0 * ((0.5 + a1 * i) % 1.0) - 1.0
        y = 2.0 * ((0.5 + a2 * i) % 1.0) - 1.0
        i += 1
        if x * x + y * y <= 1.0:
            pts.append((x, y))
    return torch.tensor(pts, dtype=torch.float32)


def disk_offsets(n: int = 8192, device="cpu") -> torch.Tensor:
    """(n, 2) low-discrepancy points in the unit disk: the R2 (plastic-number) sequence in [-1, 1]^2
    with the points outside the disk rejected (the release's 8192-entry neighbour offset table)."""
    return _disk_table(int(n)).to(device)


def spatial_neighbors(width: int, height: int, u_start: torch.Tensor, count: int, radius: float,
                      table: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbour pixels of every pixel: ``count`` consecutive entries of ``table`` from a random start.

    Args:
        u_start: (N,) uniforms, one per pixel (N = width * height), choosing the start index.
        count: neighbours per pixel (K).  radius: gather radius in pixels.
        table: (T, 2) offsets in the unit disk (:func:`disk_offsets`).

    Returns:
        ``(j (K, N) int64 neighbour pixel, ok (K, N) bool)``; ``ok`` is False off screen and where the
        rounded offset is (0, 0) (the pixel itself).
    """
    n = u_start.shape[0]
    dev = u_start.device
    T = table.shape[0]
    start = (u_start * T).to(torch.int64).clamp_(0, T - 1)
    k = torch.arange(count, device=dev, dtype=torch.int64)
    off = table.to(dev)[(start[None, :] + k[:, None]) % T]            # (K, N, 2)
    d = torch.round(off * float(radius)).to(torch.int64)
    pix = torch.arange(n, device=dev, dtype=torch.int64)
    x = (pix % width)[None, :] + d[..., 0]
    y = (pix // width)[None, :] + d[..., 1]
    ok = (x >= 0) & (x < width) & (y >= 0) & (y < height) & ((d[..., 0] != 0) | (d[..., 1] != 0))
    j = torch.where(ok, y * width + x, pix[None, :].expand(count, n))
    return j, ok


def reproject(prev_camera, p: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel of the previous frame that saw world points ``p`` (N, 3): ``(index (N,), on_screen (N,))``.

    The point is projected with the previous camera (the motion of the primary hit) and the pixel
    containing the projection is taken (no jitter).
    """
    xy, front = project_to_film(prev_camera, p, width, height)
    fx, fy = torch.floor(xy[:, 0]), torch.floor(xy[:, 1])
    ok = front & torch.isfinite(xy).all(-1) & (fx >= 0) & (fx < width) & (fy >= 0) & (fy < height)
    x = torch.where(ok, fx, torch.zeros_like(fx)).to(torch.int64)
    y = torch.where(ok, fy, torch.zeros_like(fy)).to(torch.int64)
    return y * width + x, ok


def similar(ns_a: torch.Tensor, depth_a: torch.Tensor, ns_b: torch.Tensor, depth_b: torch.Tensor,
            normal_threshold: float = 0.5, depth_threshold: float = 0.1) -> torch.Tensor:
    """Geometric similarity test of reuse (``isValidGeometry``): ``n_a . n_b >= 0.5`` and
    ``|d_a - d_b| < 0.1 d_a``, with d the distance to the *current* camera. (N,) bool."""
    return (dot(ns_a, ns_b) >= normal_threshold) & ((depth_a - depth_b).abs() < depth_threshold * depth_a)


def center_weight(neighbors: int, rejection: float = 0.8) -> float:
    """Centre weight c of the spatial CV merge, supplement eq. (7) with N = neighbours * 0.8:
    ``c = (sqrt(1 + 6N + N^2) - N + 1) / 2`` (1.70 for 5 neighbours, 1.6 for 3)."""
    n = max(float(neighbors) * rejection, 0.0)
    return 0.5 * (math.sqrt(1.0 + 6.0 * n + n * n) - n + 1.0)
