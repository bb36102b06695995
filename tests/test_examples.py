"""The examples run as smoke tests, and the inverse problem converges."""

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_embed_step_runs_and_probe_is_hydrostatic():
    state, p, exact = _load("embed_step").main(["--steps", "40"])
    assert abs(float(p[-10:].mean()) / exact - 1) < 0.05


def test_inverse_viscosity_recovers_nu_within_1_percent():
    nu, err, history = _load("inverse_viscosity").main(
        ["--steps", "12", "--dx", "1.25e-4", "--guess", "1.6", "--iters", "10"]
    )
    assert err < 0.01, (nu, history)
    assert len(history) <= 12


@pytest.mark.slow
def test_inverse_viscosity_default():
    nu, err, history = _load("inverse_viscosity").main([])
    assert err < 0.01
