#!/usr/bin/env python
"""Converged Mitsuba 3 references for the bias tests, written to ``tests/data/references/``.

Each reference is rendered as ``passes`` independent Mitsuba renders (seeds ``seed .. seed+passes-1``)
of ``spp_per_pass`` samples each, and stored with :func:`torch_restcv.io.write_exr` as

    ``color``   (H, W, 3)  mean of the passes (also written as plain R, G, B for viewers / FLIP)
    ``stderr``  (H, W, 3)  per-pixel standard error of that mean, sqrt(sum_k (x_k - mean)^2 / (K (K-1)))

plus header attributes ``max_depth``, ``spp`` and ``reference`` (a JSON record of every setting).
``index.json`` and ``README.md`` in the output directory are rebuilt from the headers of all the
references present, after every run.

The integrator is always Mitsuba's ``path`` with the recorded ``max_depth`` (Mitsuba meaning: 1 =
emitters seen directly, 2 = direct lighting, ...) and its default Russian roulette (``rr_depth`` 5,
unbiased). XML scenes use ``min(file max_depth, --max-depth-cap)`` unless ``--max-depth`` forces a
value; the built-in Cornell boxes (``torch_restcv.scene.builtin.cornell_box_dict``) use ``max_depth``
of the table below.

Usage (the defaults regenerate everything that is checked in)::

    nice -n 10 python scripts/make_references.py                 # render what is missing
    nice -n 10 python scripts/make_references.py --force         # re-render everything
    python scripts/make_references.py --scenes cornell-box veach-mis-tess --passes 4 --spp-per-pass 256 --out /tmp/refs
    python scripts/make_references.py --list

Mitsuba is a dev dependency only; it is imported inside :func:`main`.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import importlib.util
import json
import shlex
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if importlib.util.find_spec("torch_restcv") is None:  # running from a checkout that is not installed
    sys.path.insert(0, str(REPO))

DEFAULT_OUT = REPO / "tests" / "data" / "references"
DEFAULT_SCENES_DIR = REPO / ".." / "shared" / "scenes"
DEFAULT_MAX_DEPTH_CAP = 8
REGENERATE_COMMAND = "nice -n 10 python scripts/make_references.py --force"


@dataclasses.dataclass(frozen=True)
class RefSpec:
    """One reference image: what to render and how much."""

    name: str
    """File stem under the output directory."""
    kind: str
    """``xml`` (a file under the scenes directory) or ``builtin`` (a ``cornell_box_dict`` variant)."""
    source: str
    """Path relative to the scenes directory, or the Cornell variant name."""
    width: int
    height: int
    passes: int
    """Independent renders (distinct seeds) averaged; their spread gives the standard error."""
    spp_per_pass: int
    max_depth: int | None = None
    """Built-in scenes: the max_depth used. XML scenes: None = min(file value, cap)."""
    note: str = ""


# Resolutions keep each file's aspect ratio (fov and fov_axis unchanged). Costs measured on 2 cores,
# llvm_ad_rgb: cornell 64x64 ~1.2 s / 1024 spp; veach-ajar 64x36 ~2.5 s, staircase 36x64 ~2 s,
# bathroom 64x64 ~4.2 s per 1024 spp at max_depth 8.
REFERENCES: dict[str, RefSpec] = {r.name: r for r in [
    RefSpec("cornell-box", "xml", "cornell-box/scene.xml", 64, 64, 32, 2048, note="file max_depth 66, capped"),
    RefSpec("veach-mis-tess", "xml", "veach-mis/scene_tess.xml", 64, 36, 32, 2048),
    RefSpec("veach-mis-colorized-tess", "xml", "veach-mis-colorized/scene_tess.xml", 64, 48, 32, 2048),
    RefSpec("cornell-diffuse", "builtin", "diffuse", 64, 64, 32, 2048, max_depth=8),
    RefSpec("cornell-glossy", "builtin", "glossy", 64, 64, 32, 2048, max_depth=8),
    RefSpec("cornell-plastic", "builtin", "plastic", 64, 64, 32, 2048, max_depth=8),
    RefSpec("veach-ajar", "xml", "veach-ajar/scene.xml", 64, 36, 32, 1024, note="file max_depth 21, capped"),
    RefSpec("staircase", "xml", "staircase/scene.xml", 36, 64, 32, 1024, note="file max_depth 66, capped"),
    RefSpec("bathroom", "xml", "bathroom/scene.xml", 64, 64, 32, 512, note="file max_depth 18, capped"),
]}


def file_max_depth(path: Path) -> int | None:
    """``max_depth`` of the scene file's ``<integrator>`` (None if it does not set one)."""
    root = ET.parse(path).getroot()
    node = root.find("./integrator/integer[@name='max_depth']")
    return None if node is None else int(node.get("value"))


def to_mitsuba_dict(d, mi):
    """Recursively turn every ``to_world`` nested 4x4 list into ``mi.ScalarTransform4f``."""
    if isinstance(d, dict):
        return {k: (mi.ScalarTransform4f(v) if k == "to_world" and isinstance(v, list) else to_mitsuba_dict(v, mi))
                for k, v in d.items()}
    if isinstance(d, list):
        return [to_mitsuba_dict(v, mi) for v in d]
    return d


def set_variant(requested: str, mi) -> str:
    """Select ``requested``; if it is the LLVM default and unusable, fall back to ``scalar_rgb``."""
    try:
        mi.set_variant(requested)
        return requested
    except Exception as e:  # noqa: BLE001  (Mitsuba raises ImportError / RuntimeError / AttributeError)
        if requested != "llvm_ad_rgb":
            raise SystemExit(f"make_references: --variant {requested!r} is not usable: {e}")
        print(f"make_references: llvm_ad_rgb unusable ({e}); falling back to scalar_rgb", flush=True)
        mi.set_variant("scalar_rgb")
        return "scalar_rgb"


def render_reference(spec: RefSpec, args, mi, variant: str) -> tuple[dict[str, np.ndarray], dict]:
    """Render ``spec``; returns the EXR layers and its metadata record."""
    t0 = time.perf_counter()
    passes = args.passes or spec.passes
    spp_per_pass = args.spp_per_pass or spec.spp_per_pass
    if passes < 2:
        raise SystemExit("make_references: --passes must be >= 2 (the standard error needs two passes)")

    # ---- Load the scene ----
    if spec.kind == "xml":
        path = (args.scenes_dir / spec.source).resolve()
        if not path.is_file():
            raise SystemExit(f"make_references: {spec.name}: scene file {path} does not exist")
        fmd = file_max_depth(path)
        if args.max_depth is not None:
            max_depth = args.max_depth
        else:
            max_depth = args.max_depth_cap if fmd is None else min(fmd, args.max_depth_cap)
        scene = mi.load_file(str(path), resx=spec.width, resy=spec.height, spp=spp_per_pass)
        source = f"../shared/scenes/{spec.source}"
    else:
        from torch_restcv.scene.builtin import cornell_box_dict

        fmd = None
        max_depth = args.max_depth if args.max_depth is not None else spec.max_depth
        scene = mi.load_dict(to_mitsuba_dict(cornell_box_dict(spec.source, spec.width, spec.height, max_depth), mi))
        source = f"torch_restcv.scene.builtin.cornell_box_dict({spec.source!r})"
    integrator = mi.load_dict({"type": "path", "max_depth": int(max_depth)})

    # ---- Render independent passes, accumulate mean and spread (float64) ----
    s1 = np.zeros((spec.height, spec.width, 3))
    s2 = np.zeros_like(s1)
    nonfinite = 0
    for k in range(passes):
        seed = args.seed + k
        img = np.array(mi.render(scene, integrator=integrator, spp=spp_per_pass, seed=seed), dtype=np.float64)
        if img.shape[:2] != (spec.height, spec.width) or img.shape[2] < 3:
            raise SystemExit(f"make_references: {spec.name}: Mitsuba returned shape {img.shape}, "
                             f"expected ({spec.height}, {spec.width}, 3)")
        img = img[:, :, :3]
        bad = ~np.isfinite(img)
        nonfinite += int(bad.sum())
        img[bad] = 0.0
        s1 += img
        s2 += img * img
        elapsed = time.perf_counter() - t0
        print(f"  {spec.name}: pass {k + 1}/{passes} ({spp_per_pass} spp, seed {seed}) {elapsed:6.1f} s", flush=True)
    mean = s1 / passes
    var_pass = np.maximum(s2 - passes * mean * mean, 0.0) / (passes - 1)  # unbiased per-pass variance
    stderr = np.sqrt(var_pass / passes)
    wall = time.perf_counter() - t0

    record = {
        "name": spec.name,
        "file": f"{spec.name}.exr",
        "source": source,
        "source_kind": spec.kind,
        "width": spec.width,
        "height": spec.height,
        "max_depth": int(max_depth),
        "file_max_depth": fmd,
        "rr_depth": 5,
        "passes": passes,
        "spp_per_pass": spp_per_pass,
        "spp": passes * spp_per_pass,
        "seeds": [args.seed, args.seed + passes - 1],
        "variant": variant,
        "mitsuba_version": mi.__version__,
        "wall_time_s": round(wall, 1),
        "mean": [round(float(v), 6) for v in mean.reshape(-1, 3).mean(0)],
        "mean_stderr": float(f"{stderr.mean():.4g}"),
        "rel_stderr": float(f"{stderr.mean() / max(mean.mean(), 1e-30):.4g}"),
        "nonfinite_samples": nonfinite,
        "note": spec.note,
        "command": " ".join(shlex.quote(a) for a in ["python", "scripts/make_references.py", *sys.argv[1:]]),
        "created_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    layers = {"color": mean.astype(np.float32), "stderr": stderr.astype(np.float32)}
    return layers, record


def read_record(path: Path) -> dict | None:
    """The ``reference`` record in an EXR header, or None if the file has none."""
    from torch_restcv.io import read_exr_metadata

    meta = read_exr_metadata(path)
    raw = meta.get("reference")
    return json.loads(raw) if isinstance(raw, str) else None


def write_index(out: Path) -> list[dict]:
    """Rebuild ``index.json`` and ``README.md`` from the headers of the references in ``out``."""
    from torch_restcv.io import atomic_write

    records = []
    for name in [*REFERENCES, *sorted(p.stem for p in out.glob("*.exr") if p.stem not in REFERENCES)]:
        path = out / f"{name}.exr"
        if path.is_file() and (rec := read_record(path)) is not None:
            records.append(rec)
    index = {
        "description": "Converged Mitsuba 3 references (mean of independent passes + per-pixel standard error). "
                       "Layers: color (H,W,3) and stderr (H,W,3); max_depth has Mitsuba's meaning.",
        "regenerate": REGENERATE_COMMAND,
        "references": {r["name"]: r for r in records},
    }
    atomic_write(out / "index.json", lambda p: p.write_text(json.dumps(index, indent=1) + "\n"))

    rows = ["| name | source scene | resolution (WxH) | max_depth | spp (passes x spp) | variant | Mitsuba | "
            "wall time (s) | mean stderr | rel. stderr |", "|" + "---|" * 10]
    for r in records:
        depth = f"{r['max_depth']}" + (f" (file {r['file_max_depth']})" if r["file_max_depth"] not in (None, r["max_depth"]) else "")
        rows.append(f"| {r['name']} | `{r['source']}` | {r['width']}x{r['height']} | {depth} | "
                    f"{r['spp']} ({r['passes']} x {r['spp_per_pass']}) | {r['variant']} | {r['mitsuba_version']} | "
                    f"{r['wall_time_s']} | {r['mean_stderr']:.3g} | {r['rel_stderr']:.3g} |")
    commands = sorted({r["command"] for r in records})
    readme = f"""# Mitsuba 3 reference images

Generated by `scripts/make_references.py` (see its docstring). Regenerate everything, from the repository root:

    {REGENERATE_COMMAND}

(the script's defaults are exactly the settings below; without `--force` it renders only missing files).
Commands that produced the files present (also stored per file in `index.json` and in each EXR header):

{chr(10).join(f"    nice -n 10 {c}" for c in commands)}

Each `<name>.exr` holds layers `color` (mean of `passes` independent renders with seeds
`0 .. passes-1`, also as plain `R,G,B`) and `stderr` (per-pixel standard error of that mean, from the
spread of the passes), float32, ZIP. Header attributes: `max_depth`, `spp`, `reference` (JSON record).
Integrator: Mitsuba `path`, `max_depth` as listed (Mitsuba meaning), default Russian roulette
(`rr_depth` 5). XML scenes are the shared scenes at a small size with the file's aspect ratio and
camera; their `max_depth` is the file's value capped at {DEFAULT_MAX_DEPTH_CAP}. `index.json` has the same
metadata, machine readable (`references[name]`: width, height, max_depth, spp, ...).

{chr(10).join(rows)}
"""
    atomic_write(out / "README.md", lambda p: p.write_text(readme))
    return records


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=list(REFERENCES), metavar="NAME",
                   help=f"references to render (default: all): {', '.join(REFERENCES)}")
    p.add_argument("--scenes-dir", type=Path, default=DEFAULT_SCENES_DIR,
                   help="directory of the shared XML scenes (default: ../shared/scenes from the repo root)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (default: tests/data/references)")
    p.add_argument("--variant", default="llvm_ad_rgb",
                   help="Mitsuba variant (default llvm_ad_rgb, falling back to scalar_rgb if unusable)")
    p.add_argument("--max-depth", type=int, default=None, help="force this max_depth for every scene")
    p.add_argument("--max-depth-cap", type=int, default=DEFAULT_MAX_DEPTH_CAP,
                   help=f"XML scenes: use min(file max_depth, cap) (default {DEFAULT_MAX_DEPTH_CAP})")
    p.add_argument("--passes", type=int, default=None, help="override the passes of every scene")
    p.add_argument("--spp-per-pass", type=int, default=None, help="override the spp per pass of every scene")
    p.add_argument("--seed", type=int, default=0, help="seed of the first pass (pass k uses seed + k)")
    p.add_argument("--threads", type=int, default=None, help="Dr.Jit worker threads (llvm variants; default all)")
    p.add_argument("--force", action="store_true", help="re-render references that already exist")
    p.add_argument("--list", action="store_true", help="list the references and exit")
    args = p.parse_args(argv)
    unknown = [s for s in args.scenes if s not in REFERENCES]
    if unknown:
        p.error(f"unknown scene(s) {unknown}; expected some of {list(REFERENCES)}")
    if args.max_depth is not None and args.max_depth < 1:
        p.error(f"--max-depth must be >= 1, got {args.max_depth}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        for r in REFERENCES.values():
            print(f"{r.name:26s} {r.kind:8s} {r.source:38s} {r.width}x{r.height} "
                  f"{r.passes}x{r.spp_per_pass} spp {r.note}")
        return 0

    import mitsuba as mi  # dev dependency only

    from torch_restcv.io import write_exr

    variant = set_variant(args.variant, mi)
    if args.threads is not None and variant.startswith("llvm"):
        import drjit as dr

        dr.set_thread_count(args.threads)
    print(f"make_references: Mitsuba {mi.__version__}, variant {variant}, out {args.out}", flush=True)

    t_all = time.perf_counter()
    for name in args.scenes:
        spec = REFERENCES[name]
        path = args.out / f"{name}.exr"
        if path.exists() and not args.force:
            print(f"{name}: {path} exists, skipping (use --force to re-render)", flush=True)
            continue
        print(f"{name}: rendering {spec.width}x{spec.height}", flush=True)
        layers, record = render_reference(spec, args, mi, variant)
        write_exr(path, layers, metadata={"reference": json.dumps(record), "max_depth": record["max_depth"],
                                          "spp": record["spp"]})
        print(f"{name}: wrote {path} max_depth {record['max_depth']} spp {record['spp']} "
              f"{record['wall_time_s']} s, mean stderr {record['mean_stderr']:.3g} "
              f"(rel {record['rel_stderr']:.3g})", flush=True)
    records = write_index(args.out)
    print(f"make_references: {len(records)} references indexed in {args.out / 'index.json'} "
          f"({time.perf_counter() - t_all:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
