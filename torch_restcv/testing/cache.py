"""Renders shared by every test of one run: :func:`run_once` evaluates an expensive computation once
per test run (across pytest-xdist workers) and :func:`reference` is the converged ``pt`` reference
rendered through it.

The statistical tests compare against converged ``pt`` references that take 5-15 s each, and the
same reference (scene, camera, settings) is needed by several modules, which pytest-xdist spreads
over workers. The first worker to need one renders it under a file lock, the others load it. The
folder (:func:`run_folder`) lives only for the run (``tests/conftest.py`` removes it at the end), so
a reference can never be stale against the code under test. Outside pytest (no
``$PYTEST_XDIST_TESTRUNUID``) the folder is per process.
"""
from __future__ import annotations

import os
import time
import types
from pathlib import Path

import numpy as np
import torch

__all__ = ["run_folder", "run_once", "reference", "reference_arrays"]


def run_folder() -> Path:
    """The folder of this test run's cached renders (in the system's temporary directory)."""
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
    """``compute()`` (a tensor or a dict of tensors) evaluated once per test run for ``key`` (a tuple whose
    first item names the computation; hashed by content: tensors, dataclasses, configs, containers)."""
    import hashlib

    from filelock import FileLock

    h = hashlib.sha256()
    _digest(key, h)
    folder = run_folder()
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
    """``trc.render_reference(scene, cfg, spp, passes)`` rendered once per test run: a namespace with
    ``color`` and ``variance`` (of the mean), (H, W, 3) float32 tensors."""
    import torch_restcv as trc

    def render():
        ref = trc.render_reference(scene, cfg, spp=spp, passes=passes)
        return {"color": ref.color, "variance": ref.variance}

    data = run_once(("render_reference", scene, cfg, spp, passes), render)
    return types.SimpleNamespace(color=data["color"], variance=data["variance"])


def reference_arrays(scene, cfg, spp: int, passes: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reference` as float64 numpy: (mean (H, W, 3), variance of the mean (H, W, 3))."""
    ref = reference(scene, cfg, spp=spp, passes=passes)
    return ref.color.numpy().astype(np.float64), ref.variance.numpy().astype(np.float64)
