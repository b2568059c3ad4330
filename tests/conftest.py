"""Shared test set-up: one BLAS thread, the real-data folder, registered feature types."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from threadpoolctl import threadpool_limits

import features  # noqa: F401  - registers the built-in feature types

REPO = Path(__file__).resolve().parents[1]
_LIMITS = threadpool_limits(1)


def data_dir() -> Path:
    """The real-data folder: ``$CML_DATA`` or ``../shared/data`` beside the repository."""
    env = os.environ.get("CML_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture
def real_data() -> Path:
    d = data_dir()
    if not d.is_dir():
        pytest.skip(f"real data not found at {d} (set CML_DATA to the shared data folder)")
    return d
