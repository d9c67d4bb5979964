import os
import time
from pathlib import Path

import numpy as np
import pytest
import torch

# One torch thread: the test images are small (torch would not split them) and OpenMP spin-waiting
# makes two busy threads very slow when another process shares the 2 cores.
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
SHARED_SCENES = REPO.parent / "shared" / "scenes"
DATA = REPO / "tests" / "data"


# The shared third-party scenes lie beside the repository (../shared/scenes), not in it: a clone without
# them skips the tests that need them, unless $TORCH_RESTCV_REQUIRE_SHARED_SCENES is set (.ci/run sets
# it), where a missing scene fails the test instead, so that a CI run cannot turn green by skipping.
REQUIRE_SHARED_SCENES = os.environ.get("TORCH_RESTCV_REQUIRE_SHARED_SCENES", "") not in ("", "0")


def missing_shared(what: str) -> None:
    """Skip the calling test for the missing shared scene(s) ``what``, or fail it where they are required."""
    msg = f"{what} not available at {SHARED_SCENES}"
    if REQUIRE_SHARED_SCENES:
        pytest.fail(f"{msg}, and TORCH_RESTCV_REQUIRE_SHARED_SCENES is set", pytrace=False)
    pytest.skip(msg)


def shared_scene(rel: str) -> Path:
    """Path of the shared scene file ``rel``; skips (or fails, see above) the test where it is missing."""
    p = SHARED_SCENES / rel
    if not p.exists():
        missing_shared(f"shared scene {rel}")
    return p


@pytest.fixture(params=["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def device(request):
    return torch.device(request.param)


# ---- References shared by every test of one run -----------------------------------------------------
# The statistical tests compare against converged ``pt`` references that take 5-15 s each, and the
# same reference (scene, camera, settings) is needed by several modules, which pytest-xdist spreads
# over workers. ``reference`` renders each one once per test run: the first worker to need it renders
# it under a file lock, the others load it. The folder lives only for the run (the controller removes
# it at the end), so a reference can never be stale against the code under test.
def _run_folder() -> Path:
    import tempfile

    uid = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
    return Path(tempfile.gettempdir()) / f"torch_restcv_test_refs_{uid}"


def _digest(obj, h) -> None:
    """Feed everything that determines a render (tensors by content) into the hash ``h``."""
    import dataclasses

    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(type(obj).__name__.encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _digest(getattr(obj, f.name), h)
    elif isinstance(obj, dict):
        for k in sorted(obj, key=str):
            h.update(repr(k).encode())
            _digest(obj[k], h)
    elif isinstance(obj, (list, tuple)):
        h.update(f"L{len(obj)}".encode())
        for v in obj:
            _digest(v, h)
    elif hasattr(obj, "model_dump_json"):
        h.update(obj.model_dump_json().encode())
    else:
        h.update(repr(obj).encode())


def run_once(key, compute):
    """``compute()`` (a tensor or a dict of tensors) evaluated once per test run for ``key`` (hashed by content)."""
    import hashlib

    from filelock import FileLock

    h = hashlib.sha256()
    _digest(key, h)
    folder = _run_folder()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{h.hexdigest()[:24]}.pt"
    with FileLock(str(path) + ".lock"):
        if not path.exists():
            t0 = time.perf_counter()
            tmp = path.with_suffix(".tmp")
            torch.save(compute(), tmp)
            os.replace(tmp, path)
            _log(f"computed {path.stem} {key[0]} {time.perf_counter() - t0:.1f} s")
        else:
            _log(f"loaded   {path.stem} {key[0]}")
        return torch.load(path)


def _log(line: str) -> None:
    """``$TORCH_RESTCV_TEST_RUNLOG``: a line per ``run_once`` (what was computed, what was reused)."""
    log = os.environ.get("TORCH_RESTCV_TEST_RUNLOG")
    if log:
        with open(log, "a") as f:
            f.write(line + "\n")


def reference(scene, cfg, spp: int, passes: int = 16):
    """``trc.render_reference(scene, cfg, spp, passes)`` rendered once per test run: (color, variance)."""
    import types

    import torch_restcv as trc

    def render():
        ref = trc.render_reference(scene, cfg, spp=spp, passes=passes)
        return {"color": ref.color, "variance": ref.variance}

    data = run_once(("render_reference", scene, cfg, spp, passes), render)
    return types.SimpleNamespace(color=data["color"], variance=data["variance"])


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput"):      # the controller (or a run without xdist) cleans up
        import shutil

        shutil.rmtree(_run_folder(), ignore_errors=True)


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


def mitsuba_passes(mi, scene, passes: int, spp: int, max_depth: int | None = None):
    """Mean and variance of the mean (H, W, 3) float64 of ``passes`` independent Mitsuba 3 renders
    (seeds 0 .. passes - 1) of ``scene`` (a loaded Mitsuba scene or a file path), with the scene's own
    integrator or a ``path`` integrator of ``max_depth``."""
    if not hasattr(scene, "sensors"):
        scene = mi.load_file(str(scene))
    kw = {} if max_depth is None else {"integrator": mi.load_dict({"type": "path", "max_depth": int(max_depth)})}
    imgs = np.stack([np.array(mi.render(scene, spp=spp, seed=s, **kw), dtype=np.float64)[..., :3]
                     for s in range(passes)])
    return imgs.mean(0), imgs.var(0, ddof=1) / passes
