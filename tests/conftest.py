import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"
DATA = REPO / "tests" / "data"


def shared_scene(rel: str) -> Path:
    p = SHARED_SCENES / rel
    if not p.exists():
        pytest.skip(f"shared scene {rel} not available at {SHARED_SCENES}")
    return p


@pytest.fixture(params=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def device(request):
    return torch.device(request.param)
