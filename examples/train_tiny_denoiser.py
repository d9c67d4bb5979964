"""Train a tiny CNN denoiser on Cornell-box frames rendered on the fly (torch_restcv.denoise).

    python examples/train_tiny_denoiser.py --steps 200 --res 64 [--device cuda] [--out out/tiny_denoiser]

Every step renders a fresh 1-spp path-traced frame; colour, albedo, normal and depth go into the
network as tensors on the render device (no host copies). The reference is rendered once. At the
end the script prints the loss curve, compares the model with OIDN on a held-out frame (when pyoidn
is installed), and writes noisy / denoised / reference EXRs to --out.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

import torch_restcv as trc
from torch_restcv import denoise
from torch_restcv.metrics import relmse


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--variant", default="diffuse", choices=["diffuse", "glossy", "plastic"])
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--reference-spp", type=int, default=512)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="out/tiny_denoiser")
    a = p.parse_args()

    scene = trc.scenes.cornell_box(a.variant, width=a.res, height=a.res, device=a.device)
    cfg = trc.RenderConfig(width=a.res, height=a.res, spp=1, max_depth=a.max_depth, seed=0, device=a.device)
    model, losses = denoise.train_tiny_denoiser(
        scene, cfg, steps=a.steps, reference_spp=a.reference_spp, lr=a.lr,
        on_step=lambda i, loss: print(f"step {i:4d}  log-L1 {float(loss):.5f}") if i % 20 == 0 else None)
    curve = losses.tolist()   # the one host transfer of the run
    k = max(1, len(curve) // 10)
    print(f"loss: first {k} steps {sum(curve[:k]) / k:.5f} -> last {k} steps {sum(curve[-k:]) / k:.5f}")

    held = trc.Renderer(scene, cfg.model_copy(update={"seed": 12345})).render_frame()
    ref = trc.render_reference(scene, cfg, spp=a.reference_spp)
    with torch.no_grad():
        out = model(denoise.frame_features(held))[0].permute(1, 2, 0)
    print(f"held-out relMSE: noisy {relmse(held.color, ref.color):.4f}, tiny CNN {relmse(out, ref.color):.4f}", end="")
    try:
        print(f", OIDN {relmse(denoise.oidn(held), ref.color):.4f}")
    except ImportError:
        print(" (OIDN: pip install torch_restcv[denoise])")
    from torch_restcv.io import write_exr

    d = Path(a.out)
    write_exr(d / "held_out.exr", {"color": out, "noisy": held.color, "reference": ref.color, **held.aovs})
    torch.save(model.state_dict(), d / "tiny_denoiser.pt")
    print(f"-> {d / 'held_out.exr'}, {d / 'tiny_denoiser.pt'}")


if __name__ == "__main__":
    main()
