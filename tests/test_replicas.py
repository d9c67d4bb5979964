"""``RenderConfig.replicas``: R independent copies of a sequence rendered as row bands of one film.

Independence is what the statistical users rely on (the variance of a method from the spread of
its replicas, Noise2Noise pairs): no band may read another band's samples, through spatial
neighbours or temporal reprojection. The checks:

* the screen helpers keep every neighbour / reprojected pixel inside the pixel's own band, and on
  band 0 they are exactly the one-view helpers;
* replica 0 of an R-replica sequence is bit-identical to the one-view sequence with the same seed
  (any read across the band boundary would change it), for every method, with a moving camera
  and a moving shape (so temporal reprojection and shifts into last frame's scene are exercised);
* replica 1 of R = 2 and of R = 3 are identical (band 1 never reads band 2);
* the replicas are different estimates, and the spread of pt's replicas matches the variance of
  pt's per-pixel estimate measured independently (render_reference's passes).
"""
import math

import pytest
import torch

import torch_restcv as trc
from torch_restcv.errors import ConfigError
from torch_restcv.integrators.screen import reproject, spatial_neighbors

W, H = 12, 10
ANIM = {"camera": {"dolly": {"start": [0.0, 0.0, 3.9], "end": [0.25, 0.1, 3.7], "frames": 4}},
        "objects": {"short_box": {"keyframes": [{"frame": f, "translate": [0.15 * (f % 2), 0, 0]} for f in range(4)]}}}
METHODS = ["pt", "restir_di", "restcv_di", "restir_pt", "decoupled", "stcv", "restcv", "const_ratio"]


def _scene():
    return trc.scenes.cornell_box("glossy", width=W, height=H, max_depth=3)


def _frames(method, replicas, n=3, seed=3):
    r = trc.Renderer(_scene(), trc.RenderConfig(method=method, width=W, height=H, replicas=replicas, seed=seed,
                                                negative="keep", threads=1, jitter=method == "pt",
                                                pt_reuse={"radius": 6.0}, di={"radius": 6.0}),
                     animation=ANIM)
    return [r.render_frame() for _ in range(n)]


def test_neighbours_stay_in_their_band():
    R, vh, radius, K = 3, 7, 9.0, 12
    n = W * vh * R
    u = torch.rand(n, generator=torch.Generator().manual_seed(0))
    j, ok = spatial_neighbors(W, vh * R, u, K, radius, view_height=vh)
    band = torch.arange(n) // (W * vh)
    assert ok.any()
    assert torch.equal(band[j][ok], band[None, :].expand_as(j)[ok])
    # Band 0 is the one-view pattern; in band 1 the same offsets are kept or dropped as in a view.
    j1, ok1 = spatial_neighbors(W, vh, u[:W * vh], K, radius)
    assert torch.equal(j[:, :W * vh], j1) and torch.equal(ok[:, :W * vh], ok1)
    j1b, ok1b = spatial_neighbors(W, vh, u[W * vh:2 * W * vh], K, radius)
    assert torch.equal(ok[:, W * vh:2 * W * vh], ok1b)
    assert torch.equal(j[:, W * vh:2 * W * vh][ok1b], (j1b + W * vh)[ok1b])
    # Without bands the neighbours cross the band boundaries.
    jx, okx = spatial_neighbors(W, vh * R, u, K, radius)
    assert not torch.equal(band[jx][okx], band[None, :].expand_as(jx)[okx])


def test_reprojection_lands_in_the_pixel_band():
    sc = _scene()
    R = 3
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(W * H, 3, generator=g) * 1.6 - 0.8
    idx1, on1 = reproject(sc.camera, pts, W, H)
    idx, on = reproject(sc.camera, pts.repeat(R, 1), W, H * R, view_height=H)
    assert on1.any() and torch.equal(on, on1.repeat(R))
    for k in range(R):
        sl = slice(k * W * H, (k + 1) * W * H)
        assert torch.equal(idx[sl][on1], idx1[on1] + k * W * H)


@pytest.mark.parametrize("method", METHODS)
def test_replica_zero_is_the_single_view_sequence(method):
    many, one = _frames(method, 3), _frames(method, 1)
    for fm, f1 in zip(many, one):
        assert fm.color.shape == (3, H, W, 3) and f1.color.shape == (H, W, 3)
        assert torch.equal(fm.color[0], f1.color), method
        for name, a in fm.aovs.items():
            assert torch.equal(a[0], f1.aovs[name]), (method, name)
    # The other replicas are other estimates of the same image.
    assert not torch.equal(many[-1].color[1], many[-1].color[0])


@pytest.mark.parametrize("method", ["restir_di", "restcv"])
def test_band_one_never_reads_band_two(method):
    two, three = _frames(method, 2), _frames(method, 3)
    for a, b in zip(two, three):
        assert torch.equal(a.color[1], b.color[1]), method


def test_replica_spread_estimates_the_pixel_variance():
    """Var over R = 64 replicas of a 1-spp jittered pt frame vs the per-sample variance of pt at the
    same pixels (render_reference: variance of a 64-pass mean of 16 spp, times 64 * 16).

    Per-pixel sample variances are noisy; the test compares their image means, whose relative
    standard error is about sqrt(2 / (R - 1)) / sqrt(pixels) for each (a few percent), with a bound of 25 %.
    """
    sc, R = _scene(), 64
    cfg = dict(width=W, height=H, jitter=True, aovs=[], threads=1, max_depth=3)
    f = trc.Renderer(sc, trc.RenderConfig(replicas=R, seed=5, **cfg)).render_frame()
    var_rep = f.color.double().var(dim=0).mean().item()
    ref = trc.render_reference(sc, trc.RenderConfig(seed=6, **cfg), spp=64 * 16, passes=64)
    var_pt = (ref.variance.double() * 64 * 16).mean().item()
    assert var_rep > 0 and math.isfinite(var_pt)
    assert abs(var_rep / var_pt - 1.0) < 0.25, (var_rep, var_pt)


def test_frame_replica_views_and_errors(tmp_path):
    f = _frames("pt", 2, n=1)[0]
    assert f.replicas == 2 and f.replica(1).color.shape == (H, W, 3) and f.replica(1).replicas == 1
    assert torch.equal(f.replica(1).aovs["depth"], f.aovs["depth"][1])
    with pytest.raises(IndexError):
        f.replica(0).replica(1)
    with pytest.raises(ConfigError, match="replicas"):
        trc.RenderConfig(replicas=0)
    with pytest.raises(ConfigError, match="replicas"):
        trc.render_reference(_scene(), trc.RenderConfig(width=W, height=H, replicas=2), spp=4)


def test_job_writes_one_file_per_replica(tmp_path):
    from torch_restcv.jobs import JobConfig, run_job

    job = JobConfig(scene="builtin:cornell_box", frames=1,
                    render=dict(width=8, height=6, replicas=2, aovs=[]), output=dict(dir=str(tmp_path), png=False))
    summary = run_job(job)
    names = sorted(p.split("/")[-1] for p in summary["files"])
    assert len(names) == 2 and names[0].endswith("_r0.exr") and names[1].endswith("_r1.exr")
    from torch_restcv.io import read_exr

    assert read_exr(summary["files"][0])["color"].shape == (6, 8, 3)


def test_dataset_rejects_replicas():
    from torch_restcv.dataset_config import load_dataset_config

    with pytest.raises(ConfigError, match="replicas"):
        load_dataset_config({"scenes": ["builtin:cornell_box"], "render": {"replicas": 2}})
