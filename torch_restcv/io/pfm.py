"""Portable float map (``.pfm``) reader, as Mitsuba 3's ``Bitmap`` reads it.

A file is a text header of three whitespace-separated tokens after the magic, then raw float32 samples:

    PF | Pf        colour (3 channels, RGB) | greyscale (1 channel)
    W H            width and height in pixels
    s              scale and byte order: s < 0 little-endian, s > 0 big-endian

followed by exactly one whitespace byte and H rows of W pixels (C float32 each), the *bottom* row
first. Mitsuba multiplies the samples by |s| (the format leaves that to the reader); we do the same
so that a file reads identically in both. Rows are returned top to bottom (row 0 is the top of the
image, Mitsuba's ``v = 0``).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import ImageIOError

__all__ = ["read_pfm"]

_WHITESPACE = b" \t\r\n"


def _token(buf: bytes, pos: int) -> tuple[bytes, int]:
    """The next whitespace-delimited token from ``pos``: ``(token, position just after it)``."""
    while pos < len(buf) and buf[pos] in _WHITESPACE:
        pos += 1
    end = pos
    while end < len(buf) and buf[end] not in _WHITESPACE:
        end += 1
    return buf[pos:end], end


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """(H, W, C) float32 samples of a PFM file, C = 3 (``PF``) or 1 (``Pf``), rows top to bottom.

    Raises:
        ImageIOError: not a PFM file, a malformed header (size, scale) or fewer samples than it
            announces; the message names the file.
    """
    path = Path(path)
    buf = path.read_bytes()
    if len(buf) < 3 or buf[:2] not in (b"PF", b"Pf") or buf[2] not in _WHITESPACE:
        raise ImageIOError(f"{path}: not a PFM file (expected the magic 'PF' or 'Pf', got {buf[:2]!r})")
    channels = 3 if buf[:2] == b"PF" else 1
    w, pos = _token(buf, 2)
    h, pos = _token(buf, pos)
    s, pos = _token(buf, pos)
    try:
        W, H, scale = int(w), int(h), float(s)
    except ValueError:
        raise ImageIOError(f"{path}: malformed PFM header (expected 'width height scale', got "
                           f"{b' '.join((w, h, s))[:60]!r})") from None
    if W <= 0 or H <= 0:
        raise ImageIOError(f"{path}: PFM size must be positive, got {W} x {H}")
    if not np.isfinite(scale) or scale == 0.0:
        raise ImageIOError(f"{path}: PFM scale must be a finite non-zero number (its sign is the byte order), got {s!r}")
    if pos >= len(buf) or buf[pos] not in _WHITESPACE:
        raise ImageIOError(f"{path}: PFM header does not end with a whitespace byte after the scale")
    pos += 1
    n = W * H * channels
    if len(buf) - pos < 4 * n:
        raise ImageIOError(f"{path}: truncated PFM data: {W} x {H} x {channels} float32 need {4 * n} bytes, "
                           f"the file has {len(buf) - pos}")
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    data = np.frombuffer(buf, dtype, n, pos).reshape(H, W, channels)[::-1]   # bottom-to-top rows -> top first
    return (data.astype(np.float32) * np.float32(abs(scale))) if abs(scale) != 1.0 else data.astype(np.float32)
