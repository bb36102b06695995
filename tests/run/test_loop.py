"""The run loop: particles leaving the domain, spray removal, the retry policy, signals
(SIGINT, SIGTERM) saving the last completed step, the failure checkpoint."""

import logging
import os
import signal

import h5py
import pytest
import torch

from tests.cli_runs import BASE
from tests.cli_runs import run_cli as _run
from torchsph.cli import compose
from torchsph.simulation import Simulation


@pytest.mark.parametrize("policy", ["remove", "error"])
def test_particle_leaving_the_domain(policy, caplog):
    """A fluid particle thrown out of the tank is removed (and counted) or stops the run."""
    from torchsph.simulation import SimulationError

    sim = Simulation.from_config(
        compose([*BASE, f"neighbours.out_of_domain={policy}", "neighbours.max_lost=0.05"])
    )
    s = sim.initial_state()
    k = int(torch.nonzero(s.kind == 0)[0, 0])
    v = s.v.clone()
    v[k, 0] = -60.0  # through the left wall within a few steps
    s = s.replace(v=v)
    if policy == "error":
        with pytest.raises(SimulationError, match="(left|outside) the domain"):
            sim.run(s, n_steps=40, check_every=5)
        return
    with caplog.at_level(logging.WARNING, logger="torchsph"):
        out, info = sim.run(s, n_steps=40, check_every=5)
    assert out.n == s.n - 1 and sim.n_lost == 1
    assert int(s.id[k]) not in set(out.id.tolist())
    assert any("removed 1 fluid particle" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("scheme", ["wcsph", "isph"])
def test_spray_removal(scheme):
    """A dam break with three extra fluid particles in the air above the column: an isolated
    fast one (spray: removed and counted), an isolated slow one and a fast one inside the
    column (both kept); with neighbours.spray_speed=0 nothing is removed."""

    def setup(extra):
        ov = ["scene=dam_break", "scene.dx=0.02", f"scheme={scheme}", "runtime.threads=1"]
        sim = Simulation.from_config(compose([*ov, *extra]))
        s = sim.initial_state()
        fluid = torch.nonzero(s.kind == 0).flatten()
        k_in = int(fluid[len(fluid) // 2])  # inside the column
        add = s.select(torch.zeros(s.n, dtype=torch.bool).index_fill_(0, fluid[:2], True))
        x = add.x.clone()
        x[:, 0], x[:, 1] = torch.tensor([0.4, 1.0]), torch.tensor([0.55, 0.55])  # in the air
        fast = sim.spray_speed * 1.5 if sim.spray_speed else 20.0
        v = torch.tensor([[fast, 0.0], [0.5, 0.0]], dtype=s.v.dtype)
        add = add.replace(x=x, v=v, id=add.id + s.n)
        names = ("x", "v", "p", "rho", "m", "kind", "id")
        s = s.replace(**{f: torch.cat([getattr(s, f), getattr(add, f)]) for f in names})
        vs = s.v.clone()
        vs[k_in, 0] = fast
        return sim, s.replace(v=vs), int(s.n - 2), int(s.n - 1), int(s.id[k_in])

    sim, s, spray_id, slow_id, in_id = setup([])
    assert sim.spray_speed == pytest.approx(4 * (9.81 * 0.3) ** 0.5)  # 2 u_ref
    out, _ = sim.run(s, n_steps=3, check_every=0)
    ids = set(out.id.tolist())
    assert spray_id not in ids and slow_id in ids and in_id in ids
    assert sim.n_spray == 1 and sim.n_lost == 1
    sim, s, spray_id, _, _ = setup(["neighbours.spray_speed=0"])
    out, _ = sim.run(s, n_steps=3, check_every=0)
    assert spray_id in set(out.id.tolist()) and sim.n_spray == 0


@pytest.mark.parametrize("policy", ["retry", "stop"])
def test_failed_step_retry_policy(policy, caplog):
    """runtime.on_failure=retry halves dt until the step succeeds; stop raises at once."""
    from torchsph.linalg import SolverDivergence
    from torchsph.simulation import SimulationError

    sim = Simulation.from_config(compose([*BASE, f"runtime.on_failure={policy}"]))
    real_step = sim.scheme.step
    dts = []

    def fragile(state, dt):  # a scheme whose solve diverges above dt = 1e-4
        dts.append(dt)
        if dt > 1e-4:
            raise SolverDivergence("residual grew")
        return real_step(state, dt)

    sim.scheme.step = fragile
    sim.scheme.stable_dt = lambda s: 3e-4
    s = sim.initial_state()
    if policy == "stop":
        with pytest.raises(SimulationError, match="residual grew"):
            sim.run(s, n_steps=3)
        return
    with caplog.at_level(logging.WARNING, logger="torchsph"):
        out, info = sim.run(s, n_steps=3)
    assert any("retrying with dt" in r.getMessage() for r in caplog.records)
    assert info.steps == 3 and sim.n_retries == 6
    assert dts[:3] == [3e-4, 1.5e-4, 7.5e-5]
    assert abs(out.t - 3 * 7.5e-5) < 1e-15


def test_interrupt_saves_the_last_completed_step(tmp_path, capsys, monkeypatch):
    """Ctrl-C (KeyboardInterrupt) mid-run: exit 130, the message names step and time, the last
    completed step is saved as checkpoint.interrupted.pt and a restart from it finishes."""
    from torchsph.schemes.wcsph import WCSPH

    calls = {"n": 0}
    step = WCSPH.step

    def interrupted(self, state, dt):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return step(self, state, dt)

    monkeypatch.setattr(WCSPH, "step", interrupted)
    rc, run_dir = _run(tmp_path, "run", ["scene.t_end=0.05"])
    err = capsys.readouterr().err
    assert rc == 130, err
    assert "interrupted at step 5" in err
    ck = run_dir / "checkpoint.interrupted.pt"
    assert ck.exists()
    monkeypatch.setattr(WCSPH, "step", step)
    rc, _ = _run(tmp_path, "run", ["scene.t_end=0.05", f"restart={ck}"])
    assert rc == 0
    # the run file keeps one /segments row per process: the interrupted one and the restart,
    # contiguous in steps and time, each with its wall time
    with h5py.File(run_dir / "hydrostatic.h5", "r") as f:
        seg = {k: f["segments"][k][()] for k in f["segments"]}
        t_last = max(float(f["frames"][k].attrs["t"]) for k in f["frames"])
    assert seg["step_start"].tolist() == [0, 5] and seg["step_stop"][0] == 5
    assert seg["t_start"][0] == 0.0 and seg["t_start"][1] == seg["t_stop"][0] > 0
    assert seg["t_stop"][1] == pytest.approx(0.05) == t_last
    assert (seg["seconds"] > 0).all() and (seg["threads"] == 1).all()


def test_sigterm_saves_the_last_completed_step(tmp_path, capsys, monkeypatch):
    """SIGTERM mid-run (a scheduler's stop, or kill on a background run, where SIGINT is
    ignored) stops like Ctrl-C: exit 130, the signal named, checkpoint.interrupted.pt saved."""

    from torchsph.schemes.wcsph import WCSPH

    calls = {"n": 0}
    step = WCSPH.step

    def terminated(self, state, dt):
        calls["n"] += 1
        if calls["n"] == 6:
            os.kill(os.getpid(), signal.SIGTERM)
        return step(self, state, dt)

    monkeypatch.setattr(WCSPH, "step", terminated)
    before = signal.getsignal(signal.SIGTERM)
    rc, run_dir = _run(tmp_path, "run", ["scene.t_end=0.05"])
    err = capsys.readouterr().err
    assert rc == 130, err
    assert "interrupted (SIGTERM) at step" in err
    assert (run_dir / "checkpoint.interrupted.pt").exists()
    assert signal.getsignal(signal.SIGTERM) == before  # handler restored


def test_failure_checkpoint_is_the_last_checked_state(tmp_path):
    """A step failing after the last check saves that checked state with its own step count
    and output schedule: a restart from it takes the same steps as an unbroken run."""
    from torchsph.io.checkpoint import load_checkpoint
    from torchsph.simulation import SimulationError

    cfg = compose([*BASE, "runtime.on_failure=stop", "runtime.dtype=float64"])
    sim = Simulation.from_config(cfg)
    s0 = sim.initial_state()
    ref, _ = sim.run(s0, n_steps=30, check_every=10)
    sim = Simulation.from_config(cfg)
    real_step, calls = sim.scheme.step, {"n": 0}

    def breaks_at_25(state, dt):
        calls["n"] += 1
        if calls["n"] == 22:  # as if 3 particles were removed after the last check
            sim.n_lost += 3
        if calls["n"] == 25:
            raise RuntimeError("solver blew up")
        return real_step(state, dt)

    sim.scheme.step = breaks_at_25
    ck = tmp_path / "checkpoint.pt"
    with pytest.raises(SimulationError, match="blew up"):
        sim.run(sim.initial_state(), n_steps=30, check_every=10, checkpoint_path=ck)
    payload = load_checkpoint(tmp_path / "checkpoint.failed.pt")
    # the state of the last check with its own step count and removal counter, not the
    # failing step's (a restart would count those particles twice)
    assert payload["step"] == 20 and payload["counters"]["n_lost"] == 0
    sim = Simulation.from_config(cfg)
    state, step0, schedule = sim.restore(payload)
    out, info = sim.run(state, n_steps=30 - step0, step0=step0, schedule=schedule)
    assert info.steps == 10 and out.t == pytest.approx(ref.t, rel=1e-12)
    order_a, order_b = torch.argsort(ref.id), torch.argsort(out.id)
    assert torch.equal(ref.x[order_a], out.x[order_b])


def test_the_last_check_removes_a_particle_that_left_like_every_check():
    """A fluid particle outside the domain when the loop ends (here: no step at all, so only
    the final check sees it) is removed under ``out_of_domain = remove``, as by every in-loop
    check, instead of stopping a finished run."""
    sim = Simulation.from_config(compose(["scene.dx=0.02", "output.progress=false"]))
    s = sim.initial_state()
    i = int((s.kind == 0).nonzero()[0, 0])
    x = s.x.clone()
    x[i, 0] = 50.0  # far outside the tank
    out, _ = sim.run(s.replace(x=x), t_end=1.0, n_steps=0)
    assert out.n == s.n - 1 and sim.n_lost == 1
    assert int(s.id[i]) not in out.id.tolist()
