"""Compact reservoirs (``pt_reuse.compact_reservoirs``, ``di.compact_vbuffer``, docs/methods.md "Compact
reservoirs"): the bytes-per-pixel stat of every reuse method and its halving, the encode / decode round trips
within their stated bounds, ReSTIR DI's frames with its V-buffer compact bit for bit those without, and the
unbiasedness of restir_pt and restcv with the compact layout on a random scene."""
from __future__ import annotations

import pytest
import torch

import torch_restcv as trc
from torch_restcv.integrators.vbuffer import CompactVBuffer
from torch_restcv.methods import METHODS, method_info
from torch_restcv.reservoir import CompactPathReservoir, stochastic_bf16
from torch_restcv.sampling.rng import mix32
from torch_restcv.testing import generate_scene
from torch_restcv.testing.reuse_settings import assert_setting_unbiased
from torch_restcv.testing.sequences import small_config

RES = 10


def _frames(method, n=2, res=RES, animation=None, **pt):
    cfg = small_config(method, res, max_depth=4, pt_reuse=pt) if method_info(method).cv_mode is not None or \
        method == "restir_pt" else small_config(method, res, max_depth=4)
    r = trc.Renderer(trc.scenes.cornell_box(width=res, height=res), cfg, animation=animation)
    for _ in range(n):
        fr = r.render_frame()
    return r, fr


def test_bytes_per_pixel_of_every_reuse_method():
    for m in METHODS:
        r, fr = _frames(m, n=1)
        if method_info(m).reuses == "none":
            assert "reservoir.bytes_per_pixel" not in fr.stats, m
            continue
        assert fr.stats["reservoir.bytes_per_pixel"] > 0, m


@pytest.mark.parametrize("method", ["restir_pt", "restcv"])
def test_compact_halves_the_path_state(method):
    """The path state (reservoir + V-buffer) at most half; with ``direct: reservoir`` (no DI state) the whole."""
    _, plain = _frames(method, direct="reservoir")
    _, comp = _frames(method, direct="reservoir", compact_reservoirs=True)
    a, b = plain.stats["reservoir.bytes_per_pixel"], comp.stats["reservoir.bytes_per_pixel"]
    assert a == plain.stats["reservoir.path_bytes_per_pixel"] == 188.0      # 115 B reservoir + 73 B V-buffer (its t beside depth)
    assert b <= 0.5 * a, (a, b)
    assert b == {"restir_pt": 80.0, "restcv": 92.0}[method]                  # docs/methods.md table
    _, di_plain = _frames(method)                                            # with ReSTIR DI's own state beside
    _, di = _frames(method, compact_reservoirs=True)                         # (its V-buffer compact too)
    assert di.stats["reservoir.path_bytes_per_pixel"] == b < di.stats["reservoir.bytes_per_pixel"]
    assert di.stats["reservoir.bytes_per_pixel"] <= 0.5 * di_plain.stats["reservoir.bytes_per_pixel"]


_MOVING = {"camera": {"dolly": {"start": [0.0, 1.0, 3.4], "end": [0.1, 1.05, 3.3], "frames": 3}},
           "objects": {"short_box": {"keyframes": [{"frame": 0}, {"frame": 3, "translate": [-0.1, 0.0, 0.1]}]}}}


def _di_frames(scene, method, compact, animation, frames=4, max_depth=4, size=(RES, RES)):
    cfg = small_config(method, size[0], height=size[1], max_depth=max_depth, di={"compact_vbuffer": compact})
    r = trc.Renderer(scene, cfg, animation=animation)
    return r, [r.render_frame() for _ in range(frames)]


@pytest.mark.parametrize("method", ["restir_di", "restcv_di"])
def test_di_compact_vbuffer_frames_bit_for_bit(method):
    """ReSTIR DI keeps triangle + barycentrics and shades last frame's V-buffer again, in last frame's scene
    and camera (shapes and camera move here): every frame equals the full V-buffer's, bit for bit, and the
    state is a sixth of the size (the 290-B shading cache -> 12 B)."""
    scene = trc.scenes.cornell_box(width=RES, height=RES)
    r_full, full = _di_frames(scene, method, False, _MOVING)
    r_comp, comp = _di_frames(scene, method, True, _MOVING)
    assert r_comp.state.surface is None and isinstance(r_comp.state.compact, CompactVBuffer)
    assert r_full.state.compact is None
    assert all(c.stats["di.temporal_reused"] > 0.5 for c in comp[1:])        # the history is read
    for a, b in zip(full, comp):
        assert torch.equal(a.color, b.color)
    assert "time.di.previous_surface" in comp[-1].stats and "time.di.previous_surface" not in full[-1].stats
    assert full[-1].stats["reservoir.bytes_per_pixel"] == 331.0               # docs/methods.md
    assert comp[-1].stats["reservoir.bytes_per_pixel"] == 56.0                # 44-B reservoir + 12-B V-buffer


@pytest.mark.parametrize("seed,lights", [(3, "all"), (5, "textured"), (6, "environment+delta")])
def test_di_compact_vbuffer_bit_for_bit_on_random_scenes(seed, lights, tmp_path):
    """Generated scenes with motion (every kind of light, textured emitters, an environment with delta lights;
    their drawn materials): the re-shaded V-buffer (textures, two-sided frames, the CV's proxy) is the kept one."""
    rs = generate_scene(seed, tmp_path, width=12, height=10, motion=True, frames=3, lights=lights)
    scene = trc.load_scene(str(rs.xml))
    for method in ("restir_di", "restcv_di"):
        kw = dict(frames=3, max_depth=rs.max_depth, size=(rs.width, rs.height))
        _, full = _di_frames(scene, method, False, rs.animation, **kw)
        _, comp = _di_frames(scene, method, True, rs.animation, **kw)
        assert comp[-1].stats["di.temporal_reused"] > 0.3, (seed, lights, method)   # the history is read
        for a, b in zip(full, comp):
            assert torch.equal(a.color, b.color), (seed, lights, method)


def test_stochastic_rounding_bounds_and_mean():
    g = torch.Generator().manual_seed(3)
    x = torch.cat([torch.randn(4000, generator=g) * 10.0 ** torch.randint(-30, 30, (4000,), generator=g),
                   torch.tensor([0.0, -0.0, 1.0, -2.0, 3.3e38, 1e-41])])
    n = 512
    bits = mix32(torch.arange(n * x.numel()).reshape(n, -1)) >> 16
    r = stochastic_bf16(x.expand(n, -1).contiguous(), bits).float()
    # one bfloat16 step at most: 2^-7 |x|, or the subnormal step 2^-133 below 2^-126
    assert (r - x).abs().le(torch.clamp_min(2.0 ** -7 * x.abs(), 2.0 ** -133)).all()
    assert torch.equal(r[:, -6:-2], x[-6:-2].expand(n, -1))                  # representable values exact
    lo = stochastic_bf16(x, torch.zeros_like(x, dtype=torch.int64)).float()      # toward zero
    hi = stochastic_bf16(x, torch.full_like(x, 0xFFFF, dtype=torch.int64)).float()  # away from zero
    assert ((r == lo) | (r == hi)).all()                                      # only the two neighbours
    ok = hi != lo
    p = ((x - lo) / (hi - lo))[ok].double()                                   # P(away) of an unbiased rounding
    ups = (r == hi)[:, ok].double().sum(0)
    z = (ups - n * p) / (n * p * (1 - p)).sqrt().clamp_min(1e-12)
    assert float((ups - n * p).sum() / (n * p * (1 - p)).sum().sqrt()) ** 2 < 16     # pooled: E[r] = x
    mid = (p > 0.05) & (p < 0.95)
    assert z[mid].abs().max() < 6.0, float(z[mid].abs().max())


@pytest.mark.parametrize("method", ["restir_pt", "restcv"])
def test_reservoir_and_vbuffer_round_trips(method):
    """Every path field exact, p̂ exact, W / f / F within one bfloat16 step, M exact (integer counts);
    the V-buffer bit for bit, with moving shapes and camera (decoded in the frame's own scene)."""
    anim = {"camera": {"dolly": {"start": [0.0, 1.0, 3.4], "end": [0.1, 1.05, 3.3], "frames": 2}},
            "objects": {"short_box": {"keyframes": [{"frame": 0}, {"frame": 2, "translate": [-0.1, 0.0, 0.1]}]}}}
    r, _ = _frames(method, n=2, animation=anim, direct="reservoir")
    res = r.state.reservoir
    key = torch.arange(res.W.shape[0])
    c = res.compact(key, values=method != "restir_pt")
    assert isinstance(c, CompactPathReservoir)
    d = c.decode()
    for f in ("key", "n", "nee_end", "env_end", "delta_end", "rc", "rc_prim", "rc_bary", "rc_wi", "rc_L", "light_pdf",
              "jac_pk", "jac_pr", "jac_geo"):
        assert torch.equal(getattr(d.sample, f), getattr(res.sample, f)), f
    assert torch.equal(d.target(), res.target()) and torch.equal(d.M, res.M)
    step = lambda v: 2.0 ** -7 * v.abs()  # noqa: E731
    assert ((d.W - res.W).abs() <= step(res.W)).all()
    if method == "restcv":
        assert ((d.f - res.f).abs() <= step(res.f)).all() and ((d.F - res.F).abs() <= step(res.F)).all()
    v = CompactVBuffer.encode(r.state.prim).decode(r.ctx, r.state.camera, RES, RES)
    for f in ("valid", "p", "ng", "ns", "wo", "prim", "bary", "depth"):
        assert torch.equal(getattr(v, f), getattr(r.state.prim, f)), f
    assert c.key.dtype == c.code.dtype == torch.int32 and c.W.dtype == torch.bfloat16 and c.M.dtype == torch.float16


def test_compact_frames_stay_close_and_precision_adds_nothing():
    """Compact frames are the float32 frames up to the rounding of W, f, F (no systematic change), and
    ``precision: float16`` leaves a compact state as it is."""
    _, a = _frames("restcv", n=3)
    _, b = _frames("restcv", n=3, compact_reservoirs=True)
    assert (a.color - b.color).abs().max() < 0.05 * a.color.abs().max()
    cfg = small_config("restcv", RES, max_depth=4, precision="float16", pt_reuse={"compact_reservoirs": True})
    r = trc.Renderer(trc.scenes.cornell_box(width=RES, height=RES), cfg)
    r.render_frame()
    assert isinstance(r.state.reservoir, CompactPathReservoir) and r.state.reservoir.store(torch.float16) is r.state.reservoir


def test_paths_too_long_for_the_packed_code_are_refused():
    cfg = small_config("restir_pt", RES, max_depth=3000, pt_reuse={"compact_reservoirs": True})
    with pytest.raises(trc.ConfigError, match="2048"):
        trc.Renderer(trc.scenes.cornell_box(width=RES, height=RES), cfg)


@pytest.mark.parametrize("seed,method", [(7, "restir_pt"), (7, "restcv")])
def test_compact_unbiased_on_random_scene(seed, method, tmp_path):
    """Scene 7 moves (camera and objects): the V-buffer is decoded in last frame's scene."""
    fr = assert_setting_unbiased(seed, method, {"compact_reservoirs": True}, tmp_path)
    assert fr.stats["reservoir.path_bytes_per_pixel"] <= 92.0
