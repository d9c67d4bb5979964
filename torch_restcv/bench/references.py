"""Converged references for the bench, cached on disk under a hash of scene + settings.

A cached reference is ``<cache_dir>/<key>.exr`` (``color`` + ``variance`` layers) with
``<key>.json`` beside it (what was rendered, how long it took). The key hashes everything that
changes the image: the scene (a built-in's dict, or the scene file's bytes, its folder's file
names and sizes and its substitution parameters), width, height, max_depth, spp, seed, jitter, Russian roulette settings and
the source (``ours``: ``trc.render_reference``; ``mitsuba``: a Mitsuba render). Files are written
atomically, so an interrupted run leaves no half-written reference for the next one to trust.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

__all__ = ["default_cache_dir", "reference_key", "ReferenceCache"]

CACHE_VERSION = 1  # bump when the reference renderer changes what it produces


def default_cache_dir() -> Path:
    """``$TORCH_RESTCV_REFCACHE``, else ``$XDG_CACHE_HOME/torch_restcv/references`` (``~/.cache/...``)."""
    env = os.environ.get("TORCH_RESTCV_REFCACHE")
    if env:
        return Path(env).expanduser()
    root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")).expanduser()
    return root / "torch_restcv" / "references"


def _scene_identity(scene: str, scene_file: Path | None, scene_params: dict) -> dict:
    """What names a scene's content: a built-in's full dict, or a file's bytes plus its folder's listing.

    For a file scene the folder's files (meshes, textures) enter by relative name and size, not by
    content (hashing a 600k-triangle scene's meshes on every run would cost more than it saves):
    an edited mesh of the same size would go unnoticed, which ``reference.cache: false`` works around.
    """
    if scene_file is None:
        from ..scene.builtin import cornell_box_dict

        parts = scene.split(":")
        d = cornell_box_dict(parts[2] if len(parts) > 2 else "diffuse")
        digest = hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()
        return {"scene": scene, "dict_sha256": digest, "params": scene_params}
    scene_file = Path(scene_file)
    h = hashlib.sha256(scene_file.read_bytes())
    root = scene_file.parent
    for i, f in enumerate(sorted(root.rglob("*"))):
        if i >= 20000:
            break
        if f.is_file() and f != scene_file:
            h.update(f"{f.relative_to(root)}:{f.stat().st_size};".encode())
    return {"scene_sha256": h.hexdigest(), "params": scene_params}


def reference_key(scene: str, scene_file: Path | None, scene_params: dict, settings: dict[str, Any]) -> str:
    """Hex digest naming a reference: the scene's identity plus every setting that changes the image."""
    ident = {"v": CACHE_VERSION, **_scene_identity(scene, scene_file, scene_params), **settings}
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:24]


class ReferenceCache:
    """Get-or-render references; counts hits and misses (the bench reports them)."""

    def __init__(self, cache_dir: str | Path | None = None, enabled: bool = True):
        self.dir = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
        self.enabled = enabled
        self.hits = 0
        self.misses = 0

    def get(self, key: str, render: Callable[[], tuple[torch.Tensor, torch.Tensor | None, dict]], meta: dict
            ) -> tuple[torch.Tensor, dict]:
        """The cached (H, W, 3) reference named ``key``, else ``render()`` -> (color, variance, info), stored.

        Returns:
            (color (H, W, 3) float32 CPU tensor, record dict with ``cached`` True/False).
        """
        from ..io import atomic_write, read_exr, write_exr

        exr, js = self.dir / f"{key}.exr", self.dir / f"{key}.json"
        if self.enabled and exr.is_file() and js.is_file():
            try:
                color = read_exr(exr)["color"]
                record = json.loads(js.read_text())
                self.hits += 1
                return torch.as_tensor(np.asarray(color, dtype=np.float32)), {**record, "cached": True, "path": str(exr)}
            except Exception:  # noqa: BLE001 - an unreadable cache entry is re-rendered, not fatal
                pass
        self.misses += 1
        t0 = time.perf_counter()
        color, variance, info = render()
        seconds = time.perf_counter() - t0
        layers = {"color": color.detach().float().cpu()}
        if variance is not None:
            layers["variance"] = variance.detach().float().cpu()
        write_exr(exr, layers)
        record = {**meta, **info, "key": key, "seconds": seconds, "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
        text = json.dumps(record, indent=2, default=str)
        atomic_write(js, lambda tmp: Path(tmp).write_text(text))
        return layers["color"], {**record, "cached": False, "path": str(exr)}
