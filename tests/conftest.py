"""Shared test helpers: tolerances per dtype, the reference-data folder, thread count."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

# one thread: the test problems are small, and OpenMP barriers cost more than they give
torch.set_num_threads(int(os.environ.get("TORCHSPH_TEST_THREADS", "1")))

REPO = Path(__file__).resolve().parents[1]
# reference data shipped with the package (torchsph/data, with its sources in its README)
DATA = REPO / "torchsph" / "data"


def tol(dtype: torch.dtype, *, f64: float = 1e-12, f32: float = 1e-5) -> float:
    """Round-off tolerance for an operation in ``dtype`` (one helper for all tests)."""
    return f64 if dtype == torch.float64 else f32


@pytest.fixture
def reference_data() -> Path:
    """The shipped reference data folder (torchsph/data)."""
    return DATA
