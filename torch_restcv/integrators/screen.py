"""Screen-space reuse, shared by ReSTIR DI, ReSTIR PT and the control variates.

One home for what every spatio-temporal reuse pass does around its reservoirs (docs/algorithm.md 2.2,
2.3, 5): which pixels it reuses from (:func:`disk_offsets`, :func:`spatial_neighbors`,
:func:`reproject`), which of them it rejects (:func:`similar`), and the MIS weights it merges them
with (:func:`pairwise_canonical_weight`, :func:`pairwise_neighbor_weight`, :func:`talbot_weights`).
The centre weight of the spatial CV merge is ``cv.center_weight_closed_form`` (with the variance
recursion it is the fixed point of).

All functions are batched over pixels (linear index ``i = y * width + x``) and deterministic given
their random inputs.

Replicas (``RenderConfig.replicas``): R independent copies of the view are stacked as row bands of
one film, ``height = R * view_height`` rows. Reuse never crosses a band: a neighbour outside the
pixel's band is rejected like one off screen, and a reprojected point lands in the pixel's own band,
so the R estimates share no sample and are independent (each band keeps its own random numbers,
which are keyed by the linear pixel index).

Confidence M is never derived from sampled values here: a merge adds the whole M of every
neighbour that passed :func:`similar` (a test on the V-buffer only), so all M's, and the MIS / CV
weights built on them, are functions of geometry and candidate counts (``cv.py``, "Unbiasedness").
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Optional

import torch

from ..numerics import safe_div
from ..scene.camera import project_to_film
from ..vecmath import dot

__all__ = ["disk_offsets", "spatial_neighbors", "reciprocal_masks", "reproject", "similar", "pairwise_canonical_weight",
           "pairwise_neighbor_weight", "talbot_weights", "PATTERNS"]

PLASTIC = 1.32471795724474602596  # the plastic number, root of x^3 = x + 1 (R2 sequence)

#: Neighbour patterns of :func:`spatial_neighbors` (``PTReuseSettings.pattern``).
PATTERNS = ("disk", "four_connected", "reciprocal")
_FOUR = ((1, 0), (-1, 0), (0, 1), (0, -1))


# ---- Neighbour patterns ------------------------------------------------------------------------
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


def _mask_side(radius: float) -> int:
    """L = 2^ceil(log2(radius)) (at least 2): the reciprocal pattern's masks are (a, b) in [0, L)^2."""
    return 1 << max(1, int(math.ceil(math.log2(max(float(radius), 1.0)))))


def _mask_stride(n: int) -> int:
    """A step coprime with ``n`` near n / golden ratio: consecutive masks are spread over the square
    and the first n are all different."""
    g = max(1, int(round(n * 0.6180339887498949)))
    for d in range(n):
        for c in (g + d, g - d):
            if 0 < c < n and math.gcd(c, n) == 1:
                return c
    return 1


def reciprocal_masks(u_band: torch.Tensor, count: int, radius: float) -> torch.Tensor:
    """(K, R, 2) int64 XOR masks (a, b) of the ``reciprocal`` pattern, slot k of band r.

    ``u_band`` (R,) holds one uniform per replica band (the band's first pixel's ``u_start``). The masks
    are the indices m_k = 1 + (s + k t) mod (L^2 - 1) of the nonzero (a, b) = (m mod L, m div L) in
    [0, L)^2 (L = :func:`_mask_side`), from a random start s and a step t coprime with L^2 - 1: the
    K slots of a frame use K different masks (K < L^2), none of them (0, 0).
    """
    L = _mask_side(radius)
    n = L * L - 1
    start = (u_band * n).to(torch.int64).clamp_(0, n - 1)                       # (R,)
    k = torch.arange(int(count), device=u_band.device, dtype=torch.int64)
    m = 1 + (start[None, :] + k[:, None] * _mask_stride(n)) % n               # (K, R)
    return torch.stack([m % L, m // L], -1)


def spatial_neighbors(width: int, height: int, u_start: torch.Tensor, count: int, radius: float,
                      table: Optional[torch.Tensor] = None, pattern: str = "disk",
                      view_height: Optional[int] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbour pixels of every pixel.

    ``disk``: ``count`` consecutive entries of ``table`` from a random start, scaled by ``radius``
    and rounded (the release's R2 pattern). ``four_connected``: the 4 direct neighbours (``count``,
    ``radius``, ``table`` and ``u_start``'s values unused). ``reciprocal``: slot k pairs pixel (x, y)
    with (x XOR a_k, y' XOR b_k), y' the row within its replica band, for ``count`` nonzero masks
    (a_k, b_k) < 2^ceil(log2(radius)) per axis drawn per band from ``u_start`` of the band's first pixel
    (:func:`reciprocal_masks`). The map is an involution without fixed points, so every slot is a
    matching: j is i's neighbour iff i is j's, and both ``ok`` (screen and band limits are symmetric).
    The offset (x XOR a) - x varies from pixel to pixel, within (-L, L).

    Args:
        u_start: (N,) uniforms, one per pixel (N = width * height), choosing the start index.
        count: neighbours per pixel (K) of the disk pattern.  radius: gather radius in pixels.
        table: (T, 2) offsets in the unit disk (default :func:`disk_offsets`).
        pattern: one of :data:`PATTERNS`.
        view_height: rows of one replica band (None: ``height``, one view); neighbours stay in the
            pixel's band.

    Returns:
        ``(j (K, N) int64 neighbour pixel, ok (K, N) bool)``; ``ok`` is False off screen (off the
        pixel's band) and where the
        rounded offset is (0, 0) (the pixel itself); ``j`` is the pixel itself where not ``ok``.
    """
    n = u_start.shape[0]
    dev = u_start.device
    if pattern == "four_connected":
        d = torch.tensor(_FOUR, dtype=torch.int64, device=dev)[:, None, :].expand(len(_FOUR), n, 2)
    elif pattern == "reciprocal":
        pix = torch.arange(n, device=dev, dtype=torch.int64)
        vh = height if view_height is None else min(int(view_height), height)
        x0, y0 = pix % width, pix // width
        band = y0 // vh
        first = torch.arange(0, n, vh * width, device=dev, dtype=torch.int64)   # each band's first pixel
        mask = reciprocal_masks(u_start[first], count, radius)[:, band]       # (K, N, 2)
        yb = y0 - band * vh                                                   # row within the band
        x = x0[None, :] ^ mask[..., 0]
        y = yb[None, :] ^ mask[..., 1]
        ok = (x < width) & (y < vh)
        y = y + (band * vh)[None, :]
        j = torch.where(ok, y * width + x, pix[None, :].expand(mask.shape[0], n))
        return j, ok
    elif pattern == "disk":
        table = disk_offsets(device=dev) if table is None else table.to(dev)
        T = table.shape[0]
        start = (u_start * T).to(torch.int64).clamp_(0, T - 1)
        k = torch.arange(int(count), device=dev, dtype=torch.int64)
        pick = (start[None, :] + k[:, None]) % T
        off = table.index_select(0, pick.reshape(-1)).reshape(pick.shape + (2,))   # (K, N, 2)
        d = torch.round(off * float(radius)).to(torch.int64)
    else:
        raise ValueError(f"spatial_neighbors: pattern must be one of {PATTERNS}, got {pattern!r}")
    pix = torch.arange(n, device=dev, dtype=torch.int64)
    x = (pix % width)[None, :] + d[..., 0]
    y0 = pix // width
    y = y0[None, :] + d[..., 1]
    if view_height is None or int(view_height) >= height:
        lo, hi = 0, height
    else:   # the first and one-past-last row of each pixel's band, (1, N)
        lo = (y0 - y0 % int(view_height))[None, :]
        hi = lo + int(view_height)
    ok = (x >= 0) & (x < width) & (y >= lo) & (y < hi) & ((d[..., 0] != 0) | (d[..., 1] != 0))
    j = torch.where(ok, y * width + x, pix[None, :].expand(d.shape[0], n))
    return j, ok


# ---- Reprojection and geometric rejection ------------------------------------------------------
def reproject(prev_camera, p: torch.Tensor, width: int, height: int,
              view_height: Optional[int] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel of the previous frame that saw world points ``p`` (N, 3): ``(index (N,), on_screen (N,))``.

    The point is projected with the previous camera (for moving geometry, pass the point's position
    of last frame) and the pixel containing the projection is taken (no jitter). ``index`` is 0
    where not on screen.

    ``p`` holds one point per pixel (N = width x height). With replica bands (``view_height`` <
    ``height``) the projection is onto one view and the index lands in the band of the pixel the
    point belongs to.
    """
    vh = height if view_height is None else min(int(view_height), height)
    xy, front = project_to_film(prev_camera, p, width, vh)
    fx, fy = torch.floor(xy[:, 0]), torch.floor(xy[:, 1])
    ok = front & torch.isfinite(xy).all(-1) & (fx >= 0) & (fx < width) & (fy >= 0) & (fy < vh)
    x = torch.where(ok, fx, torch.zeros_like(fx)).to(torch.int64)
    y = torch.where(ok, fy, torch.zeros_like(fy)).to(torch.int64)
    if vh < height:
        band = torch.arange(p.shape[0], device=p.device, dtype=torch.int64) // (width * vh)
        y = y + band * vh
    return y * width + x, ok


def similar(ns_a: torch.Tensor, depth_a: torch.Tensor, ns_b: torch.Tensor, depth_b: torch.Tensor,
            normal_threshold: float = 0.5, depth_threshold: float = 0.1) -> torch.Tensor:
    """Geometric similarity test of reuse (``isValidGeometry``): ``n_a . n_b >= 0.5`` and
    ``|d_a - d_b| < 0.1 d_a``, with d the distance to the *current* camera. (N,) bool.

    The caller ands in the validity of both hits."""
    return (dot(ns_a, ns_b) >= normal_threshold) & ((depth_a - depth_b).abs() < depth_threshold * depth_a)


# ---- MIS weights -------------------------------------------------------------------------------
def _ratio(num: torch.Tensor, den: torch.Tensor, if_zero: float) -> torch.Tensor:
    """num / den in [0, 1]; ``if_zero`` where den <= 0 or the quotient is not finite."""
    ok = den > 0
    r = num / torch.where(ok, den, torch.ones_like(den))
    r = torch.where(ok & torch.isfinite(r), r, torch.full_like(r, if_zero))
    return r.clamp(0.0, 1.0)


def pairwise_canonical_weight(M_c: torch.Tensor, p_c: torch.Tensor, M_j: torch.Tensor, q_j: torch.Tensor,
                              n: float) -> torch.Tensor:
    """Local canonical weight m̄_ij of the canonical sample y_i against neighbour j (pairwise MIS).

    ``m̄_ij = (M_i p̂_i(y_i) / N) / (M_j q_ij + M_i p̂_i(y_i) / N)`` with q_ij = p̂_j(T_{i→j} y_i) J_{i→j};
    1 when the denominator is 0 (docs/algorithm.md 2.3). ``p_c`` = p̂_i(y_i), ``q_j`` = q_ij, ``n`` = N.
    All (K,) tensors; the result is in [0, 1].
    """
    a = M_c * p_c / n
    return _ratio(a, M_j * q_j + a, 1.0)


def pairwise_neighbor_weight(M_j: torch.Tensor, p_j: torch.Tensor, M_c: torch.Tensor, h_c: torch.Tensor,
                             n: float, jac: Optional[torch.Tensor] = None,
                             valid: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Weight m_j of neighbour j's sample y_j at the canonical pixel i (pairwise MIS).

    ``m_j = (M_j p̂_j(y_j) / J) / (M_j p̂_j(y_j) / J + M_i p̂_i(T_{j→i} y_j) / N)``, 0 when the
    denominator is 0, the value is not finite, or the shift j -> i failed (``valid`` False).
    ``p_j`` = p̂_j(y_j), ``h_c`` = p̂_i(T_{j→i} y_j), ``jac`` = J_{j→i} (None: 1, DI's light points).

    Partition of unity: m_j is the balance heuristic of the two techniques {j, canonical} at the
    point y_j *expressed in j's domain*; :func:`pairwise_canonical_weight` of the same pair is the
    canonical side at y_i. Evaluated at one point x in i's domain (y_i = x, y_j = T_{i→j} x with
    J_{j→i} = 1 / J_{i→j}), ``m̄_ij(x) + m_j(T_{i→j} x) = 1``, so the canonical technique's total
    weight ``(1 + Σ_j m̄_ij) / (N + 1)`` and the neighbours' ``m_j / (N + 1)`` sum to 1 over the
    N + 1 techniques, for any M's (tested in ``tests/test_reservoir.py``).
    """
    a = M_j * p_j
    if jac is not None:
        a = safe_div(a, jac)
    m = _ratio(a, a + M_c * h_c / n, 0.0)
    return m if valid is None else torch.where(valid, m, torch.zeros_like(m))


def talbot_weights(Mp: torch.Tensor) -> torch.Tensor:
    """Generalised balance heuristic (Talbot MIS) over K techniques.

    Args:
        Mp: (N, K) ``M_k p̂_k(x)`` of every technique k, evaluated at the same sample x (a
            technique's p̂ includes the Jacobian of the shift into its domain).

    Returns:
        (N, K) weights ``M_k p̂_k(x) / Σ_l M_l p̂_l(x)``; non-finite or negative entries count as 0,
        rows with an empty sum get 0 (release: an empty Talbot p_sum -> MIS weight 0).
    """
    Mp = torch.where(torch.isfinite(Mp) & (Mp > 0), Mp, torch.zeros_like(Mp))
    s = Mp.sum(-1, keepdim=True)
    ok = s > 0
    return torch.where(ok, Mp / torch.where(ok, s, torch.ones_like(s)), torch.zeros_like(Mp))
