"""Reservoir math: streaming / batched RIS selection, finalisation, MIS weights, guards, unbiasedness."""
import doctest
import math

import pytest
import torch

from torch_restcv import reservoir as rv
from torch_restcv.integrators.screen import pairwise_canonical_weight, pairwise_neighbor_weight, talbot_weights
from torch_restcv.reservoir import Reservoir, finalize_gris, finalize_ris, merge, resample, update, update_rows_


def _chi2_crit(dof: int, z: float = 4.0) -> float:
    """Wilson-Hilferty upper quantile of chi^2(dof) at ``z`` standard deviations (false alarm ~3e-5)."""
    return dof * (1.0 - 2.0 / (9 * dof) + z * math.sqrt(2.0 / (9 * dof))) ** 3


def _empty(n, device="cpu"):
    return Reservoir.empty({"x": torch.full((n,), -1, dtype=torch.int64, device=device), "v": torch.zeros(n, 2, device=device)})


def test_doctests():
    assert doctest.testmod(rv).failed == 0


# ---- struct plumbing ----------------------------------------------------------------------------
def test_struct_shapes_where_getitem_to(device):
    r = _empty(5, device)
    assert len(r) == 5 and r.W.shape == (5,) and r.F.shape == (5, 3) and r.y["v"].shape == (5, 2)
    r2 = r.clone()
    r2.W = torch.arange(5.0, device=device)
    r2.y["x"] = torch.arange(5, device=device)
    m = torch.tensor([True, False, True, False, False], device=device)
    w = r2.where(m, r)
    assert w.W.tolist() == [0.0, 0.0, 2.0, 0.0, 0.0] and w.y["x"].tolist() == [0, -1, 2, -1, -1]
    sub = r2[torch.tensor([4, 1], device=device)]
    assert sub.W.tolist() == [4.0, 1.0] and sub.y["v"].shape == (2, 2)
    assert r2[1:3].W.tolist() == [1.0, 2.0]
    assert r2.to("cpu").W.device.type == "cpu"
    sc = r.scatter(torch.tensor([3], device=device), sub[0:1])
    assert sc.W.tolist() == [0.0, 0.0, 0.0, 4.0, 0.0] and r.W.sum() == 0  # not in place
    with pytest.raises(ValueError, match="rows"):
        Reservoir.empty({"a": torch.zeros(2), "b": torch.zeros(3)})
    with pytest.raises(ValueError):
        Reservoir.empty({})


# ---- selection frequencies ------------------------------------------------------------------
def test_streaming_selection_matches_weights_chi2():
    """K candidates streamed through ``update``: each selected with probability w_k / sum w."""
    g = torch.Generator().manual_seed(1)
    n, K = 200_000, 6
    w_k = torch.tensor([0.5, 3.0, 0.0, 1.0, 2.5, 7.0])
    r = _empty(n)
    for k in range(K):
        r = update(r, {"x": torch.full((n,), k), "v": torch.zeros(n, 2)}, w_k[k].expand(n), torch.rand(n, generator=g),
                   p_hat=torch.full((n,), float(k)))
    counts = torch.bincount(r.y["x"], minlength=K).double()
    expected = n * w_k.double() / w_k.sum()
    assert counts[2] == 0  # zero weight: never selected
    nz = expected > 0
    chi2 = float((((counts - expected) ** 2)[nz] / expected[nz]).sum())
    assert chi2 < _chi2_crit(int(nz.sum()) - 1), chi2
    assert torch.allclose(r.w_sum, torch.full((n,), float(w_k.sum())))
    assert torch.all(r.M == K) and torch.equal(r.p_hat, r.y["x"].float())


def test_batched_resample_matches_weights_chi2():
    g = torch.Generator().manual_seed(2)
    n, K = 200_000, 5
    w = torch.rand(n, K, generator=g) * torch.tensor([1.0, 0.0, 4.0, 0.5, 2.0])
    y = {"x": torch.arange(K).expand(n, K), "v": torch.zeros(n, K, 2)}
    r = resample(y, w, torch.rand(n, generator=g), p_hat=w)
    # Per-row probabilities differ, so test the per-row expectation: sum over rows of w_k / w_sum.
    expected = (w / w.sum(1, keepdim=True)).sum(0).double()
    counts = torch.bincount(r.y["x"], minlength=K).double()
    nz = expected > 0
    assert counts[~nz].sum() == 0
    chi2 = float((((counts - expected) ** 2)[nz] / expected[nz]).sum())
    assert chi2 < _chi2_crit(int(nz.sum()) - 1), chi2
    rows = torch.arange(n)
    assert torch.equal(r.p_hat, w[rows, r.y["x"]]) and torch.all(r.M == K)


def test_guards_nan_zero_negative_weights_never_selected():
    n = 4
    r = _empty(n)
    r = update(r, {"x": torch.zeros(n, dtype=torch.int64), "v": torch.zeros(n, 2)}, torch.ones(n), torch.zeros(n))
    bad = torch.tensor([float("nan"), 0.0, -1.0, float("inf")])
    r2 = update(r, {"x": torch.ones(n, dtype=torch.int64), "v": torch.zeros(n, 2)}, bad, torch.zeros(n))
    assert r2.y["x"].tolist() == [0, 0, 0, 0] and torch.all(r2.w_sum == 1.0) and torch.all(r2.M == 2)
    # batched: a row of only bad weights selects nothing and finalises to W = 0
    rb = resample({"x": torch.arange(3).expand(2, 3)}, torch.tensor([[float("nan"), 0.0, -2.0], [0.0, 1.0, 0.0]]),
                  torch.tensor([0.5, 0.999]), p_hat=torch.ones(2, 3))
    assert rb.w_sum.tolist() == [0.0, 1.0] and rb.y["x"][1] == 1
    assert torch.allclose(finalize_ris(rb).W, torch.tensor([0.0, 1.0 / 3.0]))


def test_merge_adds_confidence():
    a, b = _empty(3), _empty(3)
    b.M = torch.tensor([2.0, 5.0, 1.0])
    b.y["x"] = torch.tensor([7, 8, 9])
    m = merge(a, b, torch.tensor([1.0, 0.0, 2.0]), torch.full((3,), 0.5), p_hat=torch.ones(3))
    # the zero-weight (empty) neighbour's M counts too: confidence never depends on sampled values
    assert m.M.tolist() == [2.0, 5.0, 1.0] and m.y["x"].tolist() == [7, -1, 9]


# ---- finalisation ------------------------------------------------------------------------------
def test_update_rows_in_place_equals_update_of_the_rows():
    """update_rows_ (the in-place accumulator of the DI spatial pass) writes exactly what update
    gives the same rows, including weights that are NaN, inf, negative, 0, or overflow float32."""
    g = torch.Generator().manual_seed(3)
    n = 64
    res = Reservoir(y={"tri": torch.randint(0, 9, (n,), generator=g), "bary": torch.rand(n, 2, generator=g)},
                    w_sum=torch.rand(n, generator=g), W=torch.rand(n, generator=g), M=torch.rand(n, generator=g),
                    F=torch.rand(n, 3, generator=g), p_hat=torch.rand(n, generator=g))
    res.w_sum[5] = 3.0e38
    idx = torch.randperm(n, generator=g)[:40]
    w = torch.rand(40, generator=g) * 2.0
    w[:5] = torch.tensor([float("nan"), float("inf"), -1.0, 0.0, 3.0e38])
    y = {"tri": torch.randint(9, 20, (40,), generator=g), "bary": torch.rand(40, 2, generator=g)}
    u, ph = torch.rand(40, generator=g), torch.rand(40, generator=g)
    ref = update(res[idx], y, w, u, p_hat=ph, M=0.0)
    out = update_rows_(res.clone(), idx, y, w, u, p_hat=ph)
    assert bool((ref.y["tri"] != res.y["tri"][idx]).any())            # some rows took their candidate
    for name in ("w_sum", "p_hat", "W", "M", "F"):
        assert torch.equal(getattr(out, name)[idx], getattr(ref, name)), name
    for k in ref.y:
        assert torch.equal(out.y[k][idx], ref.y[k]), k
    rest = torch.ones(n, dtype=torch.bool)
    rest[idx] = False
    assert torch.equal(out.w_sum[rest], res.w_sum[rest]) and torch.equal(out.y["tri"][rest], res.y["tri"][rest])


def test_finalize_edge_cases():
    r = _empty(5)
    r.w_sum = torch.tensor([2.0, 2.0, 0.0, 1e38, 3.0])
    r.M = torch.tensor([4.0, 0.0, 3.0, 1.0, 1.0])
    ph = torch.tensor([0.5, 1.0, 1.0, 1e-38, 0.0])
    W = finalize_ris(r, ph).W
    # regular; M = 0; w_sum = 0; overflow to inf -> 0; p_hat = 0
    assert W.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    Wg = finalize_gris(r, ph, norm=torch.tensor([2.0, 1.0, 1.0, 1.0, 1.0])).W
    assert Wg.tolist() == [2.0, 2.0, 0.0, 0.0, 0.0]
    r.p_hat = torch.tensor([float("nan"), 1.0, 1.0, 1.0, 1.0])
    assert finalize_ris(r).W[0] == 0.0


def test_clean_weight():
    assert rv.clean_weight(torch.tensor([-1.0, float("nan"), 2.0, float("-inf")])).tolist() == [0.0, 0.0, 2.0, 0.0]


# ---- MIS weights -------------------------------------------------------------------------------
def test_pairwise_weights_sum_to_one():
    """At any sample x: canonical (1 + Σ m̄_j(x)) / (N+1) plus Σ_j m_j(x) / (N+1) == 1."""
    g = torch.Generator().manual_seed(3)
    for N in (1, 3, 5):
        S = 1000
        M_c = torch.rand(S, generator=g) * 20 + 0.5
        M_j = torch.rand(N, S, generator=g) * 20 + 0.5
        p_c = torch.rand(S, generator=g)                       # p̂_c(x)
        p_j = torch.rand(N, S, generator=g)                    # p̂_j(x)
        p_j[0, : S // 4] = 0.0                                 # neighbour 0 cannot produce some x
        mbar = torch.stack([pairwise_canonical_weight(M_c, p_c, M_j[k], p_j[k], N) for k in range(N)])
        m = torch.stack([pairwise_neighbor_weight(M_j[k], p_j[k], M_c, p_c, N) for k in range(N)])
        total = (1.0 + mbar.sum(0)) / (N + 1) + m.sum(0) / (N + 1)
        assert torch.allclose(total, torch.ones(S), atol=1e-5)
        assert torch.all(m[0, : S // 4] == 0) and torch.all((mbar >= 0) & (mbar <= 1))
    # degenerate pairs: q = 0 -> m̄ = 1; empty denominator -> m = 0
    z = torch.zeros(1)
    assert pairwise_canonical_weight(torch.ones(1), z, torch.ones(1), z, 5).item() == 1.0
    assert pairwise_neighbor_weight(torch.ones(1), z, torch.ones(1), z, 5).item() == 0.0
    # a Jacobian divides the neighbour's own term
    m1 = pairwise_neighbor_weight(torch.ones(1), torch.ones(1), torch.ones(1), torch.ones(1), 1, jac=torch.tensor([2.0]))
    assert math.isclose(m1.item(), 0.5 / 1.5, rel_tol=1e-6)


def test_pairwise_weights_partition_of_unity_with_shifts():
    """Shifted pairs (ReSTIR PT): evaluate every technique at one x in the canonical domain.

    Neighbour j's sample is y_j = T_{i->j} x with J_{j->i} = 1 / J_{i->j}; its target there is
    p̂_j(y_j), and q_ij = p̂_j(T_{i->j} x) J_{i->j}. For random M's, targets and Jacobians (some
    shifts failing) the N + 1 weights (1 + Σ m̄_ij) / (N + 1) and m_j / (N + 1) sum to 1.
    """
    g = torch.Generator().manual_seed(7)
    for N in (1, 3, 4):
        S = 2000
        M_c = torch.rand(S, generator=g) * 20 + 0.5
        M_j = torch.rand(N, S, generator=g) * 20 + 0.5
        p_c = torch.rand(S, generator=g) + 0.01                 # p̂_i(x) > 0: x is in the canonical support
        p_j = torch.rand(N, S, generator=g)                     # p̂_j(T_{i->j} x)
        jac_ij = torch.exp(torch.randn(N, S, generator=g))      # J_{i->j}
        valid = torch.rand(N, S, generator=g) > 0.2             # shift j -> i of y_j succeeds (and back)
        p_j = torch.where(valid, p_j, torch.zeros_like(p_j))    # a failed shift: q_ij = 0
        mbar = torch.stack([pairwise_canonical_weight(M_c, p_c, M_j[k], p_j[k] * jac_ij[k], N) for k in range(N)])
        m = torch.stack([pairwise_neighbor_weight(M_j[k], p_j[k], M_c, p_c, N, jac=1.0 / jac_ij[k], valid=valid[k])
                         for k in range(N)])
        total = (1.0 + mbar.sum(0)) / (N + 1) + m.sum(0) / (N + 1)
        torch.testing.assert_close(total, torch.ones(S), atol=1e-5, rtol=0)
        assert torch.all(m[~valid] == 0) and torch.all(mbar[~valid] == 1)
    # closed form: N = 1, M = 1, p̂_i = 1, p̂_j = 2, J_{i->j} = 0.5: m̄ = 1 / (2 * 0.5 + 1) = 1/2, m_j = 1/2
    one = torch.ones(1)
    assert math.isclose(pairwise_canonical_weight(one, one, one, torch.tensor([2.0 * 0.5]), 1).item(), 0.5)
    assert math.isclose(pairwise_neighbor_weight(one, torch.tensor([2.0]), one, one, 1, jac=torch.tensor([2.0])).item(), 0.5)


def test_talbot_weights():
    Mp = torch.tensor([[1.0, 3.0], [0.0, 0.0], [float("nan"), 2.0], [2.0, -1.0]])
    w = talbot_weights(Mp)
    assert w.tolist() == [[0.25, 0.75], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]
    g = torch.Generator().manual_seed(2)
    Mp = torch.rand(500, 3, generator=g) * torch.tensor([1.0, 20.0, 0.0])   # a technique that cannot produce x
    torch.testing.assert_close(talbot_weights(Mp).sum(-1), torch.ones(500))


# ---- unbiasedness of RIS -----------------------------------------------------------------------
@pytest.mark.parametrize("batched", [False, True])
def test_ris_unbiased_1d(batched):
    """∫_0^1 f with f(x) = x^2 + 0.1 sin(6x) + 0.2: RIS from uniform candidates with target p̂ = x + 0.05.

    The mean of many estimates f(y) W lies within 3 standard errors of the exact value.
    """
    g = torch.Generator().manual_seed(4)
    n, K = 100_000, 8
    f = lambda x: x * x + 0.1 * torch.sin(6 * x) + 0.2  # noqa: E731
    exact = 1.0 / 3.0 + 0.1 * (1.0 - math.cos(6.0)) / 6.0 + 0.2
    x = torch.rand(n, K, generator=g, dtype=torch.float64)
    p_hat = x + 0.05
    w = p_hat / 1.0  # source pdf 1 (uniform)
    u = torch.rand(n, K, generator=g, dtype=torch.float64)
    if batched:
        r = resample({"x": x}, w.float(), u[:, 0].float(), p_hat=p_hat.float())
    else:
        r = Reservoir.empty({"x": torch.zeros(n, dtype=torch.float64)})
        for k in range(K):
            r = update(r, {"x": x[:, k]}, w[:, k].float(), u[:, k].float(), p_hat=p_hat[:, k].float())
    r = finalize_ris(r)
    est = f(r.y["x"]) * r.W.double()
    mean, se = float(est.mean()), float(est.std() / math.sqrt(n))
    assert abs(mean - exact) < 3 * se, (mean, exact, se)
    # and RIS with this target has a lower variance than plain uniform sampling
    assert float(est.var()) < float(f(x[:, 0]).var())


def _penumbra_scene(size: int = 16):
    """A floor under a square light, half of which a thin slab just below it hides from every floor
    point: about half of the floor's DI reservoirs select an occluded candidate and are empty, at
    random, next to non-empty ones."""
    import torch_restcv as trc
    from torch_restcv.scene.transforms import look_at, rotate, scale, translate

    def m(x):
        return torch.as_tensor(x, dtype=torch.float64).tolist()

    white = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.8, 0.8]}}
    return trc.load_scene({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 50, "to_world": m(look_at([0, 1.6, 2.2], [0, 0, 0], [0, 1, 0])),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}}},
        "floor": {"type": "rectangle", "to_world": m(rotate([1, 0, 0], -90)), "bsdf": white},
        "slab": {"type": "cube", "to_world": m(translate([0.3, 0.95, 0]) @ scale([0.3, 0.01, 0.7])), "bsdf": white},
        "light": {"type": "rectangle", "to_world": m(translate([0, 1.0, 0]) @ rotate([1, 0, 0], 90) @ scale([0.6] * 3)),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0] * 3}},
                  "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [5.0] * 3}}},
    })


@pytest.mark.parametrize("method", ["restir_di", "restcv_di"])
def test_confidence_rule_leaves_the_next_frame_unbiased(method):
    """Why M must not depend on sampled values (torch_restcv/cv.py, "Unbiasedness"), on the renderer.

    With M counting a neighbour only when it holds a sample, a pixel's M after frame 0's spatial pass
    is larger exactly when its estimate is high (its neighbours were not empty), so frame 1's Talbot
    weights give that history more weight and frame 1 is brighter than the integral. Frame 0 itself
    is unbiased under either rule (every M_j is 1 there), so with a static camera frame 1 must have
    frame 0's expectation: checked on the per-sequence difference of the image totals of R
    independent sequences (``replicas``), |z| < 4, on a penumbra scene where about half the
    reservoirs are empty. Measured (R = 2048, seed 1; 42 % of the reservoirs empty): restir_di z -1.2
    (frame 1 - frame 0 = -0.2 % of the total), restcv_di z -1.0 (-0.2 %); with DI's spatial pass
    counting only non-empty neighbours (that mutation of ``ReSTIRDI._spatial`` in a copy of the
    repository) z +11.6 (+1.8 %) and +9.5 (+2.2 %). (Seeds 1-3 with R = 4096 give restir_di
    z -0.8, -0.3, +0.3.) This replaces a test that showed the bias of the old rule on a two-pixel
    example re-implemented inside the test, which could not fail on the renderer; the renderer's M
    itself is checked to be sample-independent, pass by pass, in tests/test_confidence.py.
    """
    import torch_restcv as trc

    R = 2048
    r = trc.Renderer(_penumbra_scene(), trc.RenderConfig(method=method, max_depth=2, seed=1, aovs=[], threads=1,
                                                          negative="keep", replicas=R, di={"radius": 6.0}))
    totals = []
    for f in range(2):
        totals.append(r.render_frame().color.double().sum((1, 2, 3)))
        if f == 0:
            st = r._di_state
            empty = float((st.reservoir.W[st.surface.valid] == 0).double().mean())
            assert empty > 0.3, empty                       # many reservoirs (and neighbours) are empty
    d = totals[1] - totals[0]
    z = float(d.mean() / (d.var() / R).sqrt())
    rel = float(d.mean() / totals[0].mean())
    print(f"{method}: frame 1 - frame 0 = {rel:+.4f} of the image total, z {z:+.2f}, {empty:.2f} of the reservoirs empty")
    assert abs(z) < 4.0, (z, rel)
