"""Sequence runners of the unbiasedness tests: the last frames of independent frame sequences of a
reuse method, to compare against a converged ``pt`` reference (torch_restcv.testing.cache.reference).

Three ways to get independent sequences, kept apart because the tests were calibrated with each:
:func:`last_frames` renders them as the replicas of one render (``RenderConfig.replicas``: no reuse
across replicas, tests/test_replicas.py) or a single sequence; :func:`reseeded_last_frames` reseeds
and resets one Renderer per sequence; :func:`fresh_last_frames` builds one Renderer per seed.
:func:`small_config` is the configuration they share. Images are (n, H, W, 3) float64 numpy; every
runner asserts that the last frame counted no non-finite value.
"""
from __future__ import annotations

import numpy as np

__all__ = ["small_config", "last_frames", "reseeded_last_frames", "fresh_last_frames"]


def small_config(method: str, res: int, **kw):
    """``RenderConfig`` of a ``res`` x ``res`` test image: no AOVs, one thread, ``negative: keep`` (the raw
    estimate; the default clamp is biased by design, docs/negative-pixels.md); ``kw`` adds or overrides
    fields (``width`` / ``height`` too)."""
    import torch_restcv as trc

    return trc.RenderConfig(**{"method": method, "width": res, "height": res, "aovs": [], "threads": 1,
                               "negative": "keep", **kw})


def _finite(fr) -> None:
    assert all(v == 0 for v in fr.stats["nonfinite"].values()), fr.stats["nonfinite"]


def last_frames(scene, cfg, frames: int, animation=None, cameras=None):
    """Render ``frames`` frames of one Renderer (``cfg.replicas`` independent sequences side by side), with
    ``cameras[f]`` set before frame f where given: ``(colour (replicas, H, W, 3) float64, renderer, last
    Frame)`` (the renderer for its state, the frame for its stats)."""
    import torch_restcv as trc

    r = trc.Renderer(scene, cfg, animation=animation)
    for f in range(frames):
        if cameras is not None:
            r.set_camera(cameras[f])
        fr = r.render_frame()
    _finite(fr)
    return fr.color.numpy().astype(np.float64), r, fr


def reseeded_last_frames(scene, cfg, nseq: int, frames: int, seed0: int) -> np.ndarray:
    """(nseq, H, W, 3) last frames of ``nseq`` sequences of one Renderer, reseeded (``seed0 + s``) and
    reset before each."""
    import torch_restcv as trc

    r = trc.Renderer(scene, cfg)
    out = []
    for s in range(nseq):
        r.cfg.seed = seed0 + s
        r.reset()
        for _ in range(frames):
            fr = r.render_frame()
        _finite(fr)
        out.append(fr.color.numpy().astype(np.float64))
    return np.stack(out)


def fresh_last_frames(scene, cfgs, frames: int, animation=None) -> np.ndarray:
    """(n, H, W, 3) last frames of one sequence of a new Renderer per configuration of ``cfgs`` (n of
    them, e.g. one per seed)."""
    import torch_restcv as trc

    out = []
    for cfg in cfgs:
        r = trc.Renderer(scene, cfg, animation=animation)
        for _ in range(frames):
            fr = r.render_frame()
        _finite(fr)
        out.append(fr.color.numpy().astype(np.float64))
    return np.stack(out)
