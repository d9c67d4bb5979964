"""Host syncs per frame: the counter itself, and the exact per-frame counts of every method, pinned (issue 16, part 2)."""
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


# Exact per-frame counts, pinned: one host sync more or less (an added `.item()`, `bool(t)`, `nonzero`,
# boolean-mask index, ... anywhere in a frame) fails the method's case. Built-in Cornell box, 16x16,
# max_depth 8, seed 0, one Embree thread; frame 0 (no history) and frame 1 (temporal reuse on), so the
# code paths with and without history are both covered; the glossy box adds the microfacet BSDFs'
# checks and the glossy rc-vertex cases of the shifts. The counts depend on the scene's content
# (a pass skips a compaction when no lane needs it, paths end at different bounces), so they are
# measured, not derived: `python scripts/count_syncs.py --methods pt restir_di restcv_di restir_pt
# decoupled stcv restcv const_ratio [--variant glossy] --frames 1` (frame 0) and `--frames 2` (frame 1),
# the same settings as `_frames`; on the CPU they are deterministic (two renderers give the same counts,
# `test_sync_counts_are_deterministic`). After a change that adds or removes syncs on purpose, re-measure
# and update the table (the failure message prints the frame's counts by kind).
# History of the diffuse frame-1 totals: before the bounce engine pt 45, restir_pt 220, restcv 244; with
# it 16, 111, 135; after the DI reuse passes and restir_pt's shifts learned to skip empty samples (a
# `nonzero` of W > 0 per pass: DI spatial on veach-ajar 50.6 -> 24.0 ms on the CPU, where a sync is
# free) 16, 149, 167; after the one reuse-pass driver (integrators/passes.py: the CV merge drops a
# non-finite pair by adding -0.0 instead of five boolean-mask indexes per neighbour slot) 16, 149, 152; with the
# footprint rc rule as the default (the shifts replay where the roughness rule skipped the pass on the all-diffuse
# box, and its replayed vertices shade and trace) 16, 161, 164; with one shift batch per spatial round (every
# slot's pairs, both directions) and per temporal pass, and DI's cross evaluations likewise, 16, 89, 98 (and
# Embree batches 68 -> 32); with the reservoirs' row updates compacting once for all their fields (one `nonzero`
# instead of a boolean-mask index per field) 16, 74, 83; with the small spatial radius (3 px path reuse, 5 px DI: more pairs pass, so the shifts replay
# more vertices, each its own batch) 16, 76, 85; with the Sampler's (seed, frame) prefix folded on host integers
# (two `int()` reads of a 0-d tensor fewer per Sampler) 14, 72, 81.
# (variant, method): ((syncs, embree batches) of frame 0, (syncs, embree batches) of frame 1)
PINNED = {
    ("diffuse", "pt"): ((14, 15), (14, 15)),
    ("diffuse", "restir_di"): ((24, 4), (32, 6)),
    ("diffuse", "restcv_di"): ((28, 4), (40, 6)),
    ("diffuse", "restir_pt"): ((51, 25), (72, 34)),
    ("diffuse", "decoupled"): ((56, 25), (81, 34)),
    ("diffuse", "stcv"): ((55, 25), (80, 34)),
    ("diffuse", "restcv"): ((56, 25), (81, 34)),
    ("diffuse", "const_ratio"): ((56, 25), (81, 34)),
    ("glossy", "pt"): ((72, 15), (63, 13)),
    ("glossy", "restir_di"): ((47, 4), (61, 6)),
    ("glossy", "restcv_di"): ((54, 4), (78, 6)),
    ("glossy", "restir_pt"): ((163, 25), (234, 35)),
    ("glossy", "decoupled"): ((174, 25), (255, 35)),
    ("glossy", "stcv"): ((173, 25), (254, 35)),
    ("glossy", "restcv"): ((174, 25), (255, 35)),
    ("glossy", "const_ratio"): ((174, 25), (255, 35)),
}


@pytest.mark.parametrize("variant,method", sorted(PINNED), ids=[f"{v}-{m}" for v, m in sorted(PINNED)])
def test_frame_sync_count_pinned(variant, method):
    """Frames 0 and 1 make exactly the pinned number of host syncs and Embree batches (see above)."""
    frames = _frames(method, variant, count_syncs=True)
    for f, (frame, (syncs, batches)) in enumerate(zip(frames, PINNED[variant, method])):
        s = frame.stats["syncs"]
        where = f"{variant} {method} frame {f}"
        assert s["total"] == syncs, f"{where}: {s['total']} host syncs, pinned {syncs}: {s}"
        assert s["embree_batches"] == batches, f"{where}: {s['embree_batches']} Embree batches, pinned {batches}: {s}"
    s = frames[-1].stats["syncs"]
    if (variant, method) == ("diffuse", "pt"):   # one nonzero per vertex (the engine) + one for the AOVs, no mask indexing
        assert s.get("nonzero", 0) == DEPTH + 1 and s.get("index(bool)", 0) == 0, s


def test_sync_counts_are_deterministic():
    """Two renderers of the same sequence count the same syncs by kind in every frame (the pins above
    rely on it): glossy restcv, the case with the most syncs, over three frames."""
    a, b = (_frames("restcv", "glossy", n=3, count_syncs=True) for _ in range(2))
    assert [f.stats["syncs"] for f in a] == [f.stats["syncs"] for f in b]
