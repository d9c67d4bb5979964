"""Image error metrics against a reference. Inputs (H, W, 3) tensors or arrays, linear radiance."""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["mse", "relmse", "psnr"]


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
