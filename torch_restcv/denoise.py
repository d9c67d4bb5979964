"""Denoisers for rendered frames: Intel Open Image Denoise, and a tiny torch CNN trained on the fly.

    import torch_restcv as trc
    frame = trc.Renderer(scene, cfg).render_frame()
    clean = trc.denoise.oidn(frame)                  # colour + albedo + normal, (H, W, 3) on frame's device

    model, losses = trc.denoise.train_tiny_denoiser(scene, cfg, steps=200)   # frames rendered on the fly
    clean = model(trc.denoise.frame_features(frame))[0].permute(1, 2, 0)

:func:`oidn` needs ``pip install torch_restcv[denoise]`` (pyoidn). The CNN path is plain torch: frame
tensors are stacked into network inputs on the renderer's device, with no host copy.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

__all__ = ["oidn", "frame_features", "TinyDenoiser", "train_tiny_denoiser", "log_l1"]

FEATURES = 10
"""Channels of :func:`frame_features`: log colour (3), albedo (3), normal (3), normalised depth (1)."""


def _parts(frame_or_color, albedo, normal):
    color = getattr(frame_or_color, "color", frame_or_color)
    aovs = getattr(frame_or_color, "aovs", {}) or {}
    albedo = aovs.get("albedo") if albedo is None else albedo
    normal = aovs.get("normal") if normal is None else normal
    if not isinstance(color, torch.Tensor) or color.dim() != 3 or color.shape[-1] != 3:
        raise ValueError(f"denoise: expected a Frame or a colour tensor (H, W, 3), got {getattr(color, 'shape', type(color))}")
    for name, a in (("albedo", albedo), ("normal", normal)):
        if a is not None and tuple(a.shape) != tuple(color.shape):
            raise ValueError(f"denoise: {name} must have the colour's shape {tuple(color.shape)}, got {tuple(a.shape)}")
    return color, albedo, normal


def oidn(frame_or_color, albedo: torch.Tensor | None = None, normal: torch.Tensor | None = None, *,
         quality: str = "high", clean_aux: bool = True) -> torch.Tensor:
    """Denoise with Intel Open Image Denoise (the RT filter, HDR), using albedo and normal when present.

    Args:
        frame_or_color: a :class:`~torch_restcv.render.Frame` (its ``color`` and ``albedo`` /
            ``normal`` AOVs) or a colour tensor (H, W, 3).
        albedo, normal: (H, W, 3) overrides of the frame's buffers (None: the frame's, or none).
        quality: ``high``, ``balanced``, ``fast`` or ``default``.
        clean_aux: the auxiliary buffers are noise-free (true for our pixel-centre V-buffer).

    Returns:
        (H, W, 3) float32 denoised radiance on the input's device (pyoidn runs on that device:
        CPU, or CUDA with a CUDA build of OIDN).

    Shape:
        colour, albedo, normal: (H, W, 3) -> (H, W, 3).
    """
    try:
        import pyoidn
    except ImportError:
        raise ImportError("trc.denoise.oidn needs pyoidn: pip install torch_restcv[denoise]") from None
    color, albedo, normal = _parts(frame_or_color, albedo, normal)
    # OIDN wants non-negative finite HDR colour, albedo in [0, 1] and normals in [-1, 1].
    c = torch.nan_to_num(color.float(), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0).contiguous()
    a = None if albedo is None else torch.nan_to_num(albedo.float()).clamp(0, 1).contiguous()
    n = None if normal is None else torch.nan_to_num(normal.float()).clamp(-1, 1).contiguous()
    if n is not None and a is None:
        n = None   # OIDN accepts a normal buffer only together with an albedo buffer
    return pyoidn.denoise(c, a, n, hdr=True, clean_aux=clean_aux and a is not None, quality=quality)


def frame_features(frame_or_color, albedo: torch.Tensor | None = None, normal: torch.Tensor | None = None,
                   depth: torch.Tensor | None = None) -> torch.Tensor:
    """Network input (1, 10, H, W) from a frame, on its device (torch ops only, no host copy).

    Channels: log(1 + colour) (3), albedo (3), normal * 0.5 + 0.5 (3), depth / max depth (1).
    Missing buffers are zeros.
    """
    color, albedo, normal = _parts(frame_or_color, albedo, normal)
    aovs = getattr(frame_or_color, "aovs", {}) or {}
    depth = aovs.get("depth") if depth is None else depth
    zeros = torch.zeros_like(color)
    d = torch.zeros_like(color[..., :1]) if depth is None else depth.reshape(*color.shape[:2], 1).to(color.dtype)
    d = d / d.amax().clamp_min(torch.finfo(d.dtype).tiny)
    x = torch.cat([torch.log1p(color.clamp_min(0)), zeros if albedo is None else albedo,
                   zeros if normal is None else normal * 0.5 + 0.5, d], dim=-1)
    return x.permute(2, 0, 1).unsqueeze(0)


class TinyDenoiser(nn.Module):
    """A small residual CNN: log-colour in, log-colour correction out.

    ``forward(x)`` with x (B, 10, H, W) from :func:`frame_features` returns linear radiance
    (B, 3, H, W) = expm1(log colour + net(x)). The last layer starts at zero, so an untrained
    model is the identity on the colour.

    Args:
        width: channels of the hidden layers.  depth: hidden 3x3 conv layers.
    """

    def __init__(self, width: int = 16, depth: int = 3):
        super().__init__()
        layers, c = [], FEATURES
        for _ in range(depth):
            layers += [nn.Conv2d(c, width, 3, padding=1), nn.ReLU()]
            c = width
        self.body = nn.Sequential(*layers)
        self.head = nn.Conv2d(c, 3, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != FEATURES:
            raise ValueError(f"TinyDenoiser: expected input (B, {FEATURES}, H, W), got {tuple(x.shape)}")
        return torch.expm1(x[:, :3] + self.head(self.body(x))).clamp_min(0)


def log_l1(pred: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean |log(1 + pred) - log(1 + ref)|: an L1 loss that HDR highlights do not dominate."""
    return (torch.log1p(pred.clamp_min(0)) - torch.log1p(ref.clamp_min(0))).abs().mean()


def train_tiny_denoiser(scene, cfg, steps: int = 100, reference_spp: int = 256, lr: float = 3e-3, seed: int = 0,
                        model: TinyDenoiser | None = None, on_step: Callable[[int, torch.Tensor], None] | None = None,
                        reference: torch.Tensor | None = None):
    """Train a :class:`TinyDenoiser` on frames rendered on the fly.

    Every step renders the next frame of a ``cfg`` sequence (fresh noise each frame) and regresses
    the reference (``reference`` (H, W, 3), or ``trc.render_reference`` with ``reference_spp``, rendered
    once). Frames, features,
    model and loss all stay on ``cfg.device``.

    Returns:
        (model, losses): the trained model and the (steps,) tensor of per-step losses (detached,
        on the device; one host transfer at the end would be ``losses.tolist()``).
    """
    from .render import Renderer, render_reference

    torch.manual_seed(seed)
    renderer = Renderer(scene, cfg)
    dev = renderer.device
    if reference is None:
        reference = render_reference(scene, cfg, spp=reference_spp).color
    ref = reference.to(dev).permute(2, 0, 1).unsqueeze(0)
    model = (model or TinyDenoiser()).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = torch.zeros(steps, device=dev)
    for step in range(steps):
        frame = renderer.render_frame()
        loss = log_l1(model(frame_features(frame)), ref)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses[step] = loss.detach()
        if on_step is not None:
            on_step(step, loss.detach())
    return model, losses
