import math

import numpy as np
import pytest
import torch

from torch_restcv.accel import EmbreeIntersector, offset_ray_origin


def _quad(z=0.0, size=1.0):
    s = size
    return torch.tensor([[[-s, -s, z], [s, -s, z], [s, s, z]], [[-s, -s, z], [s, s, z], [-s, s, z]]], dtype=torch.float32)


def test_intersect_hit_and_miss(device):
    emb = EmbreeIntersector(_quad().to(device), threads=2)
    o = torch.tensor([[0.2, 0.3, 2.0], [5.0, 5.0, 2.0], [0.0, 0.0, -1.0]], device=device)
    d = torch.tensor([[0, 0, -1.0], [0, 0, -1.0], [0, 0, -1.0]], device=device)
    h = emb.intersect(o, d)
    assert h.valid.tolist() == [True, False, False]
    assert h.t.device == o.device
    assert math.isclose(float(h.t[0]), 2.0, rel_tol=1e-6)
    assert math.isinf(float(h.t[1])) and int(h.prim[1]) == -1
    # barycentrics reproduce the hit point
    v = _quad()[int(h.prim[0])]
    b1, b2 = h.bary[0].cpu()
    p = (1 - b1 - b2) * v[0] + b1 * v[1] + b2 * v[2]
    assert torch.allclose(p, torch.tensor([0.2, 0.3, 0.0]), atol=1e-6)


def test_tmax_and_occluded():
    emb = EmbreeIntersector(_quad(), threads=1)
    o = torch.tensor([[0.0, 0.0, 1.0]] * 2)
    d = torch.tensor([[0, 0, -1.0]] * 2)
    occ = emb.occluded(o, d, torch.tensor([0.5, 1.5]))
    assert occ.tolist() == [False, True]
    h = emb.intersect(o, d, torch.tensor([0.5, 1.5]))
    assert h.valid.tolist() == [False, True]


def test_threaded_batches_match_single_thread():
    torch.manual_seed(0)
    import trimesh

    m = trimesh.creation.icosphere(3)
    v = torch.tensor(m.vertices[m.faces], dtype=torch.float32)
    n = 100_000
    o = torch.zeros(n, 3)
    d = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    a = EmbreeIntersector(v, threads=1).intersect(o, d)
    b = EmbreeIntersector(v, threads=2).intersect(o, d)
    assert torch.equal(a.prim, b.prim) and torch.equal(a.t, b.t) and bool(a.valid.all())


def test_offset_avoids_self_intersection_and_leaks():
    """Rays spawned from hit points never re-hit their surface; shadow rays through a wall are blocked."""
    torch.manual_seed(1)
    emb = EmbreeIntersector(_quad(z=0.0, size=100.0))
    n = 20000
    # points on the plane far from the origin (large coordinates stress float32)
    p = torch.cat([torch.rand(n, 2) * 160 - 80, torch.zeros(n, 1)], dim=-1)
    ng = torch.tensor([[0, 0, 1.0]]).expand(n, 3)
    d = torch.nn.functional.normalize(torch.randn(n, 3), dim=-1)
    d[:, 2] = d[:, 2].abs() + 1e-3  # leaving upwards, including grazing directions
    d = torch.nn.functional.normalize(d, dim=-1)
    h = emb.intersect(offset_ray_origin(p, ng, d), d)
    assert not bool(h.valid.any()), "self-intersection (acne)"
    # points just below/above: a shadow segment crossing the plane must be blocked
    a = p + torch.tensor([0, 0, 1e-3])
    b = p - torch.tensor([0, 0, 1e-3])
    vis = emb.visible(a, ng, b, -ng)
    assert not bool(vis.any()), "light leak through the plane"
    # the segment between two points of the plane itself is free (its own surface does not block it)
    q = p.roll(1, 0)
    assert bool(emb.visible(p, ng, q + torch.tensor([0, 0, 1.0]), ng).all())


def test_rebuild_moves_geometry():
    emb = EmbreeIntersector(_quad(z=0.0))
    o, d = torch.tensor([[0.0, 0, 5]]), torch.tensor([[0, 0, -1.0]])
    assert math.isclose(float(emb.intersect(o, d).t[0]), 5.0, rel_tol=1e-6)
    emb.build(_quad(z=1.0))
    assert math.isclose(float(emb.intersect(o, d).t[0]), 4.0, rel_tol=1e-6)


def test_empty_scene():
    emb = EmbreeIntersector(torch.zeros(0, 3, 3))
    h = emb.intersect(torch.zeros(3, 3), torch.tensor([[0, 0, 1.0]] * 3))
    assert not bool(h.valid.any())
