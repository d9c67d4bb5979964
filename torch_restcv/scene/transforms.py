"""4x4 affine transforms with Mitsuba 3's semantics (``translate``, ``rotate``, ``scale``, ``look_at``).

All functions return (4, 4) float64 numpy arrays; compose them with ``@`` (rightmost applies first),
exactly like ``mi.ScalarTransform4f``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["translate", "rotate", "scale", "look_at", "transform_points", "transform_normals"]


def translate(v) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = np.asarray(v, dtype=np.float64).reshape(3)
    return m


def scale(v) -> np.ndarray:
    v = np.broadcast_to(np.asarray(v, dtype=np.float64).reshape(-1), (3,))
    return np.diag([v[0], v[1], v[2], 1.0])


def rotate(axis, angle_deg: float) -> np.ndarray:
    """Rotation by ``angle_deg`` degrees about ``axis`` (right-handed, Rodrigues' formula)."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    n = np.linalg.norm(a)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"rotate: axis must be a non-zero finite 3-vector, got {axis!r}")
    a = a / n
    t = np.deg2rad(angle_deg)
    c, s = np.cos(t), np.sin(t)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = c * np.eye(3) + s * k + (1 - c) * np.outer(a, a)
    return m


def look_at(origin, target, up) -> np.ndarray:
    """Camera-to-world matrix: local +Z towards ``target``, local +X = left (Mitsuba's convention)."""
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(target, dtype=np.float64).reshape(3) - o
    if np.linalg.norm(d) == 0:
        raise ValueError("look_at: origin and target coincide")
    d /= np.linalg.norm(d)
    left = np.cross(np.asarray(up, dtype=np.float64).reshape(3), d)
    if np.linalg.norm(left) < 1e-12:
        raise ValueError("look_at: up is parallel to the viewing direction")
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, o
    return m


def transform_points(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply the affine ``m`` (4, 4) to points ``p`` (..., 3)."""
    return p @ m[:3, :3].T + m[:3, 3]


def transform_normals(m: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Apply the inverse transpose of ``m`` to normals ``n`` (..., 3) and renormalise."""
    inv_t = np.linalg.inv(m[:3, :3]).T
    out = n @ inv_t.T
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-30)
