"""Shared test helpers: tolerances per dtype, the reference-data folder, thread count."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# one thread: the test problems are small, and OpenMP barriers cost more than they give
torch.set_num_threads(int(os.environ.get("TORCHSPH_TEST_THREADS", "1")))

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("TORCHSPH_SHARED_DATA", REPO.parent / "shared" / "data"))


def tol(dtype: torch.dtype, *, f64: float = 1e-12, f32: float = 1e-5) -> float:
    """Round-off tolerance for an operation in ``dtype`` (one helper for all tests)."""
    return f64 if dtype == torch.float64 else f32


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"reference data folder {SHARED_DATA} not found")
    return SHARED_DATA
