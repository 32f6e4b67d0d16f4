"""Shared fixtures. Tests that need the real data folder take the ``data`` fixture and skip without it."""

from __future__ import annotations

from pathlib import Path

import pytest

from moma_rt.paths import data_dir, has_data

DATA_MISSING = (f"real data folder not found at {data_dir()} (set MOMA_DATA to ../shared/data); "
                "tests on real characters and mocap are skipped")


@pytest.fixture(scope="session")
def data() -> Path:
    """The real data folder (``MOMA_DATA``); skips the test when it is absent."""
    if not has_data():
        pytest.skip(DATA_MISSING)
    return data_dir()


def real_path(*parts: str) -> Path:
    """A path inside the real data folder; skips the calling test when the file is absent."""
    p = data_dir().joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} not found: {DATA_MISSING}")
    return p
