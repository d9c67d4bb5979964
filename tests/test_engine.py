"""The bounce engine (tracing/bounce.py): packed lane state, fixed-shape shadow rays and misses."""
import torch

import torch_restcv as trc
from torch_restcv.accel import EmbreeIntersector
from torch_restcv.tracing.bounce import Lanes
from torch_restcv.scene.transforms import look_at


def test_lanes_compact_keeps_rows_of_every_field():
    n = 7
    g = torch.Generator().manual_seed(0)
    fields = dict(a=torch.randn(n, 3, generator=g), b=torch.randn(n, generator=g), c=torch.arange(n),
                  d=torch.randint(0, 9, (n, 2), generator=g), e=torch.rand(n, generator=g) > 0.5,
                  f=torch.zeros(n, 0, dtype=torch.int64))
    lanes = Lanes(**fields)
    lanes.g = torch.randn(n, 2, 2, generator=g)      # added later (a recorder's field)
    fields["g"] = lanes.g
    idx = torch.tensor([5, 0, 3])
    lanes.compact(idx)
    assert len(lanes) == 3
    for k, v in fields.items():
        got = getattr(lanes, k)
        assert got.dtype == v.dtype and torch.equal(got, v[idx]), k


def _wall():
    # One triangle in the plane z = 1 covering (0..2, 0..2).
    return EmbreeIntersector(torch.tensor([[[0.0, 0, 1], [2, 0, 1], [0, 2, 1]]]), threads=1)


def test_masked_shadow_rays_are_skipped():
    emb = _wall()
    p0 = torch.tensor([[0.2, 0.2, 0.0], [0.2, 0.2, 0.0], [5.0, 5.0, 0.0], [5.0, 5.0, 0.0]])
    p1 = p0 + torch.tensor([0.0, 0.0, 2.0])
    n = torch.tensor([[0.0, 0.0, 1.0]]).expand(4, 3)
    full = emb.visible(p0, n, p1, -n)
    assert full.tolist() == [False, False, True, True]
    rays0 = emb.stats["rays"]
    mask = torch.tensor([True, False, True, False])
    assert emb.visible(p0, n, p1, -n, mask=mask).tolist() == [False, False, True, False]
    assert emb.stats["rays"] - rays0 == 2     # masked rays are not counted as traced


def test_negative_tmax_is_a_miss():
    emb = _wall()
    o = torch.tensor([[0.2, 0.2, 0.0], [0.2, 0.2, 0.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    hit = emb.intersect(o, d, torch.tensor([float("inf"), -1.0]))
    assert hit.valid.tolist() == [True, False] and hit.prim.tolist() == [0, -1]


def test_pt_with_environment_misses_stay_in_lane():
    """An open scene: misses are masked in their lanes (no compaction) and must add exactly the environment."""
    scene = trc.load_scene({"type": "scene",
                            "sensor": {"type": "perspective", "fov": 40, "film": {"type": "hdrfilm", "width": 8, "height": 8},
                                       "to_world": look_at([0, 0, 5], [0, 0, 0], [0, 1, 0]).tolist()},
                            "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.5, 0.25, 1.0]}},
                            "ball": {"type": "sphere", "radius": 1.0,
                                     "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}}})
    cfg = trc.RenderConfig(method="pt", width=8, height=8, max_depth=4, seed=0, threads=1, aovs=[])
    img = trc.Renderer(scene, cfg).render_frame().color
    # A black ball: pixels that hit it are 0, the others see exactly the environment.
    env = torch.tensor([0.5, 0.25, 1.0])
    px = img.reshape(-1, 3)
    is_env = (px - env).abs().max(-1).values < 1e-6
    assert bool(is_env.any()) and bool((~is_env).any())
    assert torch.all(px[~is_env] == 0)
