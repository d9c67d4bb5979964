"""Deterministic side-by-side queries of Mitsuba 3 (``scalar_rgb``) and torch_restcv, for the tests
that check a loaded scene construct against Mitsuba's own plugin.

    f_mi, pdf_mi = mitsuba_bsdf_eval_pdf(mi, mi_scene.shapes()[0].bsdf(), wo, wi, uv)
    f, pdf = our_bsdf_eval_pdf(scene, 0, wo, wi, uv)

Directions are in the local shading frame (normal +z, Mitsuba's ``si.wi`` is our ``wo``); everything is
float64 numpy, one Mitsuba call per query (scalar variant), so keep the batches small (tens to hundreds).
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["mitsuba_si", "mitsuba_bsdf_eval_pdf", "our_bsdf_eval_pdf", "random_direction_pairs"]


def mitsuba_si(mi, wo, uv=(0.0, 0.0)):
    """A Mitsuba surface interaction with the identity shading frame, ``si.wi = wo`` and ``si.uv = uv``."""
    si = mi.SurfaceInteraction3f()
    si.sh_frame = mi.Frame3f([0, 0, 1])
    si.n = [0, 0, 1]
    si.wi = mi.Vector3f(*np.asarray(wo, dtype=np.float64))
    si.uv = mi.Point2f(*np.asarray(uv, dtype=np.float64))
    return si


def mitsuba_bsdf_eval_pdf(mi, bsdf, wo: np.ndarray, wi: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba's ``bsdf.eval`` (n, 3) and ``bsdf.pdf`` (n,) for (n, 3) ``wo`` / ``wi`` at (n, 2) ``uv``."""
    ctx = mi.BSDFContext()
    n = wo.shape[0]
    f, pdf = np.zeros((n, 3)), np.zeros(n)
    for j in range(n):
        si = mitsuba_si(mi, wo[j], uv[j])
        f[j] = np.array(bsdf.eval(ctx, si, mi.Vector3f(*wi[j])))
        pdf[j] = bsdf.pdf(ctx, si, mi.Vector3f(*wi[j]))
    return f, pdf


def our_bsdf_eval_pdf(scene, material: int, wo: np.ndarray, wi: np.ndarray,
                      uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Our eval (n, 3) and pdf (n,) of ``scene.materials[material]`` (float64), as :func:`mitsuba_bsdf_eval_pdf`."""
    from ..materials import MaterialTable

    table = MaterialTable(scene.materials, names=scene.material_names, dtype=torch.float64)
    n = wo.shape[0]
    b = table.gather(torch.full((n,), material, dtype=torch.int64), torch.from_numpy(np.asarray(uv, np.float64)))
    f, pdf = b.eval_pdf(torch.from_numpy(np.asarray(wo, np.float64)), torch.from_numpy(np.asarray(wi, np.float64)))
    return f.numpy(), pdf.numpy()


def random_direction_pairs(rng: np.random.Generator, n: int, both_sides: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) unit ``wo`` and ``wi``: uniform on the sphere (``both_sides``) or on the upper hemisphere,
    ``wi`` on ``wo``'s side for 80 % of the pairs (where reflection lobes are non-zero)."""
    def unit(v):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    wo, wi = unit(rng.normal(size=(n, 3))), unit(rng.normal(size=(n, 3)))
    if not both_sides:
        wo[:, 2] = np.abs(wo[:, 2])
    same = rng.random(n) < 0.8
    wi[:, 2] = np.where(same, np.abs(wi[:, 2]) * np.sign(wo[:, 2]), wi[:, 2])
    return wo, wi
