"""Hashes of seeded frames and of BSDF outputs, for refactors of the BSDF code that must not change a bit.

Two kinds of evidence, each a name -> sha256 entry:

* ``frame/<scene>/<method>/<k>``: the colour bytes of frame ``k`` (0 and 1: the temporal methods
  reuse the first frame in the second) of every method of ``torch_restcv.methods.METHODS`` on
  the random scenes of ``torch_restcv.testing.generate_scene`` (which draw every BSDF of
  ``testing.BSDFS``) and on Cornell boxes whose seven surfaces carry the other BSDFs: rough and
  thin dielectrics, null, pplastic, principled (textured, anisotropic, transmissive), twosided with
  two BSDFs, mask, blendbsdf, normalmap, bumpmap and textured parameters.
* ``bsdf/<material>/<output>``: ``eval_pdf``, every ``sample`` field, ``albedo``, ``roughness``,
  ``is_delta``, ``has_transmission`` and the DI proxy weights (``integrators.di.shading.proxy_weights``)
  of every material alone and of all of them in one table (the multi-kind dispatch), on fixed
  random directions; plus the table flags (``kinds``, ``has_delta``, ``has_glossy``) and the
  scene features (``has_glossy``, ``has_delta``).

Usage (from the repository root)::

    python scripts/bsdf_hashes.py --save /tmp/base.json     # at the base commit
    python scripts/bsdf_hashes.py --check /tmp/base.json    # after a change: lists every difference
    python scripts/bsdf_hashes.py --quick --check ...       # BSDF outputs only (seconds)
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

import torch_restcv as trc
from torch_restcv.materials import MaterialTable
from torch_restcv.methods import METHODS
from torch_restcv.testing import generate_scene


def _h(*tensors) -> str:
    m = hashlib.sha256()
    for t in tensors:
        if isinstance(t, torch.Tensor):
            t = t.detach().cpu().contiguous()
            m.update(str(t.dtype).encode())
            m.update(t.numpy().tobytes() if t.dtype != torch.bool else t.to(torch.uint8).numpy().tobytes())
        else:
            m.update(repr(t).encode())
    return m.hexdigest()[:16]


def _rgb(*v):
    return {"type": "rgb", "value": list(v)}


_TEX = np.random.default_rng(5).uniform(0.1, 0.9, (8, 8, 3))
_GREY = np.random.default_rng(6).uniform(0.05, 0.6, (8, 8))
_yy, _xx = np.mgrid[0:16, 0:16] / 16.0
_BUMPS = (0.5 + 0.5 * np.sin(2 * math.pi * 3 * _xx) * np.sin(2 * math.pi * 2 * _yy))
_tilt = np.stack([0.8 * np.sin(2 * math.pi * 2 * _xx), 0.8 * np.cos(2 * math.pi * 3 * _yy), np.ones_like(_xx)], -1)
_NMAP = (_tilt / np.linalg.norm(_tilt, axis=-1, keepdims=True) + 1) / 2


def _ts(b):
    return {"type": "twosided", "bsdf": b}


#: Every BSDF type and wrapper, with textured and non-default parameters (name -> Mitsuba dict).
MATERIALS = {
    "diffuse": {"type": "diffuse", "reflectance": _rgb(0.6, 0.5, 0.4)},
    "diffuse_tex": {"type": "diffuse", "reflectance": {"type": "bitmap", "data": _TEX}},
    "diffuse_checker": {"type": "diffuse", "reflectance": {"type": "checkerboard", "color0": 0.7, "color1": 0.2}},
    "conductor": {"type": "conductor", "material": "Au"},
    "conductor_eta": {"type": "conductor", "eta": _rgb(0.2, 0.9, 1.1), "k": _rgb(3.9, 2.4, 2.2),
                      "specular_reflectance": _rgb(0.9, 0.8, 0.7)},
    "roughconductor": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.2, "material": "Cu"},
    "roughconductor_beckmann_aniso": {"type": "roughconductor", "alpha_u": 0.1, "alpha_v": 0.4,
                                      "sample_visible": False},
    "roughconductor_tex": {"type": "roughconductor", "distribution": "ggx",
                           "alpha": {"type": "checkerboard", "color0": 0.05, "color1": 0.5},
                           "specular_reflectance": {"type": "bitmap", "data": _TEX}},
    "plastic": {"type": "plastic", "diffuse_reflectance": _rgb(0.2, 0.3, 0.7)},
    "plastic_nonlinear": {"type": "plastic", "nonlinear": True, "int_ior": 1.7,
                          "diffuse_reflectance": {"type": "bitmap", "data": _TEX}},
    "roughplastic": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.15,
                     "diffuse_reflectance": _rgb(0.7, 0.5, 0.2)},
    "roughplastic_beckmann": {"type": "roughplastic", "alpha": 0.3, "nonlinear": True,
                              "specular_reflectance": _rgb(0.8, 0.9, 1.0)},
    "pplastic": {"type": "pplastic", "alpha": 0.2, "diffuse_reflectance": _rgb(0.3, 0.6, 0.2)},
    "pplastic_eta": {"type": "pplastic", "distribution": "ggx", "eta": 1.6, "alpha_u": 0.1, "alpha_v": 0.3},
    "dielectric": {"type": "dielectric", "int_ior": 1.5},
    "dielectric_tint": {"type": "dielectric", "int_ior": "water", "specular_transmittance": _rgb(0.9, 0.7, 0.5)},
    "roughdielectric": {"type": "roughdielectric", "distribution": "ggx", "alpha": 0.2},
    "roughdielectric_beckmann": {"type": "roughdielectric", "alpha_u": 0.05, "alpha_v": 0.3, "int_ior": 1.33,
                                 "specular_reflectance": _rgb(0.9, 0.9, 0.8)},
    "thindielectric": {"type": "thindielectric", "int_ior": 1.6},
    "null": {"type": "null"},
    "principled": {"type": "principled", "base_color": _rgb(0.8, 0.6, 0.3), "metallic": 0.6, "roughness": 0.35,
                   "clearcoat": 0.7, "clearcoat_gloss": 0.4, "spec_tint": 0.3},
    "principled_trans": {"type": "principled", "base_color": _rgb(0.7, 0.9, 0.8), "spec_trans": 0.8,
                         "roughness": 0.3, "eta": 1.45, "sheen": 0.5},
    "principled_tex": {"type": "principled", "base_color": {"type": "bitmap", "data": _TEX},
                       "roughness": {"type": "checkerboard", "color0": 0.15, "color1": 0.6}, "flatness": 0.3,
                       "anisotropic": 0.5, "sheen_tint": 0.4},
    "twosided_diffuse": _ts({"type": "diffuse", "reflectance": _rgb(0.5, 0.5, 0.5)}),
    "twosided_two": {"type": "twosided", "bsdf_0": {"type": "roughplastic", "alpha": 0.2},
                     "bsdf_1": {"type": "roughconductor", "alpha": 0.3}},
    "twosided_principled": _ts({"type": "principled", "base_color": _rgb(0.3, 0.4, 0.8), "roughness": 0.5}),
    "mask": {"type": "mask", "opacity": 0.4, "bsdf": {"type": "diffuse"}},
    "mask_tex": {"type": "mask", "opacity": {"type": "bitmap", "data": _GREY},
                 "bsdf": _ts({"type": "roughconductor", "alpha": 0.25})},
    "blend": {"type": "blendbsdf", "weight": 0.3, "bsdf_0": {"type": "diffuse"},
              "bsdf_1": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.1}},
    "blend_tex": {"type": "blendbsdf", "weight": {"type": "checkerboard", "color0": 0.2, "color1": 0.9},
                  "bsdf_0": _ts({"type": "plastic"}), "bsdf_1": {"type": "dielectric"}},
    "twosided_blend": _ts({"type": "blendbsdf", "weight": 0.6, "bsdf_0": {"type": "diffuse"},
                           "bsdf_1": {"type": "conductor"}}),
    "mask_blend": {"type": "mask", "opacity": 0.7, "bsdf": {
        "type": "blendbsdf", "weight": 0.5, "bsdf_0": {"type": "pplastic", "alpha": 0.3},
        "bsdf_1": {"type": "thindielectric"}}},
    "normalmap": {"type": "normalmap", "normalmap": {"type": "bitmap", "data": _NMAP},
                  "bsdf": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.3}},
    "bumpmap_twosided": _ts({"type": "bumpmap", "scale": 0.03, "tex": {"type": "bitmap", "data": _BUMPS},
                             "bsdf": {"type": "diffuse", "reflectance": 0.7}}),
    "normalmap_principled": {"type": "normalmap", "normalmap": {"type": "bitmap", "data": _NMAP},
                             "bsdf": _ts({"type": "principled", "metallic": 0.9, "roughness": 0.2})},
}

#: Cornell boxes: surface -> material name (transmissive ones where twosided is not needed).
_SURFACES = ("floor", "ceiling", "back", "green_wall", "red_wall", "short_box", "tall_box")
BOXES = {
    "box_glass": ("twosided_two", "diffuse_tex", "roughconductor_tex", "pplastic", "thindielectric",
                  "roughdielectric", "dielectric_tint"),
    "box_principled": ("principled_tex", "twosided_diffuse", "twosided_principled", "mask", "null",
                       "principled_trans", "principled"),
    "box_wrappers": ("normalmap", "blend", "bumpmap_twosided", "mask_tex", "blend_tex", "mask_blend",
                     "twosided_blend"),
    "box_misc": ("roughplastic_beckmann", "plastic_nonlinear", "conductor_eta", "roughconductor_beckmann_aniso",
                 "diffuse_checker", "roughdielectric_beckmann", "normalmap_principled"),
}


def bsdf_hashes(n: int = 512) -> dict:
    """``bsdf/...`` entries: outputs of every material on fixed random inputs."""
    from torch_restcv.integrators.di.shading import proxy_weights

    out = {}
    g = torch.Generator().manual_seed(1234)

    def sphere(k):
        v = torch.randn(k, 3, generator=g, dtype=torch.float64)
        return (v / v.norm(dim=-1, keepdim=True)).float()

    wo, wi = sphere(n), sphere(n)
    wo[: n // 2, 2] = wo[: n // 2, 2].abs()     # half the lanes seen from the front
    u1 = torch.rand(n, generator=g)
    u2 = torch.rand(n, 2, generator=g)
    uv = torch.rand(n, 2, generator=g) * 3 - 1
    n_rel = sphere(n)
    n_rel[:, 2] = n_rel[:, 2].abs() + 0.3
    n_rel = n_rel / n_rel.norm(dim=-1, keepdim=True)
    names = list(MATERIALS)
    cases = [(name, MaterialTable([MATERIALS[name]], names=[name]), torch.zeros(n, dtype=torch.int64))
             for name in names]
    mixed = MaterialTable([MATERIALS[k] for k in names], names=names)
    ids = torch.randint(-1, len(names), (n,), generator=g)
    cases.append(("ALL", mixed, ids))
    for name, table, mid in cases:
        out[f"bsdf/{name}/table"] = _h(sorted(int(k) for k in table.kinds), table.has_delta, table.has_glossy,
                                       table.has_mask, table.has_blend, table.has_textures, table.has_perturbation)
        bsdf = table.gather(mid, uv, n_rel=n_rel)
        f, pdf = bsdf.eval_pdf(wo, wi)
        out[f"bsdf/{name}/eval_pdf"] = _h(f, pdf)
        bs = bsdf.sample(wo, u1, u2)
        out[f"bsdf/{name}/sample"] = _h(bs.wi, bs.weight, bs.pdf, bs.delta, bs.lobe, bs.eta, bs.valid)
        out[f"bsdf/{name}/albedo"] = _h(bsdf.albedo(wo))
        out[f"bsdf/{name}/flags"] = _h(bsdf.roughness(), bsdf.is_delta(), bsdf.has_transmission, bsdf.kind,
                                       bsdf.may_have_delta)
        rho = bsdf.albedo(wo)
        out[f"bsdf/{name}/proxy"] = _h(*proxy_weights(bsdf, wo, rho))
        # the specialised table (what the renderer uses with Pipeline specialisation)
        table.specialize(dispatch=False, delta=False, textures=False, ids_valid=True)
        if bool((mid >= 0).all()):
            b2 = table.gather(mid, uv, in_range=True, n_rel=n_rel)
            f2, p2 = b2.eval_pdf(wo, wi)
            bs2 = b2.sample(wo, u1, u2)
            out[f"bsdf/{name}/specialized"] = _h(f2, p2, bs2.wi, bs2.weight, bs2.pdf, b2.albedo(wo), b2.is_delta())
    return out


def _box_scene(names, size: int):
    from torch_restcv.scene.builtin import cornell_box_dict

    d = cornell_box_dict("diffuse", size, size, 4)
    for surface, name in zip(_SURFACES, names):
        d[surface]["bsdf"] = MATERIALS[name]
    return trc.load_scene(d)


def frame_hashes(size: int = 12, seeds=(0, 1, 2, 3, 4, 5), frames: int = 2, methods=METHODS) -> dict:
    """``frame/...`` entries: colour bytes of every method on the random scenes and the boxes."""
    from torch_restcv.scene.features import SceneFeatures

    out = {}
    scenes = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            rs = generate_scene(seed, tmp, width=size, height=size, delta_lights=seed % 3 == 2)
            scenes.append((f"random{seed}", rs.load(), rs.animation))
        for name, mats in BOXES.items():
            scenes.append((name, _box_scene(mats, size), None))
        scenes.append(("cornell_diffuse", trc.scenes.cornell_box(width=size, height=size, max_depth=3), None))
        for sname, scene, anim in scenes:
            f = SceneFeatures.of(scene)
            out[f"features/{sname}"] = _h(f.has_glossy, f.has_delta, f.material_types)
            for method in methods:
                cfg = trc.RenderConfig(method=method, seed=7, aovs=[], threads=1, width=size, height=size,
                                       max_depth=3)
                r = trc.Renderer(scene, cfg, animation=anim)
                for k in range(frames):
                    fr = r.render_frame()
                    out[f"frame/{sname}/{method}/{k}"] = _h(fr.color)
                print(f"  {sname} {method}", file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--save", type=Path, help="write the hashes to this JSON file")
    p.add_argument("--check", type=Path, help="compare with the hashes in this JSON file")
    p.add_argument("--quick", action="store_true", help="BSDF outputs only (no frames)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    hashes = bsdf_hashes()
    if not a.quick:
        hashes.update(frame_hashes())
    print(f"{len(hashes)} hashes ({sum(k.startswith('frame/') for k in hashes)} frames)")
    if a.save:
        a.save.write_text(json.dumps(hashes, indent=1, sort_keys=True))
    if a.check:
        ref = json.loads(a.check.read_text())
        keys = sorted(set(hashes) & set(ref))
        bad = [k for k in keys if hashes[k] != ref[k]]
        missing = sorted(set(ref) - set(hashes)) if not a.quick else []
        for k in bad:
            print(f"DIFFERS {k}")
        for k in missing:
            print(f"MISSING {k}")
        print(f"{len(keys) - len(bad)}/{len(keys)} identical" + (f", {len(missing)} missing" if missing else ""))
        return 1 if bad or missing else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
