"""Perspective camera: primary rays and projection back to the film (for motion vectors).

Film coordinates ``(x, y)`` are in pixels, x to the right and y down, with pixel (i, j) covering
[i, i+1) x [j, j+1). Camera space is Mitsuba's: +Z forward, +Y up, +X *left*.
"""
from __future__ import annotations

import math

import torch

from .scene import Camera

__all__ = ["tan_half_fov", "film_position", "generate_rays", "project_to_film"]


def film_position(pixel: torch.Tensor, width: int, height: int, offset=0.5) -> torch.Tensor:
    """(N, 2) film positions of linear pixel indices ``pixel`` (N,) int64, ``i = y * width + x``.

    ``offset``: a float (0.5: the pixel centres) or (N, 2) sub-pixel positions in [0, 1)^2. Rows
    past ``height`` are replica bands of the same view (``RenderConfig.replicas``): row y maps to
    y mod height.
    """
    x = (pixel % width).to(torch.float32)
    y = ((pixel // width) % height).to(torch.float32)
    return torch.stack([x, y], dim=-1) + offset


def tan_half_fov(camera: Camera, width: int, height: int) -> tuple[float, float]:
    """tan of the half field of view along camera x and y, following ``fov_axis`` like Mitsuba."""
    aspect = width / height
    axis = camera.fov_axis
    if axis == "smaller":
        axis = "y" if aspect > 1 else "x"
    elif axis == "larger":
        axis = "x" if aspect > 1 else "y"
    t = math.tan(math.radians(camera.fov) * 0.5)
    if axis == "x":
        return t, t / aspect
    if axis == "y":
        return t * aspect, t
    if axis == "diagonal":
        diag = math.hypot(width, height)
        return t * width / diag, t * height / diag
    raise ValueError(f"camera: fov_axis must be x, y, diagonal, smaller or larger, got {camera.fov_axis!r}")


def generate_rays(camera: Camera, film_xy: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space rays through film positions.

    Args:
        film_xy: (N, 2) film positions in pixels (pixel centres are ``i + 0.5``).

    Returns:
        origins (N, 3) on the near plane and unit directions (N, 3), float32, on ``film_xy``'s device.
    """
    tx, ty = tan_half_fov(camera, width, height)
    sx = film_xy[:, 0] / width
    sy = film_xy[:, 1] / height
    local = torch.stack([(1.0 - 2.0 * sx) * tx, (1.0 - 2.0 * sy) * ty, torch.ones_like(sx)], dim=-1)
    m = camera.to_world.to(film_xy.device, torch.float64)
    d = (local.to(torch.float64) @ m[:3, :3].T)
    norm = torch.linalg.norm(d, dim=-1, keepdim=True)
    d = d / norm
    # Start on the near plane (Mitsuba: o + d * near_clip / cos(angle to the optical axis)); the
    # local direction has z = 1, so that distance is near_clip * |local|.
    o = m[:3, 3] + d * (camera.near_clip * torch.linalg.norm(local.to(torch.float64), dim=-1, keepdim=True))
    return o.to(torch.float32).contiguous(), d.to(torch.float32)


def project_to_film(camera: Camera, p: torch.Tensor, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Film position (N, 2) in pixels of world points ``p`` (N, 3), and (N,) bool "in front of the camera"."""
    tx, ty = tan_half_fov(camera, width, height)
    m = camera.to_world.to(p.device, torch.float64)
    inv = torch.linalg.inv(m)
    q = p.to(torch.float64) @ inv[:3, :3].T + inv[:3, 3]
    z = q[:, 2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    sx = (1.0 - q[:, 0] / (zs * tx)) * 0.5
    sy = (1.0 - q[:, 1] / (zs * ty)) * 0.5
    xy = torch.stack([sx * width, sy * height], dim=-1).to(torch.float32)
    return xy, front
