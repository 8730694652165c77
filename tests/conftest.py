"""Shared test fixtures.  Data-dependent tests use ``shared_data`` and skip without ../shared."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("FACERELAY_SHARED", ROOT.parent / "shared")).resolve()
DATA = SHARED / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (clips, clips_markers, reference); skips the test when it is absent."""
    if not (DATA / "clips").is_dir() or not (DATA / "reference").is_dir():
        pytest.skip(f"shared data not found at {DATA} (set FACERELAY_SHARED to its parent folder)")
    return DATA


@pytest.fixture(scope="session")
def shared_eval() -> Path:
    """../shared/eval (score.py, common.py); skips the test when it is absent."""
    path = SHARED / "eval"
    if not (path / "score.py").is_file():
        pytest.skip(f"shared eval not found at {path}")
    return path
