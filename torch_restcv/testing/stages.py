"""Fresh compiled stages for a test: the stages' backend set, the process-wide compiled stages dropped and dynamo
reset (its per-function recompile limit counts every graph the process traced), all undone by ``monkeypatch``."""
from __future__ import annotations

import torch

from torch_restcv.integrators import compiled, lane_split


def fresh_stages(monkeypatch, backend=None) -> None:
    """New compiled stages for the rest of the test; ``backend`` (a torch.compile backend) replaces
    :data:`compiled.BACKEND` where given."""
    if backend is not None:
        monkeypatch.setattr(compiled, "BACKEND", backend)
    monkeypatch.setattr(compiled, "_COMPILED", {})
    torch._dynamo.reset()


def trace_only(monkeypatch) -> None:
    """Fresh stages traced and lane-split, run op by op (:func:`~torch_restcv.integrators.lane_split.split_eager`):
    dynamo's capture and the pass on the real graphs, without inductor's C++ code generation."""
    fresh_stages(monkeypatch, lane_split.split_eager)
