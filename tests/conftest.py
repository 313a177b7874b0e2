"""Shared fixtures: seeded generators, the real-data folder, temporary work dirs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def realdata() -> Path:
    """``../shared/realdata`` beside the checkout; tests using it skip when it is absent."""
    if not REALDATA.is_dir():
        pytest.skip(f"real sensor data folder not found at {REALDATA}")
    return REALDATA
