"""Where the tests find their data in a source checkout: the repository (:data:`REPO`), its committed
test data (:data:`DATA`, ``tests/data``) and the optional third-party test scenes
(:data:`SHARED_SCENES`: ``$TORCH_RESTCV_SHARED_SCENES``, by default a ``shared/scenes`` folder next to
the repository folder, where CI puts them; they are not part of the repository, docs/scenes.md).

A clone without the shared scenes skips the tests that need them (:func:`shared_scene`,
:func:`missing_shared`), unless ``$TORCH_RESTCV_REQUIRE_SHARED_SCENES`` is set (.ci/run sets it),
where a missing scene fails the test instead, so that a CI run cannot turn green by skipping. Meant
for pytest (the functions call ``pytest.skip`` / ``pytest.fail``) and for an editable install or a
checkout on ``sys.path`` (the paths are taken from this file's place in the repository).
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["REPO", "DATA", "SHARED_SCENES", "REQUIRE_SHARED_SCENES", "missing_shared", "shared_scene"]

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"
SHARED_SCENES = Path(os.environ.get("TORCH_RESTCV_SHARED_SCENES") or REPO.parent / "shared" / "scenes")
REQUIRE_SHARED_SCENES = os.environ.get("TORCH_RESTCV_REQUIRE_SHARED_SCENES", "") not in ("", "0")


def missing_shared(what: str) -> None:
    """Skip the calling test for the missing shared scene(s) ``what``, or fail it where they are required."""
    import pytest

    msg = f"{what} not available at {SHARED_SCENES}"
    if REQUIRE_SHARED_SCENES:
        pytest.fail(f"{msg}, and TORCH_RESTCV_REQUIRE_SHARED_SCENES is set", pytrace=False)
    pytest.skip(msg)


def shared_scene(rel: str) -> Path:
    """Path of the shared scene file ``rel``; skips (or fails, see above) the test where it is missing."""
    p = SHARED_SCENES / rel
    if not p.exists():
        missing_shared(f"shared scene {rel}")
    return p
