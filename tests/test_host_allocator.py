"""RenderConfig.host_allocator: glibc's thresholds kept so that a frame's freed buffers stay in the heap."""
import json
import platform
import subprocess
import sys

import pytest

import torch_restcv as trc
from torch_restcv import host_allocator

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Frames of the built-in Cornell box at 128x128: each frame allocates and frees its lanes' tensors (0.2-1.5 MB each),
# and with glibc's own thresholds a good part of them comes back as fresh pages that fault (250-600 faults a frame
# measured; docs/performance.md, "The host allocator").
_PATTERN = """
import json, resource, sys
import torch
import torch_restcv as trc
from torch_restcv import host_allocator
torch.set_num_threads(1)
r = trc.Renderer(trc.scenes.cornell_box(width=128, height=128),
                 trc.RenderConfig(spp=2, max_depth=6, threads=1, aovs=[], host_allocator=sys.argv[1]))
for _ in range(3):
    r.render_frame()
ru0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(6):
    r.render_frame()
ru1 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
print(json.dumps({"tuned": host_allocator.tuned(), "faults_per_frame": (ru1 - ru0) / 6}))
"""


def _run(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _PATTERN, mode], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC, reason="the tuned settings apply to glibc's malloc only")
def test_tuned_allocator_keeps_freed_buffers_in_the_heap():
    system, tuned = _run("system"), _run("tuned")
    assert system["tuned"] is False and tuned["tuned"] is True
    # Tuned, the frame's buffers come back from the heap: a frame faults a few pages at most.
    assert tuned["faults_per_frame"] < 100, (system, tuned)
    if system["faults_per_frame"] > 100:    # this glibc gives the pages back: the tuned settings are what stop it
        assert tuned["faults_per_frame"] * 5 < system["faults_per_frame"], (system, tuned)


@pytest.mark.skipif(not GLIBC, reason="the tuned settings apply to glibc's malloc only")
def test_renderer_applies_the_setting_once_per_process():
    # The default config tunes the process (the test process itself has rendered, so it is tuned);
    # host_allocator="system" in a fresh process leaves the allocator alone.
    trc.Renderer(trc.scenes.cornell_box(width=8, height=8), trc.RenderConfig())
    assert host_allocator.tuned() is True
    assert host_allocator.apply("tuned") is True   # (again: nothing more to do)
    assert _run("system")["tuned"] is False


def test_modes_are_checked_and_other_c_libraries_are_left_alone(monkeypatch):
    with pytest.raises(ValueError, match="host_allocator"):
        host_allocator.apply("jemalloc")
    with pytest.raises(trc.ConfigError, match="host_allocator: Input should be 'tuned' or 'system'"):
        trc.RenderConfig(host_allocator="jemalloc")
    monkeypatch.setitem(host_allocator._STATE, "tuned", False)
    monkeypatch.delitem(host_allocator._STATE, "libc", raising=False)   # (looked up once per process)
    calls = []
    monkeypatch.setattr(platform, "libc_ver", lambda *a, **k: calls.append(1) or ("musl", "1.2"))
    assert host_allocator.apply("tuned") is False and host_allocator.tuned() is False
    assert host_allocator.apply("tuned") is False and host_allocator.apply("system") is False
    assert len(calls) <= 1   # not looked up again by every renderer
