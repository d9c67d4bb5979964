"""Fixtures and pytest hooks only. The tests' shared helpers live in :mod:`torch_restcv.testing`
(cache: references rendered once per run; checkout: the shared scenes; mitsuba_ref, scenes,
sequences, stats, bsdf_checks, restir_pt_runs, shift_checks), and no test module imports another
(tests/test_imports.py checks it)."""
import pytest
import torch

from torch_restcv.testing.cache import run_folder

# One torch thread: the test images are small (torch would not split them) and OpenMP spin-waiting
# makes two busy threads very slow when another process shares the 2 cores.
torch.set_num_threads(1)


@pytest.fixture(params=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def device(request):
    return torch.device(request.param)


def pytest_unconfigure(config):
    """The controller (or a run without xdist) removes the run's cached references (torch_restcv.testing.cache)."""
    if not hasattr(config, "workerinput"):
        import shutil

        shutil.rmtree(run_folder(), ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """Long statistical tests (``slow``) first, so that no worker is left running a long test alone at
    the end (longest-first scheduling; pytest-xdist's ``worksteal`` mode, set in pyproject.toml, lets an
    idle worker take queued tests from a busy one, which ``load`` mode's contiguous chunks would not)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="module")
def mi():
    """Mitsuba 3 in its ``scalar_rgb`` variant (the independent reference of the tests; skipped where
    mitsuba is not installed); the previous variant is restored after the module."""
    mi = pytest.importorskip("mitsuba")
    prev = mi.variant()
    mi.set_variant("scalar_rgb")
    yield mi
    if prev is not None:
        mi.set_variant(prev)


@pytest.fixture(scope="module")
def boxes():
    """The Cornell boxes of a module's ReSTIR PT tests, built on first use (torch_restcv.testing.restir_pt_runs.box_of)."""
    return {}
