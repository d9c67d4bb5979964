#!/usr/bin/env python3
"""Study (not a test): ReSTIR PT with delta lights as the ends of reused paths (``pt_reuse.delta_ends``)
or with the candidates' delta-light NEE added unresampled (the previous behaviour).

The scene is that of ``tests/test_delta_lights_paths.py`` (floor, a rough-plastic box; a point, a spot and a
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
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from _study import print_table, relmse_study  # noqa: E402
from torch_restcv.testing.scenes import DELTA_LIGHTS, GLOSSY_BOX, area_light, scene_xml  # noqa: E402

AREA = area_light(0.4)
DELTAS = DELTA_LIGHTS["point"] + DELTA_LIGHTS["spot"] + DELTA_LIGHTS["directional"]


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
    xml = scene_xml(Path(tempfile.mkdtemp()), DELTAS + AREA, obj=GLOSSY_BOX)
    sc = trc.load_scene(xml)
    base = dict(width=args.res, height=args.res, aovs=[], threads=1, max_depth=args.depth, negative="keep")
    variants = {("pt", "-", "-"): {"method": "pt"}}
    for m in ("restir_pt", "restcv"):
        for d in ("auto", "reservoir"):
            for on in (False, True):
                variants[(m, d, on)] = {"method": m, "pt_reuse": {"direct": d, "delta_ends": on}}
    results = relmse_study(sc, base, variants, args.seqs, args.frames, args.skip, args.ref_spp)
    print(f"{args.res} x {args.res}, max_depth {args.depth}, {args.seqs} sequences x {args.frames} frames "
          f"(first {args.skip} skipped), reference {args.ref_spp} spp")
    print_table(results, ['method', 'direct', 'delta ends'], [10, 9, 10])


if __name__ == "__main__":
    main()
