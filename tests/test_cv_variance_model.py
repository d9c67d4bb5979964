"""The centre-weight variance model of ReSTCV (supplement section 1, eq. 1-8; docs/algorithm.md 2.5):
iterating the per-frame recursion (temporal pass, then spatial pass) converges to the closed form."""
import math

import pytest

from torch_restcv.cv import CenterWeight, CVMode, center_weight_closed_form, cv_rules


@pytest.mark.parametrize("n_hat", [0.8, 1.6, 2.4, 3.2, 4.0, 8.0])
def test_recursion_converges_to_eq7_eq8(n_hat):
    cw = CenterWeight(n_hat)
    for _ in range(200):
        cw.temporal_pass()
        k = cw.spatial_pass()
    k_star, ratio = center_weight_closed_form(n_hat)
    assert k == pytest.approx(k_star, rel=1e-6)
    assert cw.var_F / cw.var_D == pytest.approx(ratio, rel=1e-6)          # eq. (8): Var(F_spatial) / Var(D)
    # eq. (6): the fixed point satisfies c (V + V_D) = V + 2 V_D and eq. (4) maps V to itself.
    v = cw.var_F
    assert k_star * (v + 1.0) == pytest.approx(v + 2.0, rel=1e-6)
    vt = v + 1.0
    assert vt * (k_star / (k_star + n_hat)) ** 2 + n_hat * (vt + 1.0) / (k_star + n_hat) ** 2 == pytest.approx(v, rel=1e-6)


def test_paper_values_and_release_ramp():
    k, ratio = center_weight_closed_form(2.4)                               # 3 neighbours x 0.8
    assert k == pytest.approx(1.6) and ratio == pytest.approx(2.0 / 3.0)
    assert center_weight_closed_form(3.2)[0] == pytest.approx(1.659, abs=1e-3)
    assert center_weight_closed_form(4.0)[0] == pytest.approx(1.70, abs=1e-2)
    # After a reset (var_F = 1.5 H = 30): frame 0 has no temporal pass, later frames do.
    cw = CenterWeight(2.4, history=20.0)
    ks = [cw.spatial_pass()]
    for _ in range(12):
        cw.temporal_pass()
        ks.append(cw.spatial_pass())
    assert ks[0] == pytest.approx(31 / 30)
    assert [round(x, 2) for x in ks[1:5]] == [1.10, 1.24, 1.41, 1.53]
    assert all(a < b for a, b in zip(ks, ks[1:])) and ks[-1] == pytest.approx(1.6, abs=5e-3)
    cw.reset()
    assert cw.var_F == 30.0 and cw.spatial_pass() == pytest.approx(31 / 30)


def test_fixed_and_untracked():
    cw = CenterWeight(2.4, fixed=1.25)
    assert cw.spatial_pass() == 1.25
    cw = CenterWeight(2.4, track=False)
    v = cw.var_F
    cw.spatial_pass()
    assert cw.var_F == v


def test_modes_table():
    """docs/algorithm.md section 3: which switches each mode turns on (the one mode switch in cv.py)."""
    r = {m: cv_rules(m) for m in CVMode}
    assert not r[CVMode.DISABLE].output_F
    assert r[CVMode.DECOUPLED].decoupled and not r[CVMode.DECOUPLED].control and not r[CVMode.DECOUPLED].center_k
    assert r[CVMode.RESTCV].control and r[CVMode.RESTCV].ratio_round0 and r[CVMode.RESTCV].center_k
    assert not r[CVMode.CONST_RATIO].ratio_round0 and r[CVMode.CONST_RATIO].ratio_update and r[CVMode.CONST_RATIO].center_k
    assert not r[CVMode.STCV].resample and not r[CVMode.STCV].center_k and r[CVMode.STCV].ratio_round0
    assert all(r[m].resample for m in CVMode if m is not CVMode.STCV)
    assert cv_rules("restcv") == r[CVMode.RESTCV]
    with pytest.raises(ValueError):
        cv_rules("bogus")
