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


def test_sample_dependent_confidence_biases_the_next_frame():
    """Why M must not depend on sampled values (torch_restcv/cv.py, "Unbiasedness"), with the shared helpers.

    Pixel p and one neighbour k share f(x) = (1 + 4x) [x < 0.3] on [0, 1] (∫f = 0.48, identity shift).
    Frame 0: one uniform candidate each, pairwise spatial reuse at p. Frame 1: a fresh candidate and
    p's reservoir, Talbot temporal reuse. With M_p = 1 + M_k (fixed) frame 1 is unbiased; with M_k
    counted only where k holds a sample, the history weight M_p / (M_p + 1) is larger exactly when p's
    estimate is high, and frame 1 is biased by P_empty Δ (2/3 - 1/2) = 0.7 * 0.12 / 6 = 0.014.
    """
    from torch_restcv.integrators.screen import pairwise_canonical_weight, pairwise_neighbor_weight, talbot_weights

    g = torch.Generator().manual_seed(11)
    S = 1 << 18

    def f(x):
        return torch.where(x < 0.3, 1.0 + 4.0 * x, torch.zeros_like(x))

    def resample2(x0, w0, x1, w1):
        """Pick x0 or x1 by weight, W = Σw / f(y) (the GRIS step of both passes)."""
        idx, w_sum = rv.select_candidate(torch.stack([w0, w1], 1), torch.rand(S, generator=g))
        y = torch.where(idx == 0, x0, x1)
        return y, torch.where(f(y) > 0, w_sum.float() / f(y).clamp_min(1e-30), torch.zeros(S))

    one = torch.ones(S)
    means = {}
    for rule in ("fixed", "sample_dependent"):
        xp, xk, xc = (torch.rand(S, generator=g) for _ in range(3))
        W0 = (f(xp) > 0).float(), (f(xk) > 0).float()   # one-candidate RIS from U[0, 1]: W = 1 where p̂ > 0
        mbar = pairwise_canonical_weight(one, f(xp), one, f(xp), 1.0)
        m_k = pairwise_neighbor_weight(one, f(xk), one, f(xk), 1.0)
        y, W = resample2(xp, f(xp) * W0[0] * (1 + mbar), xk, f(xk) * W0[1] * m_k)
        W = W / 2.0                                                      # N_v + 1
        M_p = 1.0 + (one if rule == "fixed" else W0[1])
        m_c = talbot_weights(torch.stack([f(xc), M_p * f(xc)], -1))[:, 0]
        m_p = talbot_weights(torch.stack([M_p * f(y), f(y)], -1))[:, 0]
        z, W1 = resample2(xc, f(xc) * (f(xc) > 0).float() * m_c, y, f(y) * W * m_p)
        est = (f(z) * W1).double()
        means[rule] = (float(est.mean()), float(est.std()) / S ** 0.5)
    (m_fixed, se_fixed), (m_dep, se_dep) = means["fixed"], means["sample_dependent"]
    assert abs(m_fixed - 0.48) < 4 * se_fixed, means
    assert abs(m_dep - 0.48 - 0.014) < 4 * se_dep + 1e-3 and (m_dep - 0.48) > 6 * se_dep, means
