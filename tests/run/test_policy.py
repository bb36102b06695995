"""RunPolicy: retries with a smaller dt, removal limits, and the config mapping."""

from __future__ import annotations

import logging
import warnings

import pytest
import torch

from torchsph.cli import compose
from torchsph.errors import SimulationError
from torchsph.run.loop import RunInfo, step_with_retry
from torchsph.run.policy import RunPolicy
from torchsph.run.removal import Removed, remove_lost, remove_spray
from torchsph.simulation import Simulation
from torchsph.state import FLUID, WALL, make_state


def _state(n=10, n_wall=0):
    x = torch.stack([torch.linspace(0.1, 0.9, n, dtype=torch.float64), torch.full((n,), 0.5)], 1)
    kind = torch.full((n,), FLUID, dtype=torch.int8)
    kind[:n_wall] = WALL
    return make_state(x, rho0=1000.0, dx=0.1, kind=kind)


class Outside:
    """A search whose ``overflow`` marks the given rows."""

    def __init__(self, rows):
        self.rows = rows

    def overflow(self, x):
        out = torch.zeros(x.shape[0], dtype=torch.bool)
        out[self.rows] = True
        return out


def test_policy_refuses_unknown_choices():
    with pytest.raises(ValueError, match="on_failure"):
        RunPolicy(on_failure="ignore")
    with pytest.raises(ValueError, match="out_of_domain"):
        RunPolicy(out_of_domain="keep")


def test_retry_multiplies_dt_until_the_step_succeeds(caplog):
    dts, retries = [], []

    def forward(state, dt):
        dts.append(dt)
        if dt > 1e-4:
            raise RuntimeError("residual grew")
        return state.replace(t=state.t + dt)

    policy = RunPolicy(on_failure="retry", max_retries=3, retry_factor=0.5)
    with caplog.at_level(logging.WARNING, logger="torchsph"):
        out = step_with_retry(
            forward, _state(), 4e-4, step=0, policy=policy, on_retry=lambda: retries.append(1)
        )
    assert sum("retrying with dt" in r.getMessage() for r in caplog.records) == 2
    assert dts == [4e-4, 2e-4, 1e-4] and len(retries) == 2 and out.t == 1e-4


def test_retry_gives_up_after_max_retries_and_stop_raises_at_once():
    def nan_step(state, dt):
        return state.replace(p=state.p * float("nan"))

    policy = RunPolicy(on_failure="retry", max_retries=2, retry_factor=0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(SimulationError, match="still failing after 2 retries"):
            step_with_retry(nan_step, _state(), 1.0, step=4, policy=policy, on_retry=lambda: None)

    def failing(state, dt):
        raise RuntimeError("diverged")

    with pytest.raises(RuntimeError, match="diverged"):  # stop: no retry, the error itself
        step_with_retry(failing, _state(), 1.0, step=0, policy=RunPolicy(), on_retry=None)


def test_removal_within_the_lost_budget_only(caplog):
    s = _state(10, n_wall=2)
    keep = RunPolicy(out_of_domain="error", max_lost=1.0)
    out, rem = remove_lost(s, Removed(), policy=keep, search=Outside([5]), step=1)
    assert out is s and rem == Removed()
    policy = RunPolicy(out_of_domain="remove", max_lost=0.125)  # 1 of the 8 fluid particles
    with caplog.at_level(logging.WARNING, logger="torchsph"):
        out, rem = remove_lost(s, Removed(), policy=policy, search=Outside([5]), step=1)
    assert any("removed 1 fluid particle" in r.getMessage() for r in caplog.records)
    assert out.n == 9 and int(s.id[5]) not in out.id.tolist() and rem.n_lost == 1
    out2, rem2 = remove_lost(out, rem, policy=policy, search=Outside([6]), step=2)
    assert out2 is out and rem2 == rem  # over budget: left for the check to report
    out3, _ = remove_lost(s, Removed(), policy=policy, search=Outside([0]), step=1)
    assert out3 is s  # a wall particle outside is never removed


def test_spray_removal_counts_and_budget():
    s = _state(10)
    v = s.v.clone()
    v[3, 0] = 50.0
    s = s.replace(v=v)

    class List:  # 9 pairs per row except row 3 (isolated)
        def __init__(self):
            self.n = 10
            self.row_ptr = torch.cumsum(torch.tensor([0, 9, 9, 9, 1, 9, 9, 9, 9, 9, 9]), 0)
            self.cache = {}

    policy = RunPolicy(spray_speed=10.0, spray_neighbours=0.5, max_lost=0.1)
    out, rem = remove_spray(s, Removed(), policy=policy, nl=List(), step=1)
    assert out.n == 9 and int(s.id[3]) not in out.id.tolist()
    assert rem.n_lost == 1 and rem.n_spray == 1 and rem.bulk_pairs == 9.0
    with pytest.raises(SimulationError, match="max_lost"):
        remove_spray(s, Removed(), policy=RunPolicy(spray_speed=10.0), nl=List(), step=1)
    off, rem = remove_spray(s, Removed(), policy=RunPolicy(), nl=List(), step=1)
    assert off is s and rem == Removed()


def test_from_config_passes_the_policy_to_the_constructor():
    cfg = compose(
        [
            "scene=hydrostatic",
            "scene.dx=0.05",
            "runtime.on_failure=retry",
            "runtime.max_retries=5",
            "neighbours.out_of_domain=remove",
            "neighbours.max_lost=0.02",
            "output.progress=false",
        ]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = Simulation.from_config(cfg)
    p = sim.policy
    assert isinstance(p, RunPolicy) and p.retry and p.max_retries == 5
    assert p.remove_out_of_domain and p.max_lost == 0.02
    assert p.spray_speed == pytest.approx(sim.scene.spray * sim.scene.u_ref)
    state, info = sim.run(sim.initial_state(), n_steps=2, step0=7, check_every=1)
    assert isinstance(info, RunInfo) and info.steps == 2 and info.total_steps == 9
