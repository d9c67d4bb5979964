"""Built-in scenes, as Mitsuba-3-style dicts (so the very same description renders in Mitsuba).

``cornell_box_dict(variant)`` returns a plain dict in ``mi.load_dict`` format, except that every
``to_world`` is a (4, 4) nested list (``scripts/make_references.py`` converts it for Mitsuba).
``cornell_box(variant)`` loads it into a :class:`~torch_restcv.scene.scene.Scene`.

Variants:
  * ``diffuse``: the classic box (Bitterli's colours and light), all Lambertian.
  * ``glossy``:  rough gold tall box (GGX alpha 0.15), rough aluminium back wall (alpha 0.3).
  * ``plastic``: smooth plastic tall box, rough plastic short box (alpha 0.1) and floor (alpha 0.3).
  * ``chromatic``: saturated walls (red, green, blue back wall) lit by two saturated ceiling lights,
    one red and one blue, instead of the warm white one: the colour-dependent case where a scalar
    (luminance) target p_hat and one control-variate ratio for all channels are weakest (the
    ReSTCV ablation, configs/bench/restcv_modes.yaml). Not in ``CORNELL_VARIANTS`` (those share
    Bitterli's single light and have Mitsuba references in tests/data); see ``ALL_CORNELL_VARIANTS``.
"""
from __future__ import annotations

from typing import Any

from ..errors import ConfigError
from ..scene_names import ALL_CORNELL_VARIANTS, CORNELL_VARIANTS
from .transforms import look_at, rotate, scale, translate

__all__ = ["cornell_box_dict", "cornell_box", "CORNELL_VARIANTS", "ALL_CORNELL_VARIANTS"]


_WHITE = [0.725, 0.71, 0.68]
_RED = [0.63, 0.065, 0.05]
_GREEN = [0.14, 0.45, 0.091]
_LIGHT = [17.0, 12.0, 4.0]
# chromatic: saturated reflectances and lights (each light about half of _LIGHT's luminous power).
_SAT_RED, _SAT_GREEN, _SAT_BLUE = [0.8, 0.03, 0.03], [0.03, 0.7, 0.03], [0.04, 0.08, 0.75]
_RED_LIGHT, _BLUE_LIGHT = [40.0, 1.0, 1.0], [1.0, 2.0, 60.0]
# Complex IORs at the RGB primaries (Mitsuba-style values for gold and aluminium).
_AU_ETA, _AU_K = [0.143119, 0.374957, 1.44248], [3.98316, 2.38572, 1.60322]
_AL_ETA, _AL_K = [1.65746, 0.880369, 0.521229], [9.22387, 6.26952, 4.837]


def _diffuse(rgb) -> dict[str, Any]:
    return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(rgb)}}}


def _m(x) -> list[list[float]]:
    return [[float(v) for v in row] for row in x]


def cornell_box_dict(variant: str = "diffuse", width: int = 256, height: int = 256, max_depth: int = 8) -> dict[str, Any]:
    """The Cornell box as a Mitsuba-style scene dict. Box spans [-1, 1]^3, camera at z = 3.9."""
    if variant not in ALL_CORNELL_VARIANTS:
        raise ConfigError(f"cornell_box: variant must be one of {', '.join(ALL_CORNELL_VARIANTS)}, got {variant!r}")
    short_box, tall_box, floor, back = _diffuse(_WHITE), _diffuse(_WHITE), _diffuse(_WHITE), _diffuse(_WHITE)
    if variant == "glossy":
        tall_box = {"type": "twosided", "bsdf": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.15,
                                                 "eta": {"type": "rgb", "value": _AU_ETA}, "k": {"type": "rgb", "value": _AU_K}}}
        back = {"type": "twosided", "bsdf": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.3,
                                             "eta": {"type": "rgb", "value": _AL_ETA}, "k": {"type": "rgb", "value": _AL_K}}}
    elif variant == "plastic":
        tall_box = {"type": "twosided", "bsdf": {"type": "plastic", "int_ior": 1.5, "ext_ior": 1.0,
                                                 "diffuse_reflectance": {"type": "rgb", "value": [0.2, 0.3, 0.7]}}}
        short_box = {"type": "twosided", "bsdf": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.1,
                                                  "int_ior": 1.5, "ext_ior": 1.0,
                                                  "diffuse_reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.2]}}}
        floor = {"type": "twosided", "bsdf": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.3,
                                              "int_ior": 1.5, "ext_ior": 1.0,
                                              "diffuse_reflectance": {"type": "rgb", "value": _WHITE}}}
    walls = {"red": _diffuse(_RED), "green": _diffuse(_GREEN)}
    if variant == "chromatic":
        walls = {"red": _diffuse(_SAT_RED), "green": _diffuse(_SAT_GREEN)}
        back = _diffuse(_SAT_BLUE)
    d = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth)},
        "sensor": {
            "type": "perspective",
            "fov": 39.3,
            "fov_axis": "x",
            "to_world": _m(look_at([0, 0, 3.9], [0, 0, 0], [0, 1, 0])),
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": "box"}},
        },
        "floor": {"type": "rectangle", "to_world": _m(translate([0, -1, 0]) @ rotate([1, 0, 0], -90)), "bsdf": floor},
        "ceiling": {"type": "rectangle", "to_world": _m(translate([0, 1, 0]) @ rotate([1, 0, 0], 90)), "bsdf": _diffuse(_WHITE)},
        "back": {"type": "rectangle", "to_world": _m(translate([0, 0, -1])), "bsdf": back},
        "green_wall": {"type": "rectangle", "to_world": _m(translate([1, 0, 0]) @ rotate([0, 1, 0], -90)), "bsdf": walls["green"]},
        "red_wall": {"type": "rectangle", "to_world": _m(translate([-1, 0, 0]) @ rotate([0, 1, 0], 90)), "bsdf": walls["red"]},
        "short_box": {"type": "cube", "to_world": _m(translate([0.335, -0.7, 0.38]) @ rotate([0, 1, 0], -17) @ scale(0.3)), "bsdf": short_box},
        "tall_box": {"type": "cube", "to_world": _m(translate([-0.33, -0.4, -0.28]) @ rotate([0, 1, 0], 18.25) @ scale([0.3, 0.61, 0.3])), "bsdf": tall_box},
        "light": {
            "type": "rectangle",
            "to_world": _m(translate([0, 0.99, 0.01]) @ rotate([1, 0, 0], 90) @ scale([0.23, 0.19, 0.19])),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": _LIGHT}},
        },
    }
    if variant == "chromatic":
        # Two lights side by side where the one was (same height, facing down), red left, blue right.
        black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
        del d["light"]
        for name, x, rgb in (("light_red", 0.35, _RED_LIGHT), ("light_blue", -0.35, _BLUE_LIGHT)):
            d[name] = {"type": "rectangle", "bsdf": black, "emitter": {"type": "area", "radiance": {"type": "rgb", "value": rgb}},
                       "to_world": _m(translate([x, 0.99, 0.01]) @ rotate([1, 0, 0], 90) @ scale([0.12, 0.19, 0.19]))}
    return d


def cornell_box(variant: str = "diffuse", width: int = 256, height: int = 256, max_depth: int = 8, device="cpu"):
    """The built-in Cornell box, loaded (see :func:`cornell_box_dict`)."""
    from .loader import load_scene  # local import: the loaders import nothing from here

    return load_scene(cornell_box_dict(variant, width, height, max_depth), device=device)
