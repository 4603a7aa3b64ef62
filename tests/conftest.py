"""Shared fixtures. ``shared_data`` locates ``../shared/data``: tests that need it skip only when
it is absent and ``CI`` is unset; under CI its absence is a failure."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    return Path(os.environ.get("CELL_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_dir() / "data"
    if not d.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"../shared/data is required under CI but missing at {d}")
        pytest.skip("../shared/data not present (and CI unset)")
    return d
