"""The benchmark suite: ``torch-restcv bench CONFIG`` (configs/bench/*.yaml).

For each scene x method x setting it renders a warm-up and then a measured sequence and records,
per frame, the wall time of each stage and in total, rays traced, the share of time inside Embree,
peak memory and the error against a converged, cached reference (relMSE, MSE, HDR-FLIP, PSNR,
optionally SSIM). From these it builds the equal-time comparison (each reuse method's error
against the error ``pt`` reaches in the same time), runs Mitsuba 3's path tracer on the same scene
as an external baseline, and sweeps frame time against resolution, triangle count and emitter
count (log-log slopes). With a ``denoise`` section every measured frame is also denoised (OIDN, and a
small torch CNN trained on other camera poses and seeds of the same scene) and the equal-time table is
repeated on the denoised error. Outputs: ``results.json``, CSV, markdown and PNG plots / image strips.

    from torch_restcv.bench import run_bench
    results = run_bench("configs/bench/quick.yaml", out_dir="out/bench/quick")

Modules: ``config`` (the YAML schema), ``measure`` (one series: timings, memory, errors),
``references`` (the on-disk reference cache), ``mitsuba`` (the external baseline), ``run``
(entries, Mitsuba rows, scaling sweeps), ``denoised`` (denoised error at equal time), ``report`` (files).

``config`` imports no torch: ``torch-restcv bench`` validates the file first and reports a bad one
in a fraction of a second. ``run_bench`` is imported on first use (PEP 562), with torch.
"""
from pathlib import Path as _Path

from .config import BenchConfig, load_bench_config

__all__ = ["BenchConfig", "load_bench_config", "run_bench", "QUICK_CONFIG"]

QUICK_CONFIG = _Path(__file__).resolve().parents[2] / "configs" / "bench" / "quick.yaml"
"""The ``--quick`` preset used when ``torch-restcv bench --quick`` is given no CONFIG."""


def __getattr__(name: str):
    if name == "run_bench":
        from .run import run_bench

        return run_bench
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
