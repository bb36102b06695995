"""Behaviour kept through refactoring: every scheme's short runs equal the recorded references.

The references (``tests/data/regression``) were recorded by ``python tools/regression.py record``
before the upper layers were restructured; each case reruns here and every field (x, v, p, rho,
sorted by global id) must equal its reference to 1e-12 relative in float64.
"""

from __future__ import annotations

import sys

import pytest
import torch

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "tools"))
import regression  # noqa: E402

RTOL = 1e-12


# the implicit 2-rank cases take ~20 s each: slow-marked (tests/distributed compares every
# scheme's 2-rank run with its serial run in the default run)
SLOW = {"isph_dam2d_2ranks", "vms_dam2d_2ranks"}


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in regression.cases()],
)
def test_regression_case(name, tmp_path):
    ref_path = regression.OUT / f"{name}.pt"
    assert ref_path.exists(), f"missing reference {ref_path}"
    ref = torch.load(ref_path)
    if regression.cases()[name][2] > 1:
        pytest.importorskip("torch.distributed")
    got = regression.run(name, tmp_path)
    diff = regression.max_relative_difference(ref, got)
    bad = {k: v for k, v in diff.items() if v > RTOL}
    assert not bad, f"{name}: relative differences above {RTOL}: {bad}"
