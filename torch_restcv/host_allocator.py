"""The host allocator's thresholds for frame-sized tensors (``RenderConfig.host_allocator``).

A frame allocates and frees the same few hundred tensors of 0.1-30 MB, frame after frame. glibc's malloc
serves a block above its mmap threshold with fresh pages from the kernel and unmaps it on free, and it gives
the top of its heap back to the kernel once more than its trim threshold lies free there. Both thresholds
adapt on their own (the mmap threshold rises to the size of a freed mapped block, the trim threshold to twice
that), but a frame's pattern of frees still defeats them: every frame page-faults a good part of its buffers
in again, and the kernel zeroes each page first. Measured (docs/performance.md, "The host allocator"): a
compiled ``restcv`` frame at 256x256 took 23,700-27,600 minor page faults and 69-103 ms of kernel time, a
compiled ``pt`` frame at 256x256 with 4 spp 6,400-14,700 faults and 20-52 ms.

``tuned`` (the default) sets three of malloc's parameters once per process with ``mallopt``:

- ``M_MMAP_THRESHOLD`` = :data:`MMAP_THRESHOLD`: blocks up to 32 MiB (glibc's largest value) come from the heap;
- ``M_TRIM_THRESHOLD`` = :data:`TRIM_THRESHOLD`: up to 1 GiB of free memory is kept at the top of the heap;
- ``M_TOP_PAD`` = :data:`TOP_PAD`: the heap grows by 64 MiB more than it is asked for.

Freed buffers then stay in the heap and the next frame reuses them (a few hundred faults a frame). The
price: the process keeps the heap of its largest frame until it exits (its resident size does not shrink
between frames or renders). Setting a parameter also turns off glibc's own adaptation of the thresholds,
which is why all three are set together (the trim threshold alone, with the mmap threshold then fixed at its
128 KiB default, made frames 2x slower). ``system`` leaves the allocator as the process has it. Elsewhere
than glibc (macOS, Windows, musl) nothing is changed. The settings are process-wide and stay once made; an
application that manages its allocator itself (jemalloc, tcmalloc through ``LD_PRELOAD``) sets ``system``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import platform

__all__ = ["MODES", "apply", "tuned"]

#: The values of ``RenderConfig.host_allocator``.
MODES = ("tuned", "system")

# mallopt's parameter numbers (glibc <malloc.h>).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
#: Blocks up to this size come from the heap (glibc's maximum: 4 Mi x sizeof(long) on 64-bit systems).
MMAP_THRESHOLD = 32 << 20
#: Free memory kept at the top of the heap (mallopt takes a C int: below 2^31).
TRIM_THRESHOLD = 1 << 30
#: Extra bytes the heap grows by when it grows.
TOP_PAD = 64 << 20

_STATE: dict = {"tuned": False}   # and "libc": the C library once looked up (_libc)


def tuned() -> bool:
    """Whether this process's allocator carries the ``tuned`` settings (set by :func:`apply`)."""
    return _STATE["tuned"]


def _libc():
    """The C library when it is glibc (``mallopt`` with the parameters above), else None; looked up once per
    process (``platform.libc_ver`` reads the interpreter's binary, and every renderer asks)."""
    if "libc" not in _STATE:
        libc = None
        if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            except OSError:
                libc = None
        _STATE["libc"] = libc if libc is not None and hasattr(libc, "mallopt") else None
    return _STATE["libc"]


def apply(mode: str = "tuned") -> bool:
    """Set the allocator for ``mode`` (:data:`MODES`) once per process; True when the ``tuned`` settings are in
    force after the call (False for ``system`` or where the C library is not glibc, changing nothing)."""
    if mode not in MODES:
        raise ValueError(f"host_allocator must be one of {MODES}, got {mode!r}")
    if mode == "system" or _STATE["tuned"]:
        return _STATE["tuned"]
    libc = _libc()
    if libc is None:
        return False
    ok = True
    for param, value in ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD),
                         (_M_TOP_PAD, TOP_PAD)):
        ok = bool(libc.mallopt(ctypes.c_int(param), ctypes.c_int(value))) and ok   # 1 on success
    _STATE["tuned"] = ok
    return ok
