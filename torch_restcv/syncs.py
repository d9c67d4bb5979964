"""Counting the torch ops that force a device -> host synchronisation.

On a GPU every op below makes the host wait for the device (its result's size or value is needed
on the host), so a frame's count of them, beside its count of Embree ray batches (which sync by
nature), says how far the frame is from "one host round trip per ray batch". On the CPU they cost
no wait, but the same count shows where a fixed-shape stage could replace a compaction.

    with SyncCounter() as sc:
        renderer.render_frame()
    sc.counts        # {"nonzero": 9, "item": 3, "index(bool)": 1, ...}

``RenderConfig.count_syncs`` does this per frame and puts the counts in ``frame.stats["syncs"]``.
The counter is a :class:`~torch.utils._python_dispatch.TorchDispatchMode`: while it is active every
op pays a Python call (slow, for profiling); when it is not, nothing is installed and nothing is paid.
"""
from __future__ import annotations

from collections import Counter

import torch
from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["SyncCounter"]

_aten = torch.ops.aten

# Ops whose output shape or value is data-dependent: the host reads the device.
_SYNC_OPS = {
    _aten.nonzero: "nonzero",
    _aten._local_scalar_dense: "item",           # .item(), int(t), float(t), bool(t), if t:
    _aten.masked_select: "masked_select",
    _aten.unique_dim: "unique",
    _aten._unique: "unique",
    _aten._unique2: "unique",
    _aten.unique_consecutive: "unique",
    _aten.unique_dim_consecutive: "unique",
    _aten.repeat_interleave: "repeat_interleave",
    _aten.bincount: "bincount",
}
_INDEX_OPS = (_aten.index, _aten.index_put, _aten.index_put_, _aten._index_put_impl_)


def _has_bool_index(args) -> bool:
    idx = args[1] if len(args) > 1 else None
    return isinstance(idx, (list, tuple)) and any(
        isinstance(t, torch.Tensor) and t.dtype in (torch.bool, torch.uint8) for t in idx)


class SyncCounter(TorchDispatchMode):
    """Context manager counting host-syncing ops by kind (``counts``) and in all (``total``).

    Counted: ``nonzero``, ``item`` (``_local_scalar_dense``: ``.item()``, ``int()``, ``bool()``),
    ``unique`` (all variants), ``masked_select``, ``index(bool)`` (boolean-mask indexing and
    assignment), ``repeat_interleave`` (without ``output_size``) and ``bincount``.
    """

    def __init__(self):
        super().__init__()
        self.counts: Counter[str] = Counter()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        """Counts by kind plus ``total``."""
        return {**dict(self.counts), "total": self.total}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        packet = func._overloadpacket
        name = _SYNC_OPS.get(packet)
        if name is not None:
            if not (packet is _aten.repeat_interleave and kwargs.get("output_size") is not None):
                self.counts[name] += 1
        elif packet in _INDEX_OPS and _has_bool_index(args):
            self.counts["index(bool)"] += 1
        return func(*args, **kwargs)
