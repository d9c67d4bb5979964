"""Host syncs per frame: the counter itself, and the pinned per-frame budgets (issue 16, part 2)."""
import pytest
import torch

import torch_restcv as trc
from torch_restcv.syncs import SyncCounter

DEPTH = 8


def test_counter_counts_each_kind():
    x = torch.linspace(-1, 1, 64)
    with SyncCounter() as sc:
        m = x > 0
        torch.nonzero(m)
        x[m]                       # boolean-mask indexing
        bool(m.any())              # _local_scalar_dense
        torch.unique(x)
        torch.masked_select(x, m)
        x.index_select(0, torch.arange(4))   # not a sync
        torch.where(m, x, -x)                # not a sync
    assert sc.as_dict() == {"nonzero": 1, "index(bool)": 1, "item": 1, "unique": 1, "masked_select": 1, "total": 5}


def _frames(method, variant="diffuse", n=2, **kw):
    scene = trc.scenes.cornell_box(variant, width=16, height=16)
    cfg = trc.RenderConfig(method=method, width=16, height=16, max_depth=DEPTH, seed=0, threads=1, **kw)
    r = trc.Renderer(scene, cfg)
    return [r.render_frame() for _ in range(n)]


def test_count_syncs_off_is_free_and_on_changes_nothing():
    off = _frames("pt", n=1)[0]
    on = _frames("pt", n=1, count_syncs=True)[0]
    assert "syncs" not in off.stats
    assert on.stats["syncs"]["total"] > 0 and on.stats["syncs"]["embree_batches"] > 0
    assert torch.equal(off.color, on.color)


# Per-frame budgets, 16x16 built-in Cornell box (diffuse), max_depth 8, second frame (temporal reuse on).
# pt: one compaction per bounce (the bounce engine) plus a small constant; the reuse methods add the
# candidate wavefront, the shifts (one compaction per replayed vertex and per shift kind) and the DI
# stages. Before the bounce engine: pt 45, restir_pt 220, restcv 244; with it: 16, 111, 135. The DI
# reuse passes and restir_pt's shifts then learned to skip empty samples (a `nonzero` of W > 0 per pass:
# DI spatial on veach-ajar 50.6 -> 24.0 ms on the CPU, where a sync is free): 16, 149, 167.
BUDGET = {"pt": DEPTH + 10, "restir_pt": 155, "restcv": 175}


@pytest.mark.parametrize("method", sorted(BUDGET))
def test_frame_sync_budget(method):
    s = _frames(method, count_syncs=True)[-1].stats["syncs"]
    assert s["total"] <= BUDGET[method], s
    if method == "pt":   # one nonzero per vertex (the engine) + one for the AOVs, no boolean-mask indexing
        assert s.get("nonzero", 0) <= DEPTH + 1 and s.get("index(bool)", 0) == 0, s
