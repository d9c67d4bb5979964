"""The guard functions of torch_restcv.numerics / reservoir, debug mode, and reduced-precision storage."""
import doctest
import warnings

import pytest
import torch

import torch_restcv as trc
from torch_restcv import numerics
from torch_restcv.reservoir import PathReservoir, resample_paths as pt_resample
from torch_restcv.numerics import (F32_MAX, GuardStats, balance_heuristic, finite_or_zero, jacobian_valid, pack,
                                   positive_or_zero, safe_div, safe_normalize, saturate_f32, storage_dtype, unpack)
from torch_restcv.reservoir import Reservoir, finalize_gris, finalize_ris, resample, update
from torch_restcv.scene.builtin import cornell_box_dict
from torch_restcv.shift import PathSample

NAN, INF = float("nan"), float("inf")


def test_doctests():
    assert doctest.testmod(numerics).failed == 0


# ---- guard functions -----------------------------------------------------------------------------
def test_safe_div_and_positive_or_zero():
    a = torch.tensor([1.0, 1.0, 0.0, 1.0, NAN, 1e30])
    b = torch.tensor([2.0, 0.0, 0.0, INF, 1.0, 1e-30])
    assert safe_div(a, b).tolist() == [0.5, 0.0, 0.0, 0.0, 0.0, 0.0]   # 1e60 overflows float32 -> 0
    x = torch.tensor([1.0, 0.0, -1.0, NAN, INF, -INF, 1e-40])
    assert positive_or_zero(x).tolist() == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, pytest.approx(1e-40, rel=1e-2)]


def test_balance_heuristic_zero_over_zero():
    a = torch.tensor([0.0, 1.0, 2.0, NAN, INF, -1.0, 3e38, 1e-45])
    b = torch.tensor([0.0, 0.0, 2.0, 1.0, 1.0, 1.0, 3e38, 1e-45])
    w = balance_heuristic(a, b)
    assert torch.isfinite(w).all()
    assert w.tolist() == [0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 0.5, 0.5]   # 3e38 + 3e38 would overflow; subnormals ok
    # Two techniques' weights sum to 1 wherever either can produce the sample.
    p, q = torch.rand(1000), torch.rand(1000)
    assert torch.allclose(balance_heuristic(p, q) + balance_heuristic(q, p), torch.ones(1000))


def test_safe_normalize_zero_length_and_nonfinite():
    v = torch.tensor([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0], [NAN, 0.0, 1.0], [1e-35, 0.0, 0.0], [1e30, 1e30, 0.0]])
    u, ok = safe_normalize(v)
    assert ok.tolist() == [True, False, False, False, True]
    assert torch.allclose(u[0], torch.tensor([0.6, 0.0, 0.8]))
    assert (u[1:4] == 0).all() and torch.isfinite(u).all()


def test_jacobian_valid():
    j = torch.tensor([1.0, 0.0, -2.0, NAN, INF, 5.0, 0.05, 11.0])
    assert jacobian_valid(j).tolist() == [True, False, False, False, False, True, True, True]
    assert jacobian_valid(j, reject=10.0).tolist() == [True, False, False, False, False, True, False, True]


def test_finite_or_zero_counts_rows():
    g = GuardStats()
    x = torch.tensor([[1.0, NAN, 0.0], [INF, -INF, 1.0], [1.0, 2.0, 3.0]])
    y = finite_or_zero(x, g, "site")
    assert y.tolist() == [[0, 0, 0], [0, 0, 0], [1, 2, 3]] and g.as_dict() == {"site": 2}
    finite_or_zero(torch.tensor([NAN, 1.0]), g, "site")
    assert g.as_dict() == {"site": 3}


def test_saturate_f32():
    g = GuardStats()
    x = torch.tensor([1.0, 3e38 + 3e38, -1e39, 5.0], dtype=torch.float64)
    y = saturate_f32(x, g, "sum")
    assert y.dtype == torch.float32 and torch.isfinite(y).all()
    assert y.tolist() == [1.0, F32_MAX, -F32_MAX, 5.0] and g.as_dict() == {"sum": 2}


def test_alpha_floor_of_near_mirror_material():
    """roughness -> 0: the BSDF code floors alpha at ALPHA_MIN (Mitsuba's 1e-4); pdf and value stay finite."""
    from torch_restcv.materials import MaterialTable
    from torch_restcv.materials.microfacet import ALPHA_MIN

    mats = [{"type": "roughconductor", "distribution": "ggx", "alpha": a} for a in (1e-12, 1e-4, 0.3)]
    table = MaterialTable(mats)
    n = 3000
    mid = torch.arange(n) % 3
    bsdf = table.gather(mid, torch.zeros(n, 2))
    wo = torch.nn.functional.normalize(torch.tensor([[0.3, 0.1, 1.0]]).expand(n, 3), dim=-1)
    u = torch.rand(n, 3, generator=torch.Generator().manual_seed(1))
    bs = bsdf.sample(wo, u[:, 0], u[:, 1:3])
    f, pdf = bsdf.eval_pdf(wo, bs.wi)
    for t in (bs.weight, bs.pdf, f, pdf):
        assert torch.isfinite(t).all()
    assert ALPHA_MIN == 1e-4
    r = bsdf.roughness()
    assert float(r[mid == 0].min()) >= ALPHA_MIN * 0.999   # 1e-12 was floored


# ---- reservoir guards ------------------------------------------------------------------------------
def _res(n):
    return Reservoir.empty({"x": torch.full((n,), -1, dtype=torch.int64)})


def test_finalize_pdf_zero_M_zero_and_nonfinite():
    r = _res(4)
    r.w_sum = torch.tensor([1.0, 1.0, 1.0, 1.0])
    r.p_hat = torch.tensor([0.0, 1.0, 1.0, 1e-45])
    r.M = torch.tensor([1.0, 0.0, 2.0, 1.0])
    g = GuardStats()
    W = finalize_ris(r, guards=g).W
    assert W.tolist() == [0.0, 0.0, 0.5, 0.0]          # p̂ = 0, M = 0 -> 0; 1 / 1e-45 overflows float32 -> 0, counted
    assert g.as_dict()["reservoir.finalize_ris"] == 1
    assert finalize_gris(r, norm=torch.tensor([1.0, 1.0, 0.0, 1.0])).W.tolist()[:3] == [0.0, 1.0, 0.0]


def test_w_sum_overflow_is_saturated_not_inf():
    """Three finite weights of 2e38 overflow a float32 sum; RIS still selects by weight and W stays finite."""
    n = 2000
    w = torch.full((n, 3), 2e38)
    w[:, 0] = 1e38
    g = GuardStats()
    res = resample({"k": torch.arange(3).expand(n, 3)}, w, torch.rand(n, generator=torch.Generator().manual_seed(0)),
                   p_hat=torch.full((n, 3), 1e38), guards=g)
    assert torch.isfinite(res.w_sum).all() and bool((res.w_sum == F32_MAX).all())
    assert g.as_dict()["reservoir.w_sum_overflow"] == n
    frac0 = float((res.y["k"] == 0).float().mean())
    assert abs(frac0 - 0.2) < 4 * (0.2 * 0.8 / n) ** 0.5      # selection from the float64 sum: p = 1/5
    assert torch.isfinite(finalize_ris(res).W).all() and bool((finalize_ris(res).W > 0).all())
    # Streaming update: same guard.
    r = _res(2)
    for _ in range(3):
        r = update(r, {"x": torch.tensor([1, 2])}, torch.full((2,), 2e38), torch.rand(2), p_hat=torch.ones(2), guards=g)
    assert torch.isfinite(r.w_sum).all() and float(r.w_sum.min()) == F32_MAX
    # PT resampler.
    tot, _, _ = pt_resample(torch.rand(2), [torch.full((2,), 2e38)] * 3, [PathSample.empty(2, "cpu")] * 3,
                            [torch.ones(2, 3)] * 3, g)
    assert torch.isfinite(tot).all() and g.as_dict()["restir_pt.w_sum_overflow"] == 2


# ---- debug mode -----------------------------------------------------------------------------------
def test_guardstats_debug_raises_naming_site_and_frame():
    g = GuardStats(debug=True, frame=7)
    finite_or_zero(torch.ones(3, 3), g, "clean.site")            # nothing caught: no error
    with pytest.raises(trc.NumericalError, match=r"frame 7: guard 'bad\.site' caught 1"):
        finite_or_zero(torch.tensor([[1.0, NAN, 0.0]]), g, "bad.site")
    assert issubclass(trc.NumericalError, RuntimeError)


def _overflow_scene():
    """Floor and ceiling emitting 1.5e38: DI candidate weights sum past the float32 maximum."""
    d = cornell_box_dict(width=8, height=8)
    for k in ("floor", "ceiling"):
        d[k]["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": [1.5e38] * 3}}
    return trc.load_scene(d)


@pytest.mark.parametrize("method", ["restir_di", "restir_pt"])
def test_debug_mode_raises_normal_mode_finite(method):
    scene = _overflow_scene()
    cfg = dict(method=method, max_depth=3, aovs=[])
    f = trc.Renderer(scene, trc.RenderConfig(**cfg)).render_frame()
    assert bool(torch.isfinite(f.color).all())
    assert sum(v for k, v in f.stats["nonfinite"].items() if "w_sum_overflow" in k) > 0
    r = trc.Renderer(scene, trc.RenderConfig(debug_nonfinite=True, **cfg))
    # The first guard to trip: a reservoir's weight sum, or (restir_pt) a shift's integrand, whichever pass first
    # meets the overflowing radiance (that depends on which neighbour pairs pass).
    with pytest.raises(trc.NumericalError, match=r"frame 0: guard '[a-z_.]*(w_sum_overflow|shift\.nonfinite)'"):
        r.render_frame()


def test_debug_mode_silent_on_a_clean_scene():
    scene = trc.scenes.cornell_box(width=8, height=8)
    for m in ("pt", "restir_di", "restcv"):
        f = trc.Renderer(scene, trc.RenderConfig(method=m, max_depth=3, aovs=[], debug_nonfinite=True)).render_frame()
        assert sum(f.stats["nonfinite"].values()) == 0


# ---- reduced-precision storage ---------------------------------------------------------------------
def test_storage_dtype_and_config():
    assert storage_dtype("float32") is None and storage_dtype("bfloat16") == torch.bfloat16
    with pytest.raises(trc.ConfigError, match="precision"):
        trc.RenderConfig(precision="float8")


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_pack_unpack_range_and_error(dtype):
    g = torch.Generator().manual_seed(0)
    for scale in (1e-30, 1.0, 1e6, 1e30):
        x = torch.rand(1000, 3, generator=g) * scale
        d, s = pack(x, dtype)
        assert d.dtype == dtype
        y = unpack(d, s)
        assert y.dtype == torch.float32 and torch.isfinite(y).all()
        rel = ((y - x).abs() / x.abs().clamp_min(1e-45 if scale < 1e-20 else 1e-30)).max()
        tol = 2 ** -8 if dtype == torch.bfloat16 else 2 ** -10
        assert float(rel) <= tol * 1.01 or float((y - x).abs().max()) <= x.abs().max() * 2 ** -20
    z = torch.zeros(4, 3)
    assert bool((unpack(*pack(z, dtype)) == 0).all())


def test_reservoir_store_load_roundtrip():
    n = 64
    r = Reservoir.empty({"tri": torch.arange(n), "bary": torch.rand(n, 2)})
    r.W, r.F, r.p_hat, r.M = torch.rand(n) * 1e5, torch.rand(n, 3), torch.rand(n), torch.full((n,), 20.0)
    s = r.store(torch.float16)
    assert s.W.dtype == torch.float16 and s.M.dtype == torch.float32 and s.y["bary"].dtype == torch.float32
    idx = torch.tensor([3, 5, 60])
    back = s[idx]
    assert back.W.dtype == torch.float32 and back.scales is None
    assert torch.allclose(back.W, r.W[idx], rtol=2e-3) and torch.equal(back.M, r.M[idx])
    assert torch.equal(back.y["tri"], r.y["tri"][idx]) and torch.equal(back.y["bary"], r.y["bary"][idx])


def test_path_reservoir_store_load_roundtrip():
    n = 16
    ps = PathSample.empty(n, "cpu")
    ps.rc_L = torch.rand(n, 3) * 50.0
    ps.jac_geo = torch.rand(n) * 1e6          # would overflow float16: must stay float32
    r = PathReservoir(sample=ps, f=torch.rand(n, 3), W=torch.rand(n) * 1e4, M=torch.full((n,), 3.0), F=torch.rand(n, 3))
    s = r.store(torch.bfloat16)
    assert s.f.dtype == torch.bfloat16 and s.sample.rc_L.dtype == torch.bfloat16
    assert s.sample.jac_geo.dtype == torch.float32 and s.sample.rc_bary.dtype == torch.float32
    assert s.nbytes() < r.nbytes()
    b = s[torch.arange(n)]
    assert b.f.dtype == torch.float32 and b.sample.rc_L.dtype == torch.float32
    assert torch.allclose(b.f, r.f, rtol=2 ** -8) and torch.allclose(b.sample.rc_L, ps.rc_L, rtol=2 ** -8)
    assert torch.equal(b.sample.jac_geo, ps.jac_geo)
    assert torch.allclose(s.estimate(), r.estimate(), rtol=2 ** -7)


@pytest.mark.parametrize("method", ["restir_di", "restir_pt"])
def test_reduced_precision_agrees_with_float32(method):
    """Mean image over a sequence: float32 vs bfloat16 / float16 storage within a few standard errors."""
    scene = trc.scenes.cornell_box(width=12, height=12)
    T = 12
    means = {}
    for prec in ("float32", "bfloat16", "float16"):
        r = trc.Renderer(scene, trc.RenderConfig(method=method, max_depth=3, aovs=[], precision=prec, seed=4))
        frames = []
        for _ in range(T):
            f = r.render_frame()
            assert bool(torch.isfinite(f.color).all()) and sum(f.stats["nonfinite"].values()) == 0
            frames.append(f.color.mean().item())
        st = r._pt_state.reservoir if r._pt_state is not None else r._di_state.reservoir
        if prec != "float32":
            assert st.scales is not None and st.W.dtype == numerics.PRECISIONS[prec]
        means[prec] = torch.tensor(frames, dtype=torch.float64)
    ref = means["float32"]
    for prec in ("bfloat16", "float16"):
        x = means[prec]
        # Same seed: the sequences share every random number, so their difference is only the storage
        # rounding; bound it by the frame-to-frame standard error of the float32 sequence.
        se = float(ref.std() / T ** 0.5)
        assert abs(float(x.mean() - ref.mean())) < 3 * se + 1e-6, (prec, float(x.mean()), float(ref.mean()), se)


@pytest.mark.parametrize("k", [1e30, 1e-30])
def test_float16_storage_survives_extreme_radiance(k):
    """float16 alone would overflow at 1e30 and flush at 1e-30; the per-tensor power-of-two scale keeps
    the stored reservoirs finite and the sequence within rounding of float32 (same seed)."""
    d = cornell_box_dict(width=8, height=8)
    d["light"]["emitter"]["radiance"]["value"] = [v * k for v in d["light"]["emitter"]["radiance"]["value"]]
    scene = trc.load_scene(d)
    out = {}
    for prec in ("float32", "float16"):
        r = trc.Renderer(scene, trc.RenderConfig(method="restir_pt", max_depth=3, aovs=[], precision=prec, seed=2))
        acc = sum(r.render_frame().color.double() for _ in range(4))
        assert bool(torch.isfinite(acc).all())
        out[prec] = float(acc.mean())
    assert out["float32"] > 0 and abs(out["float16"] / out["float32"] - 1.0) < 0.05, out


# ---- ordered row sums (the reuse passes' pairs) ------------------------------------------------------------
def _slot_pairs(P: int = 4096, slots: int = 5, seed: int = 0):
    """A spatial round's pairs in slot order: each slot a random subset of the P pixels (each at most once), with
    float32 terms of widely spread magnitudes (so that a different order of addition changes the last bits)."""
    g = torch.Generator().manual_seed(seed)
    idx, counts = [], []
    for _ in range(slots):
        rows = torch.nonzero(torch.rand(P, generator=g) < 0.7).flatten()
        idx.append(rows[torch.randperm(rows.numel(), generator=g)])
        counts.append(rows.numel())
    idx = torch.cat(idx)
    src = torch.rand(idx.numel(), 3, generator=g) * 10.0 ** torch.randint(-6, 6, (idx.numel(), 1), generator=g)
    return idx, src, counts


def test_add_rows_adds_in_index_order(device):
    """vecmath.add_rows_ adds a pixel's rows in the order of the index vector, bit for bit the pairs added one
    after the other (what slot-by-slot reuse computed), with and without slot groups; on CUDA (per-slot batches)
    too, with the CPU's bits. A plain sum in another order gives other bits, so the check can fail."""
    from torch_restcv.vecmath import add_rows_

    P = 4096
    idx, src, counts = _slot_pairs(P)
    ref = torch.zeros(P, 3)
    start = 0
    for c in counts:   # slot by slot: a pixel at most once per slot, so this is exact slot order
        rows = idx[start:start + c]
        ref[rows] = ref[rows] + src[start:start + c]
        start += c
    for groups in (counts, None):   # (CUDA without groups: one atomic batch, in no fixed order)
        out = torch.zeros(P, 3, device=device)
        add_rows_(out, idx.to(device), src.to(device), groups)
        if device.type == "cpu" or groups is not None:
            assert torch.equal(out.cpu(), ref)
    other = torch.zeros(P, 3).index_add_(0, idx.flip(0), src.flip(0))   # the reverse order: other last bits
    assert not torch.equal(other, ref)
