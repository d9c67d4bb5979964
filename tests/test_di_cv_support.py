"""The DI control variate's F and the reservoir's W g(y) estimate the same integral (of the proxy g).

Found by the random-scene sweep (scene 2: a Beckmann roughconductor, alpha 0.07, beside smooth plastic
and a smooth conductor): with the luminance target, a glossy pixel's reservoir holds light points
where p̂ is down to 1e-20 while the diffuse proxy g is ~0.1, so W g(y) = w_sum g(y) / p̂(y) is
unbounded; after one temporal pass E[F - W g] was 5.9 standard errors from 0 at such a pixel, and the
spatial merge spread the excess (restcv_di 2x too bright there, |z| 6.8 with 1024 sequences). The
default target for the CV (``di.target: auto`` -> ``proxy``) contains g's lobe, so g / p̂ is bounded.

Test: 256 independent sequences (replicas) of 3 frames, spatial reuse off (the temporal update alone);
at every pixel with a non-delta BSDF the mean of F - W g(y) over the sequences must be 0: z from their
spread, Holm-Bonferroni over pixels at 0.01. The luminance target is shown to fail the same check.
"""
import numpy as np
import pytest

import torch_restcv as trc
from torch_restcv.integrators.restir_di import _g_own
from torch_restcv.testing import generate_scene
from torch_restcv.testing.stats import holm_adjusted, p_values

R, FRAMES, ALPHA = 256, 3, 0.01


def _holm_min_p(tmp_path, target):
    rs = generate_scene(2, tmp_path, width=16, height=16, frames=FRAMES)
    r = trc.Renderer(trc.load_scene(rs.xml), trc.RenderConfig(
        method="restcv_di", seed=1000, aovs=[], threads=1, max_depth=3, replicas=R, negative="keep",
        di={"radius": 6.0, "spatial": False, "target": target}))
    for _ in range(FRAMES):
        r.render_frame()
    st = r._di_state
    d = (st.reservoir.F - st.reservoir.W[:, None] * _g_own(st.surface, st.reservoir, r._di)).double()
    d = d.view(R, 256, 3)[..., 1]                                   # green: the brightest channel here
    live = (st.surface.valid & st.surface.smooth).view(R, 256)[0]
    se = d.std(0) / R ** 0.5
    ok = live & (se > 0)
    z = (d.mean(0)[ok] / se[ok]).numpy()
    return float(np.nanmin(holm_adjusted(p_values(z, R - 1)))), float(np.abs(z).max())


@pytest.mark.slow
def test_cv_integral_estimates_agree_at_glossy_pixels(tmp_path):
    p_auto, z_auto = _holm_min_p(tmp_path / "auto", "auto")
    assert p_auto > ALPHA, (p_auto, z_auto)
    p_lum, z_lum = _holm_min_p(tmp_path / "lum", "luminance")
    assert p_lum <= ALPHA, (p_lum, z_lum)      # the check sees the old target's failure
