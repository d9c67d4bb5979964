"""Radiance ``.hdr`` (RGBE) reader, for environment maps (Greg Ward's format, as Mitsuba's Bitmap reads it).

A file is a text header (``#?RADIANCE`` or ``#?RGBE``, ``KEY=value`` lines, a blank line), a
resolution line (``-Y H +X W``: rows top to bottom, columns left to right; the only orientation
supported here) and H scanlines of W pixels (r, g, b, e) bytes, each either flat or "new" run-length
encoded (starts with 2, 2, W >> 8, W & 255; then the 4 channels one after the other, each as runs:
a count byte c > 128 repeats the next byte c - 128 times, c <= 128 copies c literal bytes).
A pixel decodes to (r, g, b) * 2^(e - 136), and to 0 where e = 0.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import ImageIOError

__all__ = ["read_rgbe"]


def _decode_rle_row(buf: bytes, pos: int, W: int, path: Path, y: int) -> tuple[np.ndarray, int]:
    """One run-length scanline starting after its 4-byte marker: ((W, 4) uint8, new position)."""
    row = np.empty((4, W), dtype=np.uint8)
    for c in range(4):
        x = 0
        while x < W:
            if pos >= len(buf):
                raise ImageIOError(f"{path}: truncated RGBE data in scanline {y}")
            n = buf[pos]
            pos += 1
            if n > 128:
                n -= 128
                if x + n > W or pos >= len(buf):
                    raise ImageIOError(f"{path}: bad RGBE run in scanline {y}")
                row[c, x:x + n] = buf[pos]
                pos += 1
            else:
                if n == 0 or x + n > W or pos + n > len(buf):
                    raise ImageIOError(f"{path}: bad RGBE run in scanline {y}")
                row[c, x:x + n] = np.frombuffer(buf, np.uint8, n, pos)
                pos += n
            x += n
    return row.T, pos


def read_rgbe(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) float32 linear RGB of a Radiance ``.hdr`` file.

    Raises:
        ImageIOError: not an RGBE file, an unsupported orientation or truncated / corrupt data.
    """
    path = Path(path)
    buf = path.read_bytes()
    if not (buf.startswith(b"#?RADIANCE") or buf.startswith(b"#?RGBE")):
        raise ImageIOError(f"{path}: not a Radiance RGBE file (no '#?RADIANCE' / '#?RGBE' signature)")
    end = buf.find(b"\n\n")
    if end < 0:
        raise ImageIOError(f"{path}: RGBE header has no end (blank line)")
    for line in buf[:end].split(b"\n")[1:]:
        if line.startswith(b"FORMAT=") and line.strip() != b"FORMAT=32-bit_rle_rgbe":
            raise ImageIOError(f"{path}: unsupported RGBE format {line.decode(errors='replace')!r}")
    eol = buf.find(b"\n", end + 2)
    res = buf[end + 2:eol].split()
    if eol < 0 or len(res) != 4 or res[0] != b"-Y" or res[2] != b"+X":
        raise ImageIOError(f"{path}: unsupported RGBE resolution line {buf[end + 2:eol][:40]!r} (expected '-Y H +X W')")
    H, W = int(res[1]), int(res[3])
    pos = eol + 1
    out = np.empty((H, W, 4), dtype=np.uint8)
    for y in range(H):
        head = buf[pos:pos + 4]
        if 8 <= W < 32768 and len(head) == 4 and head[0] == 2 and head[1] == 2 and (head[2] << 8 | head[3]) == W:
            out[y], pos = _decode_rle_row(buf, pos + 4, W, path, y)
        else:   # flat scanline
            if pos + 4 * W > len(buf):
                raise ImageIOError(f"{path}: truncated RGBE data in scanline {y}")
            out[y] = np.frombuffer(buf, np.uint8, 4 * W, pos).reshape(W, 4)
            pos += 4 * W
    e = out[..., 3].astype(np.int32)
    scale = np.where(e > 0, np.ldexp(1.0, e - 136), 0.0)
    return (out[..., :3].astype(np.float64) * scale[..., None]).astype(np.float32)
