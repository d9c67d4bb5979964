#!/usr/bin/env python
"""Mitsuba 3 references of a few fixed random scenes, for ``tests/test_random_scenes.py``.

Each seed's scene is written by ``torch_restcv.testing.generate_scene(seed, width=SIZE, height=SIZE)``
into ``tests/data/random_scenes/scene_<seed>/`` (committed: the test renders these files, so the
reference does not depend on the generator reproducing them to the bit, which it does not across
machines: numpy's SIMD kernels differ in the last bits between CPUs) and rendered by Mitsuba (``path`` integrator, the file's ``max_depth``,
``scalar_rgb``: ``llvm_ad_rgb`` aborts in LLVM on these scenes) as ``--passes`` independent passes
(seeds 0 .. passes - 1). ``tests/data/random_scenes/seed_<seed>.npz`` holds

    ``color``   (H, W, 3) float32  mean of the passes
    ``stderr``  (H, W, 3) float32  standard error of that mean, from the spread of the passes

and ``index.json`` the settings, the Mitsuba version, the command, and the SHA-256 of the committed
scene files (XML + PLY), which the test checks before it renders them: an edited file makes the test
fail with "regenerate" instead of comparing against the wrong scene. Whether the generator still
writes these scenes is a separate test, with a tolerance (``test_generator_reproduces_committed_scenes``).

    nice -n 10 python scripts/make_random_references.py            # the committed files
"""
from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("torch_restcv") is None:
    sys.path.insert(0, str(REPO))

DEFAULT_OUT = REPO / "tests" / "data" / "random_scenes"
SEEDS = (1, 10, 14)     # room with 4 lights; open scene with glass and motion; room with most BSDFs and motion
SIZE = 16


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    p.add_argument("--size", type=int, default=SIZE)
    p.add_argument("--passes", type=int, default=32)
    p.add_argument("--spp-per-pass", type=int, default=256)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    a = p.parse_args(argv)

    import mitsuba as mi

    from torch_restcv.io import atomic_write
    from torch_restcv.testing import generate_scene

    mi.set_variant("scalar_rgb")
    a.out.mkdir(parents=True, exist_ok=True)
    index_path = a.out / "index.json"
    index = json.loads(index_path.read_text()) if index_path.exists() else {"references": {}}
    command = " ".join(shlex.quote(x) for x in ["python", "scripts/make_random_references.py", *(argv or sys.argv[1:])])
    for seed in a.seeds:
        t0 = time.perf_counter()
        shutil.rmtree(a.out / f"scene_{seed}", ignore_errors=True)
        rs = generate_scene(seed, a.out, width=a.size, height=a.size)
        digest = rs.digest()
        scene = mi.load_file(str(rs.xml))
        imgs = np.stack([np.array(mi.render(scene, spp=a.spp_per_pass, seed=k), np.float64)[..., :3]
                         for k in range(a.passes)])
        mean, stderr = imgs.mean(0), np.sqrt(imgs.var(0, ddof=1) / a.passes)
        name = f"seed_{seed}.npz"
        atomic_write(a.out / name, lambda q: np.savez_compressed(q, color=mean.astype(np.float32),
                                                                 stderr=stderr.astype(np.float32)))
        index["references"][str(seed)] = {
            "file": name, "scene": f"scene_{seed}/{rs.xml.name}", "seed": seed, "width": a.size, "height": a.size, "max_depth": rs.max_depth,
            "kind": rs.kind, "passes": a.passes, "spp_per_pass": a.spp_per_pass, "variant": "scalar_rgb",
            "mitsuba_version": mi.__version__, "scene_sha256": digest, "command": command,
            "wall_time_s": round(time.perf_counter() - t0, 1),
            "created_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
        print(f"seed {seed}: {rs.kind}, max_depth {rs.max_depth}, mean {mean.mean():.4g}, "
              f"rel. stderr {stderr.mean() / max(mean.mean(), 1e-30):.3g}, {time.perf_counter() - t0:.1f} s", flush=True)
    index["description"] = ("Mitsuba 3 references of random scenes (torch_restcv.testing.generate_scene): color = mean "
                            "of independent passes, stderr = its standard error; see scripts/make_random_references.py")
    atomic_write(index_path, lambda q: q.write_text(json.dumps(index, indent=1) + "\n"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
