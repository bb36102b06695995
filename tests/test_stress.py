"""The stress suite in quick mode: the implicit schemes complete the time-step sweep."""

import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "stress.py"


@pytest.mark.slow
def test_stress_quick_cfl_sweep_implicit_schemes(tmp_path):
    from torchsph.schemes import available

    spec = importlib.util.spec_from_file_location("stress", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    schemes = [s for s in ("isph", "vms") if s in available()]
    recs = mod.main(
        ["--quick", "--only", "dt_cfl", "--schemes", *schemes, "--out", str(tmp_path / "s.json")]
    )
    assert recs
    for r in recs:
        assert r["completed"], r
        assert r["wall_penetrations"] == 0, r
