#!/usr/bin/env python3
"""Per-pixel bias probe (not a test): z of every pixel of a method's frame against converged ``pt``.

The sweep (``scripts/accuracy_sweep.py``) tests block sums, which dilute a bias confined to a few
pixels; this renders ``--replicas`` independent sequences of one random scene (``testing.generate_scene``)
and prints the pixels with the largest |z| (mean of the replicas' last frame minus the reference, over
their standard error and the reference's), with the material seen there.

    python scripts/pixel_bias.py --seed 2 --method restcv_di --frames 8
    python scripts/pixel_bias.py --seed 2 --method restcv_di --frames 8 --di spatial=false
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from torch_restcv.jobs import apply_overrides  # noqa: E402
from torch_restcv.testing import generate_scene  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=2, help="random scene seed")
    ap.add_argument("--size", type=int, default=16)
    ap.add_argument("--method", default="restcv_di")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--replicas", type=int, default=128)
    ap.add_argument("--ref-spp", type=int, default=2048)
    ap.add_argument("--radius", type=float, default=6.0)
    ap.add_argument("--di", nargs="*", default=[], help="DISettings overrides, e.g. spatial=false")
    ap.add_argument("--pt-reuse", nargs="*", default=[], help="PTReuseSettings overrides")
    ap.add_argument("--top", type=int, default=8)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    rs = generate_scene(a.seed, Path(tempfile.mkdtemp()), width=a.size, height=a.size, frames=a.frames)
    scene = rs.load(frame=a.frames - 1)
    depth = 2 if a.method in ("restir_di", "restcv_di") else rs.max_depth
    ref = trc.render_reference(scene, trc.RenderConfig(method="pt", max_depth=depth, seed=8, aovs=[], threads=1),
                               spp=a.ref_spp, passes=32)
    cfg = trc.RenderConfig(method=a.method, max_depth=rs.max_depth, seed=1000, aovs=[], threads=1, replicas=a.replicas,
                           negative="keep", di={"radius": a.radius, **apply_overrides({}, a.di, "--di")},
                           pt_reuse={"radius": a.radius, **apply_overrides({}, a.pt_reuse, "--pt-reuse")})
    r = trc.Renderer(trc.load_scene(rs.xml), cfg, animation=rs.animation)
    for _ in range(a.frames):
        fr = r.render_frame()
    x = fr.color.double()
    se2 = x.var(0) / a.replicas + ref.variance.double()
    z = (x.mean(0) - ref.color.double()) / se2.clamp_min(1e-30).sqrt()
    z = torch.where(se2 > 0, z, torch.zeros_like(z))
    from torch_restcv.scene.camera import film_position, generate_rays

    pix = torch.arange(a.size * a.size)    # the materials at the pixel centres, in the last frame's scene
    o, d = generate_rays(r.camera, film_position(pix, a.size, a.size, 0.5), a.size, a.size)
    h = r.ctx.intersector.intersect(o, d)
    mat = torch.where(h.valid, scene.material_id[h.prim.clamp_min(0)], torch.full_like(h.prim, -1)).view(a.size, a.size)
    print(f"scene {a.seed} ({rs.kind}, max_depth {rs.max_depth}), {a.method}, {a.frames} frames x {a.replicas} replicas")
    zmax = z.abs().amax(-1).flatten()
    for i in torch.argsort(zmax, descending=True)[: a.top].tolist():
        y, xx = divmod(i, a.size)
        m = int(mat[y, xx])
        print(f"pixel (row {y}, col {xx}) |z| {zmax[i]:.2f}  mean {x.mean(0)[y, xx].numpy().round(4)}  "
              f"pt {ref.color[y, xx].numpy().round(4)}  material {scene.material_names[m] if m >= 0 else '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
