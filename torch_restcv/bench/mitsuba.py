"""The external baseline: Mitsuba 3's ``path`` integrator on the same scene, resolution, spp and max_depth.

``llvm_ad_rgb`` is used where it loads (it needs Debian's ``libllvm19``), else ``scalar_rgb``; the
variant is recorded beside every time. File scenes load with ``mi.load_file(path, resx, resy, spp)``;
built-in scenes with ``mi.load_dict`` of :func:`~torch_restcv.scene.builtin.cornell_box_dict` (its
``to_world`` lists become ``mi.ScalarTransform4f``). The first render of a scene (LLVM JIT
compilation, kernel caches) is not timed; each timed render forces evaluation of the image.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["mitsuba_variant", "to_mitsuba_dict", "load_mitsuba_scene", "MitsubaBaseline", "mitsuba_sensor", "MitsubaReference"]

_VARIANTS = ("llvm_ad_rgb", "scalar_rgb")


def mitsuba_variant(requested: str | None = None):
    """Import Mitsuba and set the first variant that loads: ``(mi, variant)``; raises RuntimeError (why) if none."""
    try:
        import mitsuba as mi
    except ImportError as e:
        raise RuntimeError(f"mitsuba is not installed ({e})") from None
    errors = []
    for v in ([requested] if requested else _VARIANTS):
        if v.startswith("llvm") and not _llvm_renders(v):
            errors.append(f"{v}: a probe render failed in a subprocess (Dr.Jit needs libLLVM >= 19; Debian: libllvm19)")
            continue
        try:
            mi.set_variant(v)
            return mi, v
        except Exception as e:  # noqa: BLE001 - any failure to load a variant means: try the next
            errors.append(f"{v}: {e}")
    raise RuntimeError("no usable Mitsuba variant (" + "; ".join(errors) + ")")


_LLVM_OK: dict[str, bool] = {}


def _llvm_renders(variant: str) -> bool:
    """Whether ``variant`` renders a tiny scene, probed once per process in a subprocess.

    Setting an LLVM variant succeeds with any libLLVM on the library path, but Dr.Jit's JIT aborts the
    whole process at the first kernel with an older libLLVM (Debian 12 ships 14/15 by default); a
    subprocess turns that abort into a clean fallback to ``scalar_rgb``.
    """
    if variant not in _LLVM_OK:
        import subprocess
        import sys

        probe = (f"import mitsuba as mi; mi.set_variant({variant!r}); "
                 "img = mi.render(mi.load_dict(mi.cornell_box()), spp=1); print(float(mi.TensorXf(img).numpy().mean()))")
        try:
            r = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=300)
            _LLVM_OK[variant] = r.returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            _LLVM_OK[variant] = False
    return _LLVM_OK[variant]


def to_mitsuba_dict(d: Any, mi) -> Any:
    """Recursively turn every ``to_world`` nested 4x4 list of a scene dict into ``mi.ScalarTransform4f``."""
    if isinstance(d, dict):
        return {k: (mi.ScalarTransform4f(v) if k == "to_world" and isinstance(v, list) else to_mitsuba_dict(v, mi))
                for k, v in d.items()}
    return d


def load_mitsuba_scene(mi, scene: str, scene_file: Path | None, scene_params: dict, width: int, height: int,
                       spp: int, max_depth: int):
    """A Mitsuba scene for a bench entry: ``builtin:cornell_box[:variant]`` or an XML file."""
    if scene_file is None:
        from ..scene.builtin import cornell_box_dict

        parts = scene.split(":")
        variant = parts[2] if len(parts) > 2 else "diffuse"
        return mi.load_dict(to_mitsuba_dict(cornell_box_dict(variant, width, height, max_depth), mi))
    if Path(scene_file).suffix.lower() != ".xml":
        raise RuntimeError(f"{scene_file}: Mitsuba loads XML scenes only")
    params = {k: v for k, v in scene_params.items() if k not in ("resx", "resy", "spp")}
    return mi.load_file(str(scene_file), resx=width, resy=height, spp=spp, **params)


class MitsubaBaseline:
    """Times Mitsuba renders of one scene; keeps the loaded scene per spp (the film's sampler holds spp)."""

    def __init__(self, mi, variant: str, scene: str, scene_file: Path | None, scene_params: dict,
                 width: int, height: int, max_depth: int):
        self.mi, self.variant = mi, variant
        self.args = (scene, scene_file, scene_params, width, height)
        self.max_depth = max_depth
        self.integrator = mi.load_dict({"type": "path", "max_depth": int(max_depth)})
        self._scenes: dict[int, Any] = {}

    def _scene(self, spp: int):
        if spp not in self._scenes:
            scene, scene_file, params, w, h = self.args
            self._scenes[spp] = load_mitsuba_scene(self.mi, scene, scene_file, params, w, h, spp, self.max_depth)
        return self._scenes[spp]

    def render(self, spp: int, seed: int) -> tuple[np.ndarray, float]:
        """One render: ((H, W, 3) float32 linear RGB, seconds including forcing the result)."""
        ms = self._scene(spp)
        t0 = time.perf_counter()
        img = self.mi.render(ms, integrator=self.integrator, spp=int(spp), seed=int(seed))
        arr = np.array(img, dtype=np.float32)  # forces evaluation (LLVM: the kernel runs here)
        dt = time.perf_counter() - t0
        return arr[..., :3], dt

    def timed(self, spp: int, repeats: int, seed0: int = 1) -> tuple[list[np.ndarray], list[float]]:
        """One untimed warm-up render, then ``repeats`` timed ones with seeds seed0, seed0 + 1, ..."""
        self.render(spp, seed=0)
        imgs, times = [], []
        for i in range(repeats):
            a, dt = self.render(spp, seed=seed0 + i)
            imgs.append(a)
            times.append(dt)
        return imgs, times

    def reference(self, spp: int, seed: int = 1 << 20, chunk: int = 256) -> np.ndarray:
        """A converged Mitsuba image: the mean of renders of ``chunk`` spp with distinct seeds."""
        passes = max(1, -(-int(spp) // chunk))
        per = max(1, int(spp) // passes)
        acc = None
        for i in range(passes):
            a, _ = self.render(per, seed=seed + i)
            acc = a.astype(np.float64) if acc is None else acc + a
        return (acc / passes).astype(np.float32)


def mitsuba_sensor(mi, camera, width: int, height: int, spp: int):
    """A Mitsuba sensor posed like ``camera`` (a :class:`~torch_restcv.scene.scene.Camera`, Mitsuba's
    conventions): same type, ``to_world``, field of view, near clip and lens, an ``hdrfilm`` of
    width x height with a **box** pixel filter and an ``independent`` sampler of ``spp``."""
    sensor = {"type": camera.type, "to_world": mi.ScalarTransform4f(camera.to_world.double().cpu().tolist()),
              "near_clip": float(camera.near_clip),
              "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "pixel_format": "rgb",
                       "rfilter": {"type": "box"}},
              "sampler": {"type": "independent", "sample_count": int(spp)}}
    if camera.type != "orthographic":
        sensor.update(fov=float(camera.fov), fov_axis=str(camera.fov_axis))
    if camera.type == "thinlens":
        sensor.update(aperture_radius=float(camera.aperture_radius), focus_distance=float(camera.focus_distance))
    return mi.load_dict(sensor)


class MitsubaReference:
    """References rendered by Mitsuba 3's ``path`` (``reference: {kind: mitsuba}`` of a dataset).

    The scene is loaded once (a built-in's dict, the XML file with its ``scene_params`` only, or a
    dict: :meth:`from_dict`) and rendered from a sensor built from each frame's camera
    (:func:`mitsuba_sensor`), so the frame's pose (camera path) is the Mitsuba render's. The
    dataset animates cameras only; shapes stay where the file puts them in both renderers.
    """

    def __init__(self, scene: str, scene_file: Path | None, scene_params: dict, width: int, height: int,
                 max_depth: int, variant: str | None = None):
        self.mi, self.variant = mitsuba_variant(variant)
        self.width, self.height, self.max_depth = int(width), int(height), int(max_depth)
        if scene_file is None:
            self.scene = load_mitsuba_scene(self.mi, scene, None, scene_params, self.width, self.height, 1, self.max_depth)
        else:   # the file's own film / sensor are replaced per frame: pass only its scene_params
            if Path(scene_file).suffix.lower() != ".xml":
                raise RuntimeError(f"{scene_file}: Mitsuba loads XML scenes only")
            self.scene = self.mi.load_file(str(scene_file), **{k: v for k, v in scene_params.items()})
        self.integrator = self.mi.load_dict({"type": "path", "max_depth": self.max_depth})
        self._sensors: dict = {}

    @classmethod
    def from_dict(cls, scene_dict: dict, width: int, height: int, max_depth: int,
                  variant: str | None = None) -> "MitsubaReference":
        """From a Mitsuba scene dict (``to_world`` entries as nested lists or transforms), e.g.
        :func:`~torch_restcv.scene.builtin.cornell_box_dict`; its own sensor is not used."""
        self = cls.__new__(cls)
        self.mi, self.variant = mitsuba_variant(variant)
        self.width, self.height, self.max_depth = int(width), int(height), int(max_depth)
        self.scene = self.mi.load_dict(to_mitsuba_dict(scene_dict, self.mi))
        self.integrator = self.mi.load_dict({"type": "path", "max_depth": self.max_depth})
        self._sensors = {}
        return self

    @classmethod
    def for_entry(cls, entry, base_dir: str | None, width: int, height: int, max_depth: int,
                  variant: str | None = None) -> "MitsubaReference":
        """From a dataset's scene entry (``builtin:...`` or a file relative to ``base_dir``)."""
        if entry.scene.startswith("builtin:"):
            return cls(entry.scene, None, entry.scene_params, width, height, max_depth, variant)
        p = Path(entry.scene)
        if not p.is_absolute() and base_dir:
            p = Path(base_dir) / p
        return cls(entry.scene, p, entry.scene_params, width, height, max_depth, variant)

    def render(self, camera, spp: int, passes: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(mean (H, W, 3), variance of the mean (H, W, 3)) float32 of ``passes`` independent renders
        (seeds ``seed * 65536 + i``) of ``spp // passes`` samples each (at least one)."""
        passes = max(1, int(passes))
        per = max(1, int(spp) // passes)
        key = (tuple(np.asarray(camera.to_world.double().cpu()).ravel().tolist()), camera.fov, per)
        if key not in self._sensors:
            self._sensors = {key: mitsuba_sensor(self.mi, camera, self.width, self.height, per)}
        sensor = self._sensors[key]
        mean = m2 = None
        for i in range(passes):
            img = self.mi.render(self.scene, sensor=sensor, integrator=self.integrator, spp=per,
                                 seed=int(seed) * 65536 + i)
            x = np.array(img, dtype=np.float64)[..., :3]
            if mean is None:
                mean, m2 = x.copy(), np.zeros_like(x)
            else:
                d = x - mean
                mean += d / (i + 1)
                m2 += d * (x - mean)
        var = m2 / max(passes - 1, 1) / passes if passes > 1 else np.full_like(mean, np.nan)
        return mean.astype(np.float32), var.astype(np.float32)
