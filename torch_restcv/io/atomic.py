"""Atomic file output: a file either appears complete or not at all.

The writer gets a temporary path in the destination's directory (same file system, so the final
``os.replace`` is atomic), keeping the destination's extension so that format-sniffing writers
(pillow, OpenEXR) behave. The temporary file is fsync'ed before the rename and the directory after
it; on any failure it is removed and the old destination, if any, is left untouched.

Example::

    with atomic_path("out/img.png") as tmp:
        Image.fromarray(a).save(tmp)

    atomic_write("out/img.png", lambda tmp: Image.fromarray(a).save(tmp))
"""
from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path
from typing import Callable, Iterator

from .errors import ImageIOError

__all__ = ["atomic_path", "atomic_write"]


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    # Directory fsync makes the rename durable; not every platform / file system allows it.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Context manager yielding a temporary path; on clean exit it is moved onto ``path``.

    Args:
        path: the destination. Missing parent directories are created.

    Yields:
        A not-yet-existing path ``<dir>/.<name>.<random>.tmp<ext>`` for the caller to write.

    Raises:
        ImageIOError: the body finished without creating the temporary file.
        Any exception of the body, after the temporary file has been removed.
    """
    dst = Path(path)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.parent / f".{dst.name}.{uuid.uuid4().hex[:12]}.tmp{dst.suffix}"
    try:
        yield tmp
        if not tmp.is_file():
            raise ImageIOError(f"{dst}: the writer did not create its temporary file {tmp.name}")
        _fsync_file(tmp)
        os.replace(tmp, dst)
        _fsync_dir(dst.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def atomic_write(path: str | os.PathLike, writer: Callable[[Path], object]) -> Path:
    """Call ``writer(tmp_path)`` and atomically move the result onto ``path``.

    Args:
        path: the destination. Missing parent directories are created.
        writer: writes the complete file to the path it is given.

    Returns:
        ``Path(path)``.
    """
    with atomic_path(path) as tmp:
        writer(tmp)
    return Path(path)
