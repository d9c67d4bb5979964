"""Embree queries as torch custom ops (torch_restcv/accel/ops.py): the ops answer what the direct calls
answer, bit for bit; a function that makes rays, queries them and shades the hits compiles as one graph
(fullgraph, eager and inductor backends) and equals eager; torch.library.opcheck passes."""
import pytest
import torch

import torch_restcv as trc
from torch_restcv.accel import EmbreeIntersector, intersector, ops
from torch_restcv.integrators import SceneGeometry


@pytest.fixture(scope="module")
def box():
    geo = SceneGeometry(trc.scenes.cornell_box(width=8, height=8), torch.device("cpu"))
    return geo, EmbreeIntersector(geo.vertices, threads=1)


def _rays(n=500, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.rand(n, 3, generator=g) * 0.4 - 0.2
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return o, d, torch.rand(n, generator=g) * 2.0


def test_ops_equal_direct_queries(box):
    _, isect = box
    o, d, tmax = _rays()
    for tm in (None, tmax, torch.where(tmax > 1.0, tmax, torch.full_like(tmax, -1.0))):
        a, b = isect.intersect(o, d, tm), ops.intersect(isect, o, d, tm)
        for k in ("t", "prim", "bary", "valid"):
            x, y = getattr(a, k), getattr(b, k)
            assert x.dtype == y.dtype and torch.equal(x, y), k
        assert 0 < int(b.valid.sum()) < len(o)
    assert torch.equal(isect.occluded(o, d, tmax), ops.occluded(isect.id, o, d, tmax))
    p0, p1 = o, o + d
    assert torch.equal(isect.visible(p0, d, p1, -d), ops.visible(isect, p0, d, p1, -d))
    m = tmax > 1.0
    assert torch.equal(isect.visible(p0, d, p1, -d, m), ops.visible(isect, p0, d, p1, -d, m))
    # empty batches and the stats
    r0 = isect.stats["batches"]
    e = ops.intersect(isect, o[:0], d[:0])
    assert e.t.shape == (0,) and e.bary.shape == (0, 2) and e.prim.dtype == torch.int64
    ops.occluded(isect, o, d, tmax)
    assert isect.stats["batches"] == r0 + 1


def test_registry_is_weak_and_keyed_by_id(box):
    geo, isect = box
    assert intersector(isect.id) is isect
    other = EmbreeIntersector(geo.vertices, threads=1)
    i = other.id
    assert i != isect.id and intersector(i) is other
    del other
    import gc

    gc.collect()
    with pytest.raises(KeyError):
        intersector(i)


def _shade_fn(scene_id: int, normals: torch.Tensor):
    """Rays from a point grid, their closest hits, and a shading of the hits: |n . d| / (1 + t), 0 on a miss."""
    def fn(u: torch.Tensor):
        o = torch.stack([u[:, 0] * 0.4 - 0.2, u[:, 1] * 0.4 - 0.2, torch.zeros_like(u[:, 0])], -1)
        d = torch.nn.functional.normalize(torch.stack([u[:, 0] - 0.5, u[:, 1] - 0.5, -torch.ones_like(u[:, 0])], -1), dim=-1)
        t, prim, bary, valid = torch.ops.torch_restcv.intersect(scene_id, o, d, None)
        n = normals.index_select(0, prim.clamp_min(0))
        blocked = torch.ops.torch_restcv.occluded(scene_id, o, -d, torch.full_like(t, 0.1))
        shade = (n * d).sum(-1).abs() / (1.0 + torch.nan_to_num(t, posinf=0.0))
        return torch.where(valid & ~blocked, shade, torch.zeros_like(shade)), bary.sum(-1)
    return fn


@pytest.mark.parametrize("backend", ["eager", "inductor"])
def test_compiled_pass_with_ray_queries_is_one_graph(box, backend):
    geo, isect = box
    v = geo.vertices
    normals = torch.nn.functional.normalize(torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), dim=-1)
    fn = _shade_fn(isect.id, normals)
    u = torch.rand(300, 2, generator=torch.Generator().manual_seed(1))
    want = fn(u)
    graphs = []

    def counting(gm, example_inputs):
        graphs.append(gm)
        if backend == "eager":
            return gm.forward
        from torch._inductor.compile_fx import compile_fx

        return compile_fx(gm, example_inputs)

    torch._dynamo.reset()
    got = torch.compile(fn, fullgraph=True, backend=counting)(u)   # fullgraph: a graph break raises
    assert len(graphs) == 1
    ops_in_graph = " ".join(str(nd.target) for nd in graphs[0].graph.nodes if nd.op == "call_function")
    assert "torch_restcv.intersect" in ops_in_graph and "torch_restcv.occluded" in ops_in_graph
    assert (want[0] > 0).any()
    for a, b in zip(want, got):
        if backend == "eager":
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_opcheck(box):
    _, isect = box
    o, d, tmax = _rays(64)
    torch.library.opcheck(torch.ops.torch_restcv.intersect.default, (isect.id, o, d, tmax))
    torch.library.opcheck(torch.ops.torch_restcv.intersect.default, (isect.id, o, d, None))
    torch.library.opcheck(torch.ops.torch_restcv.occluded.default, (isect.id, o, d, tmax))


def test_compiled_nee_stage_holds_the_shadow_query():
    """tracing/bounce.py's sample_emitter_visible: eager it is sample_emitter + shadow_test; compiled
    (compile: on) it is one graph with the torch_restcv::occluded op inside and agrees with eager."""
    from torch_restcv.integrators.compiled import Stages
    from torch_restcv.tracing.bounce import sample_emitter_visible
    from torch_restcv.tracing import bounce

    r = trc.Renderer(trc.scenes.cornell_box(width=16, height=16), trc.RenderConfig(threads=1, aovs=[]))
    ctx = r.ctx
    from torch_restcv.scene.camera import film_position, generate_rays

    pix = torch.arange(256)
    o, d = generate_rays(r.camera, film_position(pix, 16, 16, 0.5), 16, 16)
    hit = ctx.intersector.intersect(o, d)
    idx = torch.nonzero(hit.valid).flatten()
    si = bounce.interaction(ctx, hit.prim[idx], hit.bary[idx])
    v = bounce.shade(ctx, si, -d[idx])
    key = idx * 7919 + 17
    es0, vis0 = sample_emitter_visible(ctx, v, si, key, 1, None, 0.0)
    es1 = bounce.sample_emitter(ctx, v, key, 1, None, 0.0)
    assert torch.equal(vis0, bounce.shadow_test(ctx, si.p, si.ng, es1.ls.p, es1.ls.n, es1.ok))
    assert vis0.any() and not vis0.all()
    st = Stages("on", {})
    es2, vis2 = st.sample_emitter_visible(ctx, v, si, key, 1, None, 0.0)
    assert "sample_emitter_visible" not in st.eager_stages
    assert torch.equal(vis2, vis0)
    torch.testing.assert_close(es2.value(), es0.value(), rtol=1e-5, atol=1e-6)
