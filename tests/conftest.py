import os
from pathlib import Path

import pytest
import torch

# One torch thread: the test images are small (torch would not split them) and OpenMP spin-waiting
# makes two busy threads very slow when another process shares the 2 cores.
torch.set_num_threads(1)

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
