"""Hashes of seeded frame sequences of every method: the bit-identity check of a refactor.

For every method of :data:`torch_restcv.methods.METHODS` and a few seeded scenes (the built-in Cornell
box with a moving camera, the same box with moving meshes, random scenes of
``torch_restcv.testing.generate_scene`` with all lights / area lights and motion, the glossy room of
``configs/scenes/glossy_room.xml``) plus a few settings variants, render 3 frames and print one SHA-256
(first 16 hex digits) of the frames' colour bytes (``negative: keep``, the raw estimate). Record the
hashes before a change that must not change any frame and compare after it:

    python scripts/frame_hashes.py --out /tmp/before.json
    python scripts/frame_hashes.py --compare /tmp/before.json      # exit status 1 on any difference

Cases whose settings a version does not know (a field added later) print ``n/a`` and are not compared.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))   # this checkout's torch_restcv, not an installed one

import torch  # noqa: E402

import torch_restcv as trc  # noqa: E402
from torch_restcv.methods import METHODS  # noqa: E402
from torch_restcv.scene.transforms import look_at  # noqa: E402
FRAMES = 3
RES = 12

# Moving meshes in the Cornell box: the light slides and grows (area Jacobian != 1), the short box turns.
BOX_ANIMATION = {"objects": {
    "light": {"keyframes": [{"frame": 0}, {"frame": 3, "translate": [0.15, 0.0, 0.05], "scale": 1.2}]},
    "short_box": {"keyframes": [{"frame": 0}, {"frame": 3, "translate": [-0.1, 0.0, 0.1], "rotate": [0, 12, 0]}]},
}}


def _box_camera(scene, f: int):
    eye = [0.1 * f, 0.05 * f, 3.9]
    return dataclasses.replace(scene.camera, to_world=torch.tensor(look_at(eye, [0.05 * f, 0.0, 0.0], [0, 1, 0])))


def scenes(tmp: Path) -> dict:
    """name -> (scene, animation dict or None, move the box camera per frame)."""
    from torch_restcv.testing import generate_scene

    out = {}
    box = trc.scenes.cornell_box("diffuse", width=RES, height=RES)
    out["cornell_moving_camera"] = (box, None, True)
    out["cornell_glossy_moving_meshes"] = (trc.scenes.cornell_box("glossy", width=RES, height=RES), BOX_ANIMATION, False)
    for name, seed, lights in (("random_all", 3, "all"), ("random_area", 5, "area")):
        rs = generate_scene(seed, tmp, lights=lights, motion=True, width=RES, height=RES)
        out[name] = (rs.load(), rs.animation, False)
    out["glossy_room"] = (trc.load_scene(str(ROOT / "configs/scenes/glossy_room.xml")), None, False)
    return out


#: name -> (methods it applies to, RenderConfig overrides, scenes it runs on)
VARIANTS = {
    "default": (METHODS, {}, None),
    "di_small_cv": (("restir_di", "restcv_di"), {"di": {"neighbors": 3, "radius": 4.0, "center_weight": 1.3}},
                    ("cornell_moving_camera", "random_all")),
    "di_four_connected": (("restir_di", "restcv_di"), {"di": {"pattern": "four_connected"}},
                          ("cornell_moving_camera", "random_all", "glossy_room")),
    "pt_rounds": (("restir_pt", "decoupled", "stcv", "restcv", "const_ratio"),
                  {"pt_reuse": {"pattern": "four_connected", "spatial_rounds": 2, "spatial_update_rounds": 3}},
                  ("cornell_moving_camera", "random_all")),
    "pt_reservoir_direct": (("restir_pt", "restcv"), {"pt_reuse": {"direct": "reservoir", "neighbors": 4}},
                            ("cornell_glossy_moving_meshes", "random_area")),
    "reciprocal": (("restir_di", "restcv_di", "restir_pt", "restcv", "stcv"),
                   {"di": {"pattern": "reciprocal"}, "pt_reuse": {"pattern": "reciprocal"}},
                   ("cornell_moving_camera", "random_all", "glossy_room")),
    "candidate_options": (("restir_pt", "restcv"),
                          {"pt_reuse": {"candidate_rr": True, "reconnection": "roughness", "direct": "unresampled"}},
                          ("random_all", "glossy_room")),
    "candidate_rr_reservoir": (("restir_pt",), {"pt_reuse": {"candidate_rr": True, "direct": "reservoir"}},
                               ("random_all", "cornell_glossy_moving_meshes")),
    "float16": (("restir_di", "restcv_di", "restir_pt", "restcv"), {"precision": "float16"},
                ("cornell_moving_camera",)),
}


def frame_hash(scene, animation, move_camera: bool, method: str, overrides: dict) -> str:
    cfg = trc.RenderConfig(method=method, width=RES, height=RES, seed=7, threads=1, negative="keep", aovs=[],
                           **overrides)
    r = trc.Renderer(scene, cfg, animation=animation)
    h = hashlib.sha256()
    for f in range(FRAMES):
        if move_camera:
            r.set_camera(_box_camera(scene, f))
        h.update(r.render_frame().color.contiguous().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", help="write the hashes to this JSON file")
    ap.add_argument("--compare", help="compare with the hashes of this JSON file (exit 1 on a difference)")
    ap.add_argument("--only", nargs="*", help="only these methods")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("torch_restcv from", Path(trc.__file__).parent)
    ref = json.loads(Path(a.compare).read_text()) if a.compare else {}
    hashes, bad = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        sc = scenes(Path(tmp))
        for vname, (methods, overrides, names) in VARIANTS.items():
            for sname in names or sc:
                scene, anim, move = sc[sname]
                for m in methods:
                    if a.only and m not in a.only:
                        continue
                    key = f"{vname}/{sname}/{m}"
                    t0 = time.perf_counter()
                    try:
                        hv = frame_hash(scene, anim, move, m, overrides)
                    except trc.ConfigError as e:
                        if "extra" not in str(e).lower() and "not permitted" not in str(e).lower():
                            raise
                        hv = "n/a"
                    hashes[key] = hv
                    mark = ""
                    if key in ref and "n/a" not in (hv, ref[key]):
                        mark = "ok" if ref[key] == hv else f"DIFFERS (was {ref[key]})"
                        if ref[key] != hv:
                            bad.append(key)
                    print(f"{key:60s} {hv}  {time.perf_counter() - t0:5.2f}s {mark}", flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(hashes, indent=1, sort_keys=True))
    if a.compare:
        n = sum(1 for k, v in hashes.items() if k in ref and "n/a" not in (v, ref[k]))
        print(f"{len(bad)} of {n} compared cases differ" + (": " + ", ".join(bad) if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
