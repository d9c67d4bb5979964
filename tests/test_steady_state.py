"""Steady state: every reuse method stays unbiased once its recursions have converged.

The other statistical tests look at frames 3-4 of a sequence, where the centre weight k of the CV
modes is still 1.10-1.24 (its fixed point is 1.6, docs/algorithm.md 2.5) and the confidences M are below
the temporal cap. Here each sequence runs FRAMES = 24 frames and the test asserts that k sits at its
fixed point (closed form of ``cv.center_weight_closed_form``) and that M sits at the cap
(history x M_c) on most pixels before it looks at the image. The scene has every kind of pixel the
reuse passes must not mis-weight:

* image borders: a wider field of view than the box, so a ring of pixels has no primary hit (no
  reservoir), and a reuse radius (10 px) at which many neighbours fall off screen;
* dark regions: a black quad on the back wall (p̂ = 0, empty reservoirs) and, with max_depth 3 and
  direct light from ReSTIR DI, the path reservoirs hold length-3 paths only, which many pixels lack;
* a moving occluder: the short box jumps 0.25 between two positions every frame, so pixels on both of
  its sides are disoccluded (fresh reservoirs) every frame, and temporal shifts go into last frame's
  geometry; glossy gold / aluminium surfaces exercise the replay part of the hybrid shift.

Test: per sequence the mean of the last WINDOW = 4 frames (two at each occluder position), whose
expectation is the mean of the two positions' ``pt`` references (pixel centres, no jitter;
``torch_restcv.testing.cache.reference``, 1024 spp). z of the image total and of 8 x 8 block sums, with standard errors
from the spread of the NSEQ independent sequences (replicas) plus the references' own. Where
the window means are Gaussian, z is t-distributed with NSEQ - 1 = 63 degrees of freedom; the bounds
(total < 4, each of the 27 block-channel sums < 5) then have false-alarm rates P(|t_63| > 4) = 0.02 %
and 27 P(|t_63| > 5) = 0.01 % per method. The total must also detect a 1 % bias of the image and 3 %
of its reuse part (torch_restcv.testing.power), which sets NSEQ. ``negative: keep``: the raw estimate (the default clamp is biased by design,
tests/test_negative_pixels.py).

``const_ratio`` with one update round is ``restcv`` with r_ij = 1 (unbiased, torch_restcv/cv.py) and
with U > 1 biased by design (tests/test_restcv.py); it is not repeated here.
"""
import dataclasses
import math

import pytest
import torch

import torch_restcv as trc
from torch_restcv.cv import center_weight_closed_form
from torch_restcv.scene.animation import parse_animation
from torch_restcv.scene.transforms import scale, translate
from torch_restcv.testing.cache import reference
from torch_restcv.testing.power import assert_power_of_total, emitted_image
from torch_restcv.testing.sequences import small_config

RES = 24
FRAMES = 24          # k and M have converged by then (asserted)
WINDOW = 4           # frames averaged per sequence (the last ones; two per occluder position)
NSEQ = 64            # independent sequences per method (the replicas of one render; the power bar)
NSEQ_STCV = 192      # stcv's estimate is the noisiest: 3x the sequences (its case is an xfail, see below)
BLOCK = 8
RADIUS = 10.0        # px: neighbours at up to 10 px in a 24 px image, many off screen
DX = 0.25            # the occluder's jump (world units; the box spans 2)
ANIMATION = {"objects": {"short_box": {"keyframes": [{"frame": f, "translate": [DX * (f % 2), 0, 0]}
                                                     for f in range(FRAMES)]}}}
PT_MODES = ["restir_pt", "decoupled", "stcv", "restcv"]
DI_MODES = ["restir_di", "restcv_di"]


def _m(x):
    return [[float(v) for v in row] for row in x]


def _scene():
    d = trc.scenes.cornell_box_dict("glossy", width=RES, height=RES, max_depth=3)
    d["sensor"]["fov"] = 46.0    # the box fills ~70 % of the image: a ring of misses at the borders
    d["dark"] = {"type": "rectangle", "to_world": _m(translate([0.45, 0.3, -0.99]) @ scale([0.4, 0.4, 1.0])),
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}}
    return trc.load_scene(d)


def _depth(method):
    return 2 if method in DI_MODES else 3


def _cfg(method, seed=0):
    return small_config(method, RES, max_depth=_depth(method), seed=seed, pt_reuse={"radius": RADIUS},
                        di={"radius": RADIUS})


def _reference(scene, method):
    """Expectation of the window mean: the two occluder positions' ``pt`` references, averaged."""
    anim = parse_animation(ANIMATION)
    cols, vars_, emitted = [], [], []
    for f in (FRAMES - 2, FRAMES - 1):
        v, n = anim.vertices_at(f, scene)
        posed = dataclasses.replace(scene, vertices=v, normals=n)
        cfg = trc.RenderConfig(width=RES, height=RES, max_depth=_depth(method), aovs=[], threads=1)
        ref = reference(posed, cfg, spp=1024, passes=32)
        cols.append(ref.color.double())
        vars_.append(ref.variance.double())
        emitted.append(torch.from_numpy(emitted_image(posed, cfg)))
    return (cols[0] + cols[1]) / 2, (vars_[0] + vars_[1]) / 4, (emitted[0] + emitted[1]) / 2


def _run(method):
    """NSEQ independent sequences, rendered as the replicas of one sequence (``RenderConfig.replicas``:
    no reuse across replicas, tests/test_replicas.py): window means (NSEQ, H, W, 3), and the final
    stats and reservoirs of all of them."""
    scene = _scene()
    nseq = NSEQ_STCV if method == "stcv" else NSEQ
    r = trc.Renderer(scene, _cfg(method, seed=1000).model_copy(update={"replicas": nseq}), animation=ANIMATION)
    acc = torch.zeros(nseq, RES, RES, 3, dtype=torch.float64)
    for f in range(FRAMES):
        fr = r.render_frame()
        assert all(v == 0 for v in fr.stats["nonfinite"].values()), (method, f, fr.stats["nonfinite"])
        if f >= FRAMES - WINDOW:
            acc += fr.color.double()
    state = r._pt_state if method in PT_MODES else r._di_state
    info = dict(stats=fr.stats, M=state.reservoir.M, W=state.reservoir.W,
                valid=state.prim.valid if method in PT_MODES else state.surface.valid)
    return acc / WINDOW, info


def _z(x, ref, ref_var):
    """(z of the image total, (B,) z of block sums) of the mean of ``x`` (n, H, W, 3)."""
    n, b = x.shape[0], RES // BLOCK

    def blocks(t):
        return t.reshape(*t.shape[:-3], b, BLOCK, b, BLOCK, 3).sum((-4, -2)).flatten(-3)

    xb, rb, vb = blocks(x), blocks(ref), blocks(ref_var)
    ok = (xb.var(0) + vb) > 0
    zb = (xb.mean(0) - rb)[ok] / torch.sqrt(xb.var(0)[ok] / n + vb[ok])
    tot = x.sum((1, 2, 3))
    z_tot = (tot.mean() - ref.sum()) / torch.sqrt(tot.var() / n + ref_var.sum())
    return float(z_tot), zb


@pytest.fixture(scope="module")
def scene():
    return _scene()


# Found by the power bar (2026-12-24): with enough sequences to see a 1 % bias, stcv at steady state is
# biased near the moving occluder: the two bottom blocks (the floor beside the short box) come out 16 %
# high, z = +6.5 / +7.4 over 224 sequences, with a smooth (not heavy-tailed) spread; restcv and
# decoupled on the same sequences, and stcv with the occluder held still (z within 2.4), pass; stcv
# with temporal reuse only stays biased (z +7.1), with spatial reuse only, or temporal reuse with the
# random_replay shift, it does not. Strict:
# the case fails once the bias is fixed, so that the mark goes with it. docs/methods.md, "Known bias".
STCV_MOVING_BIAS = pytest.mark.xfail(strict=True, reason="stcv biased at steady state beside a moving occluder "
                                     "(docs/methods.md, Known bias)")


@pytest.mark.slow
@pytest.mark.parametrize("method", [pytest.param(m, marks=STCV_MOVING_BIAS) if m == "stcv" else m
                                    for m in PT_MODES + DI_MODES])
def test_unbiased_at_steady_state(method, scene):
    x, info = _run(method)
    ref, ref_var, emitted = _reference(scene, method)
    valid = info["valid"]
    n_valid = int(valid.sum())
    # ---- The scene has what the docstring promises: misses, empty reservoirs, disocclusions ----------
    nseq = x.shape[0]
    assert nseq * RES * RES - n_valid > 0.15 * nseq * RES * RES          # image borders without a hit
    empty = float(((info["W"] == 0) & valid).sum()) / n_valid
    assert empty > 0.05, empty                                           # dark: empty reservoirs
    if method in PT_MODES:
        reused = info["stats"]["restir_pt.temporal_reused"]
        assert 0.5 * n_valid < reused < n_valid - 10, (reused, n_valid)  # disoccluded pixels every frame
    # ---- Converged: M at the temporal cap (history x M_c; the fresh M_c is 1 in both integrators) -----
    cap = 20.0
    at_cap = float((info["M"][valid] >= cap - 1e-3).float().mean())
    # ---- ... and k at its fixed point (restcv applies it; stcv runs the recursion but merges with 1) ------
    if method in ("stcv", "restcv"):
        k_star = center_weight_closed_form(0.8 * 3)[0]
        assert k_star == pytest.approx(1.6, abs=1e-3)
        assert info["stats"]["restir_pt.center_weight"][0] == pytest.approx(k_star, abs=1e-3)
    z_tot, zb = _z(x, ref, ref_var)
    print(f"{method} steady state (frames {FRAMES - WINDOW}-{FRAMES - 1}): z_total={z_tot:+.2f}, "
          f"worst block |z|={float(zb.abs().max()):.2f} of {zb.numel()}, M at cap on {at_cap:.2f} of the hit pixels, "
          f"empty reservoirs {empty:.2f}")
    assert at_cap > 0.5, at_cap
    assert abs(z_tot) < 4.0, (method, z_tot)
    assert float(zb.abs().max()) < 5.0, (method, zb)
    # ---- ... and the power to see a bias: 1 % of the image, 3 % of its reuse part (testing.power) ------
    assert_power_of_total(x, ref, ref_var, emitted, 4.0, f"{method} steady state")
