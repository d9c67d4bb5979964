"""The lane split (integrators/lane_split.py): the graph pass that splits the small last axes of the compiled
stages' tensors into lane tensors.

Generated programs of the ops our stages use (3-vector arithmetic, trailing-axis reductions, broadcasts of lane
values, column picks and slices, concatenations, reshapes of the leading axes, unbinds, table gathers,
comparisons, casts, and ops the pass does not split) are traced to aten graphs the way inductor sees them (its decompositions, fake values); the split graph
must give the unsplit graph's values bit for bit, and must actually have split: no arithmetic node of a split
program keeps a small last axis.
"""
from __future__ import annotations

import random

import pytest
import torch
from torch.fx.experimental.proxy_tensor import make_fx

from torch_restcv.integrators import compiled, lane_split

aten = torch.ops.aten
N = 37    # lanes: not a multiple of any vector width


def _trace(fn, *args):
    from torch._inductor.decomposition import select_decomp_table
    return make_fx(fn, decomposition_table=select_decomp_table(), tracing_mode="fake")(*args)


def _split_copy(gm):
    """A copy of ``gm`` with the pass run on its graph."""
    g2 = torch.fx.GraphModule(gm, _copy_graph(gm.graph))
    lane_split.split_lanes(g2.graph)
    g2.recompile()
    return g2


def _copy_graph(graph):
    new = torch.fx.Graph()
    env = {}
    out = new.graph_copy(graph, env)
    new.output(out)
    for old, n in env.items():
        n.meta = dict(old.meta)
    return new


def _program(rng: random.Random):
    """A random stage-like program over lanes: (fn, inputs). Values stay finite (no division by ~0, sqrt of
    |x| + 1), so that outputs compare bit for bit."""
    steps = [rng.randrange(14) for _ in range(rng.randint(4, 14))]
    k_out = rng.choice([0, 1, 2])

    def fn(a, b, s, t, table, idx):
        vecs, lanes = [a, b], [s, t]
        for op in steps:
            x, y = rng_pick(vecs, op), rng_pick(vecs, op + 1)
            u = rng_pick(lanes, op)
            if op == 0:
                vecs.append(x * y + u.unsqueeze(-1))
            elif op == 1:
                lanes.append((x * y).sum(-1))
            elif op == 2:
                vecs.append(x / ((x * x).sum(-1, keepdim=True).sqrt() + 1.0))
            elif op == 3:
                vecs.append(torch.where((x[:, 2] > u).unsqueeze(-1), x, -y))
            elif op == 4:
                lanes.append(x.amax(-1) - x.amin(-1) + x[:, 1])
            elif op == 5:
                vecs.append(torch.cat([x[:, 1:], u.unsqueeze(-1)], -1))
            elif op == 6:
                vecs.append(table[idx] * x + table.index_select(0, idx))
            elif op == 7:
                vecs.append(torch.stack([x[:, 0] * u, x[:, 1] - u, x[:, 2].clamp(-0.5, 0.5)], -1))
            elif op == 8:
                lanes.append(((x > 0.1).sum(-1) + (y < 0).any(-1).to(torch.int64)).to(x.dtype))
            elif op == 9:
                vecs.append(torch.linalg.cross(x, y) + x.abs().sqrt())
            elif op == 10:   # ops the pass keeps whole: a matrix product and a reshape
                vecs.append((x @ torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.0, 0.25], [0.5, 0.0, 1.0]]))
                            .reshape(-1).reshape(-1, 3))
            elif op == 11:
                vecs.append(torch.maximum(x, y).exp().clamp_max(10.0) * (u > 0).to(x.dtype).unsqueeze(-1))
            elif op == 12:   # leading axes reshaped around arithmetic (DI's k samples per surface)
                pairs = (x.reshape(-1, 1, 3) * y.unsqueeze(1)).reshape(-1, 3)
                vecs.append(pairs + (u.unsqueeze(-1) * 2.0).reshape(-1, 1).expand(-1, 3))
            else:
                c0, c1, c2 = (x * y).unbind(-1)
                lanes.append(c0 - c1 * c2)
        outs = (vecs[-1], lanes[-1], vecs[len(vecs) // 2])
        return outs[: k_out + 1]

    def rng_pick(items, salt):
        return items[(salt * 7 + len(items)) % len(items)]

    g = torch.Generator().manual_seed(rng.randrange(1 << 30))
    inputs = (torch.randn(N, 3, generator=g), torch.randn(N, 3, generator=g), torch.randn(N, generator=g),
              torch.rand(N, generator=g), torch.randn(50, 3, generator=g), torch.randint(0, 50, (N,), generator=g))
    return fn, inputs


@pytest.mark.parametrize("case", range(40))
def test_split_graphs_give_the_unsplit_graphs_bits(case):
    fn, inputs = _program(random.Random(case))
    gm = _trace(fn, *inputs)
    want = gm(*inputs)
    got = _split_copy(gm)(*inputs)
    assert len(got) == len(want)
    for w, o in zip(want, got):
        assert o.shape == w.shape and o.dtype == w.dtype
        assert torch.equal(o, w), f"case {case}: max |diff| {float((o - w).abs().max())}"


def _arith_with_small_last_axis(graph) -> list:
    """The pointwise and reduction nodes whose value has a small last axis (what the pass splits)."""
    out = []
    for n in graph.nodes:
        v = n.meta.get("val")
        if (n.op == "call_function" and isinstance(n.target, torch._ops.OpOverload)
                and (torch.Tag.pointwise in n.target.tags or n.target is aten.sum.dim_IntList)
                and isinstance(v, torch.Tensor) and v.dim() >= 2 and v.shape[-1] == 3):
            out.append(n)
    return out


def test_the_pass_splits_vector_arithmetic_into_lane_tensors():
    """The reconnection's kind of geometry: after the split no arithmetic node works on (N, 3) rows, every
    component is an (N,) lane tensor, and the values are the unsplit graph's."""
    def geometry(p, n, tri, verts):
        v0, v1, v2 = verts[tri[:, 0]], verts[tri[:, 1]], verts[tri[:, 2]]
        e1, e2 = v1 - v0, v2 - v0
        d = v0 + 0.3 * e1 + 0.2 * e2 - p
        d2 = (d * d).sum(-1)
        w = d / d2.sqrt().unsqueeze(-1)
        return torch.where((w * n).sum(-1) > 0, 1.0 / d2, torch.zeros_like(d2)), w * 2.0

    g = torch.Generator().manual_seed(1)
    args = (torch.randn(N, 3, generator=g), torch.randn(N, 3, generator=g), torch.randint(0, 9, (N, 3), generator=g),
            torch.randn(9, 3, generator=g) + 4.0)
    gm = _trace(geometry, *args)
    assert len(_arith_with_small_last_axis(gm.graph)) >= 8
    split = _split_copy(gm)
    assert _arith_with_small_last_axis(split.graph) == []
    for w, o in zip(gm(*args), split(*args)):
        assert torch.equal(w, o)


def test_graphs_off_the_cpu_are_left_alone():
    """A graph whose values are on another device (here ``meta``) keeps every node."""
    gm = _trace(lambda a, b: (a * b).sum(-1) + a[:, 0], torch.randn(N, 3), torch.randn(N, 3))
    graph = _copy_graph(gm.graph)
    for n in graph.nodes:
        v = n.meta.get("val")
        if isinstance(v, torch.Tensor):
            with v.fake_mode:
                n.meta["val"] = torch.empty(v.shape, dtype=v.dtype, device="meta")
    before = [str(n) for n in graph.nodes]
    lane_split.split_lanes(graph)
    assert [str(n) for n in graph.nodes] == before


def test_a_failing_rule_leaves_the_graph_whole(monkeypatch):
    """A rule that raises midway: the pass drops what it built, and the graph computes what it did."""
    fn, inputs = _program(random.Random(3))
    gm = _trace(fn, *inputs)
    want = gm(*inputs)
    calls = {"n": 0}
    real = lane_split._Splitter.rewrite

    def flaky(self, node):
        calls["n"] += 1
        if calls["n"] == 6:
            raise RuntimeError("rule failed")
        return real(self, node)

    monkeypatch.setattr(lane_split._Splitter, "rewrite", flaky)
    whole = _copy_graph(gm.graph)
    whole.eliminate_dead_code()   # the pass drops dead nodes in any case
    before = [str(n) for n in whole.nodes]
    split = _split_copy(gm)
    assert calls["n"] >= 6
    assert [str(n) for n in split.graph.nodes] == before
    for w, o in zip(want, split(*inputs)):
        assert torch.equal(w, o)


def test_compiled_stages_carry_the_pass_and_a_switch_turns_it_off(monkeypatch):
    """inductor's stages get the pass; ``LANE_SPLIT = False`` gives plain ones, as a separate process-wide entry
    (A/B in one process)."""
    opts = lane_split.inductor_options()
    assert isinstance(opts["post_grad_custom_pre_pass"], lane_split.LaneSplit)
    assert opts["post_grad_custom_pre_pass"].uuid() == lane_split.LaneSplit().uuid()   # inductor's cache key
    monkeypatch.setattr(compiled, "_COMPILED", {})
    monkeypatch.setattr(compiled, "BACKEND", "inductor")
    with_split = compiled._compiled("interaction")
    monkeypatch.setattr(compiled, "LANE_SPLIT", False)
    without = compiled._compiled("interaction")
    assert without is not with_split and compiled._compiled("interaction") is without
    assert set(compiled._COMPILED) == {("interaction", "inductor", True), ("interaction", "inductor", False)}


def test_inductor_compiles_a_split_graph_to_the_unsplit_values():
    """End to end through torch.compile (inductor's C++): the pass as its hook gives the values of the same
    function compiled without it, to float rounding (inductor may reassociate either graph)."""
    def shade(n, w, albedo, s):
        cos = (n * w).sum(-1).clamp_min(0.0)
        return albedo * (cos / torch.pi).unsqueeze(-1) + s.unsqueeze(-1) * w.abs(), cos.amax(-1, keepdim=True)

    g = torch.Generator().manual_seed(2)
    args = (torch.nn.functional.normalize(torch.randn(1000, 3, generator=g), dim=-1),
            torch.nn.functional.normalize(torch.randn(1000, 3, generator=g), dim=-1),
            torch.rand(1000, 3, generator=g), torch.rand(1000, generator=g))
    plain = torch.compile(shade, dynamic=False)(*args)
    split = torch.compile(shade, dynamic=False, options=lane_split.inductor_options())(*args)
    eager = shade(*args)
    for p, s, e in zip(plain, split, eager):
        torch.testing.assert_close(s, p, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(s, e, rtol=1e-6, atol=1e-7)


@pytest.mark.slow   # AOT-traces pt's stages
def test_split_eager_backend_splits_the_real_stage_graphs(monkeypatch):
    """The tests' traced backend (:func:`lane_split.split_eager`, what ``traced_only`` in test_compile.py sets):
    pt's stages on the Cornell box, compiled through it, run the lane split on their real graphs (no arithmetic on
    (N, 3) rows is left in the vertex graph) and give eager's image to float rounding."""
    import torch_restcv as trc
    from torch_restcv.testing.stages import trace_only

    seen = []
    orig = lane_split.split_lanes

    def counting(graph, strict=False):
        rows = len(_arith_with_small_last_axis(graph))
        orig(graph, strict=strict)
        seen.append((rows, len(_arith_with_small_last_axis(graph))))

    monkeypatch.setattr(lane_split, "split_lanes", counting)
    trace_only(monkeypatch)
    box = trc.scenes.cornell_box("diffuse", width=8, height=6)
    cfg = dict(aovs=[], method="pt", max_depth=3, seed=4)
    eager, comp = trc.Renderer(box, trc.RenderConfig(**cfg)), trc.Renderer(box, trc.RenderConfig(compile="on", **cfg))
    for _ in range(2):
        e, c = eager.render_frame(), comp.render_frame()
        assert c.stats["compile.eager"] == [] and float(e.color.amax()) > 0
        torch.testing.assert_close(c.color, e.color, rtol=1e-5, atol=1e-6 * float(e.color.mean()))
    assert seen and max(before for before, _ in seen) > 50
    assert all(after == 0 for before, after in seen if before > 50), seen
