"""Image error metrics against a reference. Inputs (H, W, 3) tensors or arrays, linear radiance.

``mse``, ``relmse`` and ``psnr`` are plain means; ``flip`` is NVIDIA's HDR-FLIP (package
``flip-evaluator``, arrays in, no files); ``ssim`` is kornia's SSIM on the clamped [0, 1] image.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["mse", "relmse", "psnr", "flip", "ssim"]


def _t(x) -> torch.Tensor:
    return x.detach().double().cpu() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x), dtype=torch.float64)


def mse(img, ref) -> float:
    """Mean squared error over pixels and channels."""
    a, b = _t(img), _t(ref)
    return float(((a - b) ** 2).mean())


def relmse(img, ref, eps: float = 1e-2) -> float:
    """Relative MSE, mean of (img - ref)^2 / (ref^2 + eps) (the ReSTIR literature's relMSE)."""
    a, b = _t(img), _t(ref)
    return float((((a - b) ** 2) / (b ** 2 + eps)).mean())


def psnr(img, ref, peak: float = 1.0) -> float:
    """PSNR in dB for images clamped to [0, peak]."""
    a, b = _t(img).clamp(0, peak), _t(ref).clamp(0, peak)
    m = float(((a - b) ** 2).mean())
    return float("inf") if m == 0 else 10.0 * float(np.log10(peak * peak / m))


def _hwc3(x, name: str) -> np.ndarray:
    a = _t(x).float().numpy()
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name}: expected an image of shape (H, W, 3), got {tuple(a.shape)}")
    return a


def flip(img, ref, ppd: float | None = None) -> float:
    """Mean HDR-FLIP error of ``img`` against ``ref`` (0: identical; Andersson et al. 2021).

    HDR-FLIP tone maps both images at a range of exposures chosen from ``ref`` and keeps the worst
    LDR-FLIP per pixel, so it needs non-negative finite input: non-finite values count as 0 and
    negatives (possible in control-variate estimates) are clamped to 0 here.

    Args:
        img, ref: (H, W, 3) linear radiance.
        ppd: pixels per degree of visual angle (default: FLIP's 67, a 0.7 m viewing distance).
    """
    a, b = _hwc3(img, "img"), _hwc3(ref, "ref")
    if a.shape != b.shape:
        raise ValueError(f"flip: img {a.shape} and ref {b.shape} differ in shape")
    import flip_evaluator

    def clean(x):
        return np.ascontiguousarray(np.clip(np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None), dtype=np.float32)

    a, b = clean(a), clean(b)
    params = {} if ppd is None else {"ppd": float(ppd)}
    lum = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    ref_max, img_max = float((b @ lum).max(initial=0.0)), float((a @ lum).max(initial=0.0))
    if ref_max <= 0.0:
        # FLIP picks its exposure range from the reference and aborts the process (a C++ assert,
        # not an exception) on an all-black one: take the range from the test image instead.
        if img_max <= 0.0:
            return 0.0
        start = float(-np.log2(img_max))
        params.update({"startExposure": start, "stopExposure": start + 1.0, "numExposures": 2})
    _, mean, _ = flip_evaluator.evaluate(b, a, "HDR", applyMagma=False, computeMeanError=True, parameters=params)
    return float(mean)


def ssim(img, ref, window: int = 7) -> float:
    """Mean SSIM of the images clamped to [0, 1] (1: identical), kornia's Gaussian-window SSIM."""
    import kornia

    a = _t(img).float().clamp(0, 1).nan_to_num(0.0).permute(2, 0, 1)[None]
    b = _t(ref).float().clamp(0, 1).nan_to_num(0.0).permute(2, 0, 1)[None]
    return float(kornia.metrics.ssim(a, b, window).mean())
