"""The blow-up guard: a run whose speed runs away, or whose stable dt collapses, stops with
the last good state saved, exit 3 (issue 24 item 13)."""

import pytest

from tests.cli_runs import BASE, run_cli
from torchsph.cli import compose
from torchsph.errors import SimulationError
from torchsph.io.checkpoint import load_checkpoint
from torchsph.run import Simulation

# 20x the stable step, lost particles removed: the old code ran on to exit 0
TOO_LARGE_DT = ["scheme.dt=0.01", "neighbours.out_of_domain=remove", "neighbours.max_lost=1"]


def test_a_runaway_speed_stops_the_run(tmp_path, capsys):
    rc, run_dir = run_cli(tmp_path, "run", ["scene.t_end=0.5", *TOO_LARGE_DT])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "blow-up" in err and "max_speed_factor" in err, err
    payload = load_checkpoint(run_dir / "checkpoint.failed.pt")
    assert payload["state"]["v"].abs().max() < 100  # the last good state, not the blown-up one


def test_the_guard_can_be_turned_off(tmp_path, capsys):
    args = ["scene.t_end=0.05", *TOO_LARGE_DT, "runtime.max_speed_factor=0"]
    rc, _ = run_cli(tmp_path, "run", args)
    err = capsys.readouterr().err
    assert rc != 2 and "blow-up" not in err, err


def test_a_collapsing_dt_stops_the_run(tmp_path):
    sim = Simulation.from_config(compose(BASE))
    real, calls = sim.scheme.stable_dt, {"n": 0}

    def shrinking(state):
        calls["n"] += 1
        return real(state) * 0.5 ** calls["n"]

    sim.scheme.stable_dt = shrinking
    ck = tmp_path / "checkpoint.pt"
    with pytest.raises(SimulationError, match="dt collapse at step 20"):
        sim.run(sim.initial_state(), n_steps=40, check_every=10, checkpoint_path=ck)
    assert load_checkpoint(tmp_path / "checkpoint.failed.pt")["step"] == 10
