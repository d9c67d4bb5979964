"""Negative radiance of the control-variate estimators (``RenderConfig.negative``, integrators/output.py).

The scene makes the CV modes go negative: a tiny light of radiance 3e5 beside a dim large one, a
near-mirror back wall (GGX alpha 0.001) and a second floor quad coincident with the first. With
``negative: keep`` the frames have negative values and their mean is the ``pt`` reference; with the
default ``clamp`` no value is negative, the clamped image is exactly max(0, raw), ``frame.stats
["negative"]`` counts what changed, and the clamp's bias (upwards, E[max(0, -X)]) is measured and
bounded (docs/negative-pixels.md).
"""
import math

import pytest
import torch

import torch_restcv as trc
from torch_restcv.scene.transforms import rotate, scale, translate
from torch_restcv.testing.cache import reference

RES = 24
DEPTH = 4


def _m(x):
    return [[float(v) for v in row] for row in x]


def negative_scene(res=RES):
    """The Cornell box with a tiny 3e5 light, a dim large light, a near-mirror back wall and coincident floor quads."""
    d = trc.scenes.cornell_box_dict("diffuse", width=res, height=res, max_depth=DEPTH)
    d["light"]["to_world"] = _m(translate([0.3, 0.97, 0.2]) @ rotate([1, 0, 0], 90) @ scale([0.01, 0.01, 0.01]))
    d["light"]["emitter"]["radiance"]["value"] = [3e5, 3e5, 3e5]
    d["dim_light"] = {"type": "rectangle", "to_world": _m(translate([0, 0.98, -0.3]) @ rotate([1, 0, 0], 90) @ scale([0.8, 0.6, 1])),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}},
                      "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}}
    d["back"]["bsdf"] = {"type": "roughconductor", "distribution": "ggx", "alpha": 0.001}
    d["floor_coincident"] = {"type": "rectangle", "to_world": d["floor"]["to_world"],
                             "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.8]}}}
    return trc.load_scene(d)


def _cfg(method="restcv", **kw):
    return trc.RenderConfig(**{"method": method, "width": RES, "height": RES, "max_depth": DEPTH, "aovs": [], "threads": 1, **kw})


def _last(scene, cfg, frames):
    r = trc.Renderer(scene, cfg)
    for _ in range(frames):
        f = r.render_frame()
    return f


def test_clamp_is_max0_of_the_raw_estimate_and_counted():
    scene = negative_scene()
    keep = _last(scene, _cfg(negative="keep", aovs=["color_raw"], seed=5), 4)
    clamp = _last(scene, _cfg(aovs=["color_raw"], seed=5), 4)          # default policy: clamp
    raw = keep.color
    neg = raw < 0
    assert int(neg.sum()) > 0 and float(raw.min()) < 0                  # the scene does go negative
    assert torch.equal(keep.aovs["color_raw"], raw) and torch.equal(clamp.aovs["color_raw"], raw)   # same seed
    assert torch.equal(clamp.color, raw.clamp_min(0)) and bool((clamp.color >= 0).all())
    for st in (keep.stats["negative"], clamp.stats["negative"]):
        assert st["pixels"] == int(neg.any(-1).sum()) and st["channels"] == int(neg.sum())
        assert st["mass"] == pytest.approx(float((-raw.double()).clamp_min(0).sum()), rel=1e-9)
        assert st["min"] == pytest.approx(float(raw.min()))
    assert keep.stats["negative"]["policy"] == "keep" and clamp.stats["negative"]["policy"] == "clamp"
    # What the clamp adds to the image is exactly the counted mass.
    assert float(clamp.color.double().sum() - raw.double().sum()) == pytest.approx(clamp.stats["negative"]["mass"], rel=1e-6)
    # Without the AOV asked for there is none; pt never goes negative (nothing counted).
    assert "color_raw" not in _last(scene, _cfg(), 1).aovs
    st = _last(scene, _cfg("pt", spp=2), 1).stats["negative"]
    assert st["pixels"] == 0 and st["mass"] == 0.0
    with pytest.raises(trc.ConfigError, match="negative"):
        trc.RenderConfig(negative="abs")


@pytest.mark.slow
@pytest.mark.parametrize("method", ["restcv", "stcv"])
def test_keep_is_unbiased_and_the_clamp_bias_is_bounded(method):
    """16 independent sequences of 6 frames. keep: image total and 8 x 8 blocks within 4 / 5 standard
    errors of the reference. clamp: biased upwards by the counted mass, which stays below 5 % of the
    image total on this scene (measured here: 0.8 % for restcv, 1.9 % for stcv; docs/negative-pixels.md)."""
    n, frames, b = 16, 6, 8
    scene = negative_scene()
    ref = reference(scene, _cfg("pt"), spp=2048, passes=32)
    raws, masses = [], []
    for s in range(n):
        r = trc.Renderer(scene, _cfg(method, seed=300 + s, aovs=["color_raw"]))
        for _ in range(frames):
            f = r.render_frame()
        raws.append(f.aovs["color_raw"].double())
        masses.append(f.stats["negative"]["mass"])
        assert bool((f.color >= 0).all())
    x = torch.stack(raws)
    rc, rv = ref.color.double(), ref.variance.double()

    def blocks(t):
        return t.reshape(*t.shape[:-3], RES // b, b, RES // b, b, 3).sum((-4, -2)).flatten(-3)

    xb = blocks(x)
    zb = (xb.mean(0) - blocks(rc)) / torch.sqrt(xb.var(0) / n + blocks(rv))
    tot = x.sum((1, 2, 3))
    z_tot = float((tot.mean() - rc.sum()) / torch.sqrt(tot.var() / n + rv.sum()))
    neg_frac = float((x < 0).double().mean())
    bias = sum(masses) / n / float(rc.sum())          # E[clamp] - E[raw] = E[mass], relative to the image total
    print(f"{method}: negative channels {neg_frac:.3f}, raw z_total={z_tot:+.2f}, worst block |z|={float(zb.abs().max()):.2f}; "
          f"clamp bias +{100 * bias:.2f} % of the image total")
    assert neg_frac > 0.005
    assert abs(z_tot) < 4.0 and float(zb.abs().max()) < 5.0
    assert 0.0 < bias < 0.05
