"""Cost of one dataset reference: ours (trc.render_reference, jittered pt) vs Mitsuba 3 (reference kind mitsuba).

    OMP_NUM_THREADS=1 python scripts/reference_cost.py --res 256 --spp 256 --passes 16 --repeats 2

Renders the Cornell box (max_depth 6) from the frames of one dataset trajectory, alternating the two
renderers (so a busy machine slows both alike), and prints seconds per reference as JSON. Mitsuba's
scene load is timed separately (a dataset loads it once per scene and camera path); its first render
(JIT compilation) is included in the first Mitsuba time.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--res", type=int, default=256)
    p.add_argument("--spp", type=int, default=256)
    p.add_argument("--passes", type=int, default=16)
    p.add_argument("--max-depth", type=int, default=6)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=1, help="torch threads for ours")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    import torch_restcv as trc
    from torch_restcv.bench.mitsuba import MitsubaReference
    from torch_restcv.dataset import CameraSpec, camera_paths
    from torch_restcv.dataset_config import SceneEntry

    R = a.res
    scene = trc.scenes.cornell_box("diffuse", width=R, height=R, max_depth=a.max_depth)
    anim = camera_paths(scene, CameraSpec(mode="trajectory", count=1, frames=a.repeats + 1, jitter=0.05,
                                          target_jitter=0.05), 0, R, R)[0]
    cams = [anim.camera_at(f, scene.camera.with_resolution(R, R)) for f in range(a.repeats)]
    t = time.perf_counter()
    mref = MitsubaReference.for_entry(SceneEntry(scene="builtin:cornell_box"), None, R, R, a.max_depth)
    out = {"res": R, "spp": a.spp, "passes": a.passes, "max_depth": a.max_depth, "mitsuba_variant": mref.variant,
           "mitsuba_load_s": time.perf_counter() - t, "ours_s": [], "mitsuba_s": []}
    cfg = trc.RenderConfig(method="pt", width=R, height=R, max_depth=a.max_depth, jitter=True, seed=1, aovs=[])
    for c in cams:
        t = time.perf_counter()
        trc.render_reference(dataclasses.replace(scene, camera=c), cfg, spp=a.spp, passes=a.passes)
        out["ours_s"].append(time.perf_counter() - t)
        t = time.perf_counter()
        mref.render(c, a.spp, a.passes, seed=1)
        out["mitsuba_s"].append(time.perf_counter() - t)
    out["ratio_mitsuba_over_ours"] = sum(out["mitsuba_s"]) / sum(out["ours_s"])
    print(json.dumps(out))


if __name__ == "__main__":
    main()
