"""Train a tiny CNN denoiser from dataset files (torch_restcv.training_data, torch_restcv.denoise).

    python examples/train_tiny_denoiser.py --steps 200 --res 64 [--device cuda] [--format noisebase]
    python examples/train_tiny_denoiser.py --data out/dataset/cornell_small --method pt   # an existing dataset

Without ``--data`` the script first writes a small dataset with ``torch-restcv dataset``'s Python
API (Cornell box, --paths camera trajectories of --frames frames, 1-spp ``pt``, 512-spp references;
resumable, so a second run reuses it) under --out/data. It then trains on random --crop crops of
every sequence but the last (a ``FrameSequences`` DataLoader: colour, albedo, normal and depth on
--device), holds the last sequence out, prints the loss curve and the held-out relMSE of the noisy
frames, the model and OIDN (when pyoidn is installed), and writes noisy / denoised / reference EXRs.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

from torch_restcv import denoise
from torch_restcv.metrics import relmse
from torch_restcv.training_data import FrameSequences, batch_features


def make_dataset(out: Path, a) -> Path:
    from torch_restcv.dataset import run_dataset

    run_dataset({"scenes": [f"builtin:cornell_box:{a.variant}"],
                 "render": {"width": a.res, "height": a.res, "max_depth": a.max_depth, "device": a.device},
                 "methods": ["pt"], "seeds": [0],
                 "camera": {"mode": "trajectory", "count": a.paths, "frames": a.frames, "jitter": 0.05, "target_jitter": 0.05},
                 "reference": {"kind": "spp", "spp": a.reference_spp},
                 "output": {"dir": str(out), "format": a.format}}, progress=True)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="an existing dataset's output.dir (default: write one under --out/data)")
    p.add_argument("--method", default=None, help="the dataset method to denoise (default: its first)")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--crop", type=int, default=32)
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--paths", type=int, default=3)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--format", default="exr", choices=["exr", "noisebase"])
    p.add_argument("--variant", default="diffuse", choices=["diffuse", "glossy", "plastic"])
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--reference-spp", type=int, default=512)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="out/tiny_denoiser")
    a = p.parse_args()
    d = Path(a.out)
    data = Path(a.data) if a.data else make_dataset(d / "data", a)

    frames = FrameSequences(data, method=a.method, crop=a.crop, device=a.device)
    seqs = sorted(frames.sequences)
    if len(seqs) < 2:
        raise SystemExit(f"{data}: need at least two sequences (one is held out), found {len(seqs)}")
    held_id = seqs[-1]
    train = torch.utils.data.Subset(frames, [i for i, (sid, _) in enumerate(frames.windows) if sid != held_id])
    loader = torch.utils.data.DataLoader(train, batch_size=a.batch, shuffle=True, drop_last=len(train) > a.batch)
    print(f"{data}: {len(frames.windows)} frames of {len(seqs)} sequences ({frames.format}); training on "
          f"{len(train)}, holding out {held_id}")

    torch.manual_seed(0)
    model = denoise.TinyDenoiser().to(a.device)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    losses = torch.zeros(a.steps, device=a.device)
    step, epoch = 0, 0
    while step < a.steps:
        frames.set_epoch(epoch)   # other crops every pass over the data
        for batch in loader:
            if step >= a.steps:
                break
            ref = batch["reference"].reshape(-1, *batch["reference"].shape[-3:])
            loss = denoise.log_l1(model(batch_features(batch)), ref)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses[step] = loss.detach()
            if step % 20 == 0:
                print(f"step {step:4d}  log-L1 {float(loss.detach()):.5f}")
            step += 1
        epoch += 1
    curve = losses.tolist()   # the one host transfer of the run
    k = max(1, len(curve) // 10)
    print(f"loss: first {k} steps {sum(curve[:k]) / k:.5f} -> last {k} steps {sum(curve[-k:]) / k:.5f}")

    # ---- Held-out sequence, whole frames ----
    full = FrameSequences(data, method=a.method, device=a.device)
    held = [full[i] for i, (sid, _) in enumerate(full.windows) if sid == held_id]
    noisy_e, cnn_e, oidn_e = [], [], []
    with torch.no_grad():
        for it in held:
            x = it["color"][0].permute(1, 2, 0)
            ref = it["reference"][0].permute(1, 2, 0)
            out = model(batch_features(it))[0].permute(1, 2, 0)
            noisy_e.append(relmse(x, ref))
            cnn_e.append(relmse(out, ref))
            try:
                oidn_e.append(relmse(denoise.oidn(x, it["albedo"][0].permute(1, 2, 0), it["normal"][0].permute(1, 2, 0)), ref))
            except ImportError:
                pass
    mean = lambda v: sum(v) / len(v)  # noqa: E731
    print(f"held-out relMSE ({len(held)} frames): noisy {mean(noisy_e):.4f}, tiny CNN {mean(cnn_e):.4f}", end="")
    print(f", OIDN {mean(oidn_e):.4f}" if oidn_e else " (OIDN: pip install torch_restcv[denoise])")
    from torch_restcv.io import write_exr

    last = held[-1]
    write_exr(d / "held_out.exr", {"color": out, "noisy": last["color"][0].permute(1, 2, 0),
                                   "reference": last["reference"][0].permute(1, 2, 0),
                                   "albedo": last["albedo"][0].permute(1, 2, 0), "normal": last["normal"][0].permute(1, 2, 0)})
    torch.save(model.state_dict(), d / "tiny_denoiser.pt")
    print(f"-> {d / 'held_out.exr'}, {d / 'tiny_denoiser.pt'}")


if __name__ == "__main__":
    main()
