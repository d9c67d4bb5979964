#!/usr/bin/env python3
"""Study (not a test): ReSTIR PT with delta lights as the ends of reused paths (``pt_reuse.delta_ends``)
or with the candidates' delta-light NEE added unresampled (the previous behaviour).

The scene is that of ``tests/test_delta_paths.py`` (floor, a rough-plastic box; a point, a spot and a
directional light beside a dim area light) at ``--res``, max_depth ``--depth``. For each variant
(``restir_pt`` / ``restcv`` x ``direct`` auto / reservoir x ``delta_ends`` on / off, and ``pt`` at 1 spp
as a baseline) ``--seqs`` sequences of ``--frames`` frames (static camera) are rendered, interleaved so
that machine load hits all alike. The error of a frame is its relMSE against a converged ``pt``,
``mean((x - ref)^2 / (ref^2 + 1e-2))`` minus the reference's own share, averaged over the frames after
``--skip`` and over the sequences. Frame time is CPU time (``time.process_time``, single-threaded).
``relMSE x time``: inverse efficiency, as in ``scripts/di_delta.py``.

    python scripts/pt_delta_ends.py --res 64 --seqs 4 --frames 8
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from test_delta_paths import AREA, DELTAS  # noqa: E402
from test_env_reuse import GLOSSY_BOX  # noqa: E402
from test_environment import _xml  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--seqs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--skip", type=int, default=3)
    ap.add_argument("--ref-spp", type=int, default=2048)
    args = ap.parse_args()
    torch.set_num_threads(1)
    xml = _xml(Path(tempfile.mkdtemp()), DELTAS + AREA, obj=GLOSSY_BOX)
    xml.write_text(xml.read_text().replace('value="16"', f'value="{args.res}"'))   # film width / height
    sc = trc.load_scene(xml)
    base = dict(width=args.res, height=args.res, aovs=[], threads=1, max_depth=args.depth, negative="keep")
    ref = trc.render_reference(sc, trc.RenderConfig(method="pt", seed=99, **base), spp=args.ref_spp, passes=32)
    R, V = ref.color.numpy().astype(np.float64), ref.variance.numpy().astype(np.float64)
    den = R ** 2 + 1e-2
    ref_share = float(np.mean(V / den))
    variants = [("pt", None, None)] + [(m, d, on) for m in ("restir_pt", "restcv") for d in ("auto", "reservoir")
                                       for on in (False, True)]
    errs = {v: [] for v in variants}
    times = {v: [] for v in variants}
    for s in range(args.seqs):
        rs = {}
        for v in variants:
            pr = {} if v[1] is None else {"pt_reuse": {"direct": v[1], "delta_ends": v[2]}}
            rs[v] = trc.Renderer(sc, trc.RenderConfig(method=v[0], seed=11 + s, **base, **pr))
        for f in range(args.frames):
            for v, r in rs.items():
                t0 = time.process_time()
                x = r.render_frame().color.numpy().astype(np.float64)
                dt = time.process_time() - t0
                if f >= args.skip:
                    errs[v].append(float(np.mean((x - R) ** 2 / den)) - ref_share)
                    times[v].append(dt)
    print(f"{args.res} x {args.res}, max_depth {args.depth}, {args.seqs} sequences x {args.frames} frames "
          f"(first {args.skip} skipped), reference {args.ref_spp} spp")
    print(f"{'method':<10} {'direct':>9} {'delta ends':>10} {'relMSE':>10} {'+-':>8} {'ms/frame':>9} {'relMSE x s':>11}")
    for v in variants:
        e, t = np.array(errs[v]), float(np.median(times[v]))
        print(f"{v[0]:<10} {str(v[1] or '-'):>9} {str('-' if v[2] is None else v[2]):>10} {e.mean():10.4f} "
              f"{e.std(ddof=1) / np.sqrt(e.size):8.4f} {1e3 * t:9.1f} {e.mean() * t:11.5f}")


if __name__ == "__main__":
    main()
