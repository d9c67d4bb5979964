"""Kernels per frame (RenderConfig.count_kernels, torch_restcv/profile.py): the counter itself, per-frame
counts that are positive and deterministic, pt below restir_pt, and off by default (no key, same image)."""
import torch

import torch_restcv as trc
from torch_restcv.profile import KernelCounter, count_kernels

KEYS = ("kernels.aten", "kernels.views", "kernels.graphs", "kernels.compiled", "kernels.total")


def test_counter_counts_ops_and_views():
    x = torch.linspace(-1, 1, 64)
    with count_kernels() as kc:
        y = x * 2 + 1        # mul, add
        y.view(8, 8)         # a view
        y.sum()
    assert kc.aten == 4 and kc.views == 1 and kc.total == 3
    assert kc.ops["mul"] == 1 and kc.ops["view"] == 1
    assert kc.as_dict() == {"kernels.aten": 4, "kernels.views": 1, "kernels.graphs": 0, "kernels.compiled": 0,
                            "kernels.total": 3}


def test_counter_lets_torch_compile_compile():
    """Under the counter a compiled function still runs compiled (dynamo skips compiling under other modes)."""
    assert KernelCounter.ignore_compile_internals()


def _stats(method, n=2, **kw):
    scene = trc.scenes.cornell_box(width=12, height=12)
    r = trc.Renderer(scene, trc.RenderConfig(method=method, seed=3, threads=1, max_depth=6, aovs=[], **kw))
    return [r.render_frame() for _ in range(n)]


def test_counts_positive_deterministic_and_pt_below_restir_pt():
    pt = _stats("pt", count_kernels=True)
    pt2 = _stats("pt", count_kernels=True)
    rp = _stats("restir_pt", count_kernels=True)
    for frames in (pt, rp):
        for f in frames:
            s = {k: f.stats[k] for k in KEYS}
            assert s["kernels.aten"] > s["kernels.views"] > 0 and s["kernels.total"] > 0
            assert s["kernels.graphs"] == s["kernels.compiled"] == 0      # compile off
    assert [{k: f.stats[k] for k in KEYS} for f in pt] == [{k: f.stats[k] for k in KEYS} for f in pt2]
    for a, b in zip(pt, rp):
        assert a.stats["kernels.total"] < b.stats["kernels.total"]
    # frame 1 has temporal reuse: more work than frame 0 for restir_pt
    assert rp[1].stats["kernels.aten"] > rp[0].stats["kernels.aten"]


def test_off_by_default_and_frames_unchanged():
    assert trc.RenderConfig().count_kernels is False
    off = _stats("restir_pt")
    on = _stats("restir_pt", count_kernels=True)
    for a, b in zip(off, on):
        assert not any(k.startswith("kernels.") for k in a.stats)
        assert torch.equal(a.color, b.color)


def test_compiled_stages_report_their_kernels():
    """compile: on: the stage graphs still compile under the counter, their calls and kernels are counted, and
    a frame runs fewer kernels than eager (each graph fuses many ops)."""
    eager = _stats("pt", count_kernels=True)
    comp = _stats("pt", count_kernels=True, compile="on")
    for e, c in zip(eager, comp):
        assert c.stats["compile.on"] and not c.stats["compile.eager"]
        assert c.stats["kernels.graphs"] > 0 and c.stats["kernels.compiled"] > c.stats["kernels.graphs"]
        assert c.stats["kernels.aten"] < e.stats["kernels.aten"]
        assert c.stats["kernels.total"] < e.stats["kernels.total"]
    from torch_restcv.integrators import compiled

    used = compiled.PT_STAGES   # pt's whole vertex is one graph
    assert all(compiled._KERNELS[s] > 0 for s in used)   # recorded when compiled, here or before
