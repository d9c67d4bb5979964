"""The spatial CV merges use their centre weight k (docs/algorithm.md 2.3-2.5, supplement eq. 1-8).

The path CV (``restcv``, ``const_ratio``; ``integrators/restir_pt/spatial.py``) merges

    F_i <- (k F_i + sum_j [r_ij F_j + D_ij]) / (n_i + k)          (n_i: neighbours with a finite term)

and the DI CV (``restcv_di`` and the direct light of the CV path modes; ``ReSTIRDI._spatial``)

    F_i <- (sum_j M_j (F_j + D_ij) + c M_i F_i) / (sum_j M_j + c M_i).

Removing k (c) from a merge leaves every estimator unbiased and changes its variance only a little,
so neither the unbiasedness nor the variance tests can see it, and the centre-weight tests elsewhere
check the k the renderer *reports*. These tests check that the merge *uses* it, deterministically:

* frame 0 renders with the same seed and only k changed select the same samples, weights and M (k
  enters F only), so both merges see the same inputs. Eliminating the unknown neighbour sum between
  the two renders, the change of the output must be

      F(k2) - F(k1) = (k2 - k1) (F_in - F(k1)) / (n + k2)                       (path)
      F(c2) - F(c1) = (c2 - c1) M_i (F_in - F(c1)) / (sum_j M_j + c2 M_i)        (DI)

  with F_in the F before the spatial pass (a render with spatial reuse off, same seed) and n,
  sum_j M_j = M_out - M_in (frame 0: every M_j is 1, and no term is non-finite, which the test
  checks through the guard counters). Everything is read from the renderer (``Renderer``'s
  reservoirs and frame); only these two closed forms are written here.
* every spatial pass and CV update round of a ``restcv`` sequence (temporal history, U = 2 update
  rounds, the variance recursion or a fixed k): the F each pass returns equals the formula above
  evaluated with the configured (or reported) k on that pass's own input F and neighbour links
  (recorded by wrapping the renderer's ``spatial_reuse`` / ``spatial_update``, which still do the
  work).

Also: ``stcv`` merges with k = 1 whatever ``center_weight`` says (its rule), and the DI merge's
default c is supplement eq. (7) for 0.8 x ``di.neighbors``. Each check asserts that k = 1 would give
a measurably different result at many pixels, so it cannot pass vacuously. Mutations tried in a copy
of the repository: ``c = 1`` in ``spatial_reuse`` (the path tests fail), ``c = 1`` in
``ReSTIRDI._spatial`` (the DI tests fail, for ``restcv_di`` and ``restcv``), k = 1 in
``spatial_update`` (the per-pass test fails), k = 1 passed by ``ReSTIRPT`` to ``spatial_reuse`` (the
path tests fail).
"""
import pytest
import torch

import torch_restcv as trc
from torch_restcv.cv import center_weight_closed_form
from torch_restcv.integrators.restir_pt import integrator as pt_integrator

SIZE = 16
SEED = 3
K1, K2 = 1.0, 1.3


def _render(method, frames=1, pt=None, di=None):
    """A renderer after ``frames`` frames of the diffuse Cornell box (raw colour: no clamping), and its last frame."""
    scene = trc.scenes.cornell_box("diffuse", width=SIZE, height=SIZE)
    cfg = trc.RenderConfig(method=method, max_depth=4, seed=SEED, aovs=[], negative="keep",
                           pt_reuse={"radius": 6.0, **(pt or {})}, di={"radius": 6.0, **(di or {})})
    r = trc.Renderer(scene, cfg)
    for _ in range(frames):
        frame = r.render_frame()
    return r, frame


def _tol(x: torch.Tensor) -> float:
    return 1e-5 * float(x.abs().max()) + 1e-7


def _assert_no_nonfinite(frame, *guards):
    counts = frame.stats["nonfinite"]
    assert all(counts.get(g, 0) == 0 for g in guards), counts


@pytest.mark.parametrize("method", ["restcv", "const_ratio"])
def test_path_cv_merge_uses_centre_weight(method):
    """Frame 0, ``pt_reuse.center_weight`` 1.0 vs 1.3: the path F changes exactly by
    (k2 - k1) (F_in - F(k1)) / (n + k2), and the image by the same amount."""
    r0, _ = _render(method, pt={"spatial": False})
    r1, f1 = _render(method, pt={"center_weight": K1})
    r2, f2 = _render(method, pt={"center_weight": K2})
    a, b, c = (r._pt_state.reservoir for r in (r0, r1, r2))
    assert f2.stats["restir_pt.center_weight"] == [K2]
    _assert_no_nonfinite(f1, "restcv.spatial")
    # k enters F only: same selected samples, weights and confidence
    assert torch.equal(b.W, c.W) and torch.equal(b.M, c.M) and torch.equal(b.f, c.f)
    assert torch.equal(a.M, torch.ones_like(a.M))                         # frame 0: every M_j = 1
    n = (b.M - a.M).double()[:, None]                                     # accepted neighbours
    assert int((n > 0).sum()) >= 100
    F_in, F1, F2 = a.F.double(), b.F.double(), c.F.double()
    predicted = (K2 - K1) * (F_in - F1) / (n + K2)
    torch.testing.assert_close(F2 - F1, predicted, rtol=0, atol=_tol(F1))
    assert int((predicted.abs() > 100 * _tol(F1)).any(-1).sum()) >= 50   # k = 1 would be caught
    # the image is Le + F + extra + DI (unchanged): its change is the change of F
    dcol = (f2.color - f1.color).reshape(-1, 3).double()
    torch.testing.assert_close(dcol, F2 - F1, rtol=0, atol=_tol(F1))


def test_stcv_merge_ignores_centre_weight():
    """STCV merges with k = 1 whatever ``center_weight`` says (``cv_rules``: center_k False)."""
    (r1, f1), (r2, f2) = _render("stcv", pt={"center_weight": K1}), _render("stcv", pt={"center_weight": K2})
    assert torch.equal(r1._pt_state.reservoir.F, r2._pt_state.reservoir.F)
    assert torch.equal(f1.color, f2.color)


@pytest.mark.parametrize("method", ["restcv_di", "restcv"])
def test_di_cv_merge_uses_centre_weight(method):
    """Frame 0, ``di.center_weight`` 1.0 vs 1.3: the DI F changes exactly by
    (c2 - c1) M_i (F_in - F(c1)) / (sum_j M_j + c2 M_i), for ``restcv_di`` and for the DI that adds
    ``restcv``'s direct light; and the default c is supplement eq. (7) for 0.8 x neighbours (the merge
    with c unset equals the merge with that c set, bit for bit)."""
    r0, _ = _render(method, di={"spatial": False})
    r1, f1 = _render(method, di={"center_weight": K1})
    r2, f2 = _render(method, di={"center_weight": K2})
    a, b, c = (r._di_state.reservoir for r in (r0, r1, r2))
    _assert_no_nonfinite(f1, "di.cv_spatial", "di.cv_neighbor_F", "di.cv_spatial_out")
    assert torch.equal(b.W, c.W) and torch.equal(b.M, c.M) and torch.equal(b.p_hat, c.p_hat)
    assert torch.equal(a.M, torch.ones_like(a.M))                         # frame 0: every M_j = 1
    Mi = a.M.double()[:, None]
    Mj_sum = (b.M - a.M).double()[:, None]
    assert int((Mj_sum > 0).sum()) >= 100
    F_in, F1, F2 = a.F.double(), b.F.double(), c.F.double()
    predicted = (K2 - K1) * Mi * (F_in - F1) / (Mj_sum + K2 * Mi)
    torch.testing.assert_close(F2 - F1, predicted, rtol=0, atol=_tol(F1))
    assert int((predicted.abs() > 100 * _tol(F1)).any(-1).sum()) >= 50   # c = 1 would be caught
    assert not torch.equal(f1.color, f2.color)
    # default: eq. (7) with N = 0.8 x di.neighbors
    c7 = center_weight_closed_form(0.8 * trc.RenderConfig().di.neighbors)[0]
    (rd, _), (r7, _) = _render(method), _render(method, di={"center_weight": c7})
    assert torch.equal(rd._di_state.reservoir.F, r7._di_state.reservoir.F)


def _merge(F_in: torch.Tensor, links, k: float) -> torch.Tensor:
    """(k F_i + sum_j r_ij F_j + sum_j D_ij) / (n_i + k) in float64, from a pass's own links."""
    acc = k * F_in.double() + links.D_sum.double()
    for gi, jj, r, keep, _ in links.pairs:   # the round's pairs and which of them were kept (finite)
        acc.index_add_(0, gi[keep], r[keep].double() * F_in[jj[keep]].double())
    return acc / (links.n_valid.double() + k)[:, None]


@pytest.mark.parametrize("center_weight", [None, K2], ids=["recursion", "fixed"])
def test_path_cv_every_merge_uses_its_k(monkeypatch, center_weight):
    """``restcv``, 3 frames (temporal history from frame 1), U = 2 CV update rounds: each spatial pass
    and each update round returns F = (k F_in + sum_j r_ij F_j + sum_j D_ij) / (n + k) on its own
    inputs, with k the configured one (fixed) or the one the frame reports (variance recursion)."""
    calls = []
    real_reuse, real_update = pt_integrator.spatial_reuse, pt_integrator.spatial_update

    def reuse(rp, res, *args, **kw):
        F_in = res.F.clone()
        out, links = real_reuse(rp, res, *args, **kw)
        calls.append((F_in, out.F.clone(), links))
        return out, links

    def update(F, links, k):
        F_in = F.clone()
        out = real_update(F, links, k)
        calls.append((F_in, out.clone(), links))
        return out

    monkeypatch.setattr(pt_integrator, "spatial_reuse", reuse)
    monkeypatch.setattr(pt_integrator, "spatial_update", update)
    scene = trc.scenes.cornell_box("diffuse", width=SIZE, height=SIZE)
    r = trc.Renderer(scene, trc.RenderConfig(method="restcv", max_depth=4, seed=SEED, aovs=[], negative="keep",
                                             pt_reuse={"radius": 6.0, "center_weight": center_weight,
                                                       "spatial_update_rounds": 2}))
    for f in range(3):
        calls.clear()
        frame = r.render_frame()
        reported = frame.stats["restir_pt.center_weight"]
        assert len(calls) == len(reported) == 2
        if f > 0:
            assert frame.stats["restir_pt.temporal_reused"] > 100
        for p, ((F_in, F_out, links), k_rep) in enumerate(zip(calls, reported)):
            k = center_weight if center_weight is not None else k_rep
            assert abs(k - 1.0) > 0.02
            expected = _merge(F_in, links, k)
            tol = _tol(expected)
            torch.testing.assert_close(F_out.double(), expected, rtol=0, atol=tol, msg=f"frame {f} pass {p} (k {k})")
            assert int(((expected - _merge(F_in, links, 1.0)).abs() > 10 * tol).any(-1).sum()) >= 20, (f, p)   # k = 1 caught
        torch.testing.assert_close(r._pt_state.reservoir.F, calls[-1][1], rtol=0, atol=0)   # what the frame used
