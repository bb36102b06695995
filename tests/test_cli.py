"""The command line: overrides, output layout, error messages, restart from a checkpoint."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from torchsph.cli import main

BASE = [
    "scene=hydrostatic",
    "scene.dx=0.05",
    "scene.H=0.3",
    "scene.W=0.3",
    "runtime.threads=1",
    "output.progress=false",
]


def _run(tmp_path, name, args):
    run_dir = tmp_path / name
    rc = main([*BASE, *args, f"hydra.run.dir={run_dir}"])
    return rc, run_dir


def test_console_script_writes_frames(tmp_path):
    run_dir = tmp_path / "run"
    env = dict(os.environ, TORCHSPH_NO_PROGRESS="1")
    cmd = [sys.executable, "-m", "torchsph", *BASE, "scene.t_end=0.05", "output.every=0.01"]
    proc = subprocess.run(
        [*cmd, f"hydra.run.dir={run_dir}"], capture_output=True, text=True, env=env, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("output: ")
    path = last.removeprefix("output: ")
    assert (run_dir / "config_resolved.yaml").exists()
    assert (run_dir / "hydrostatic.xdmf").exists()
    with h5py.File(path, "r") as f:
        keys = sorted(f["frames"].keys(), key=int)
        t = np.array([f["frames"][k].attrs["t"] for k in keys])
        # frame 0 at t = 0, then one per 0.01 s (first step at or past each time), last at t_end
        assert len(keys) == 6, keys
        assert t[0] == 0.0 and abs(t[-1] - 0.05) < 1e-12
        assert np.all(np.diff(t) > 0.005)
        fr = f["frames"][keys[-1]]
        n = fr["x"].shape[0]
        assert fr["x"].shape == (n, 2) and fr["v"].shape == (n, 2)
        for k in ("p", "rho", "kind", "id"):
            assert fr[k].shape == (n,)
        assert set(np.unique(fr["kind"][()])) == {0, 1}
        assert "scene:" in f.attrs["config"] and "hydrostatic" in f.attrs["config"]


@pytest.mark.parametrize("scheme", ["isph", "vms"])
def test_implicit_scheme_run_writes_solver_series(tmp_path, scheme):
    """The CLI run of an implicit scheme records one solver row per step (numeric columns:
    iterations, residual, converged, ...) in /solver."""
    from torchsph.io import RunFile

    rc, run_dir = _run(tmp_path, scheme, [f"scheme={scheme}", "scene.t_end=0.05"])
    assert rc == 0
    (h5,) = run_dir.glob("*.h5")
    rf = RunFile(h5)
    solver = rf.series("solver")
    assert len(solver["t"]) == len(solver["step"]) > 0
    assert np.all(solver["converged"]) and np.all(solver["iterations"] >= 0)
    assert np.all(np.diff(solver["t"]) > 0)


@pytest.mark.parametrize(
    "override, words",
    [
        ("scene.dx=-0.01", ["scene.dx", "-0.01", "> 0"]),
        ("+scene.dxx=0.01", ["scene.dxx", "unknown"]),
        ("runtime.dtype=float16", ["runtime.dtype", "float16", "float32"]),
        ("scheme.eos=ideal", ["scheme.eos", "ideal", "tait"]),
    ],
)
def test_bad_override_exits_with_message(tmp_path, capsys, override, words):
    rc, _ = _run(tmp_path, "bad", ["scene.t_end=0.01", override])
    err = capsys.readouterr().err
    assert rc == 2, err
    for w in words:
        assert w in err, (w, err)


def test_unknown_key_without_plus_is_refused():
    proc = subprocess.run(
        [sys.executable, "-m", "torchsph", "scene.dxx=0.01"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert "dxx" in proc.stderr


@pytest.mark.parametrize(
    "scene,extra",
    [
        ("hydrostatic", BASE),
        # the projection scheme's density drifts (continuity): a restart must keep the masses
        ("dam_break", [*BASE[-2:], "scheme=isph", "scene.dx=0.02"]),
        ("dam_break", [*BASE[-2:], "scheme=vms", "scene.dx=0.02"]),
    ],
)
def test_restart_is_bit_identical(tmp_path, scene, extra):
    def last_frame(run_dir):
        with h5py.File(run_dir / f"{scene}.h5", "r") as f:
            keys = sorted(f["frames"].keys(), key=int)
            fr = f["frames"][keys[-1]]
            return {k: fr[k][()] for k in ("x", "v", "p", "rho", "id")}, fr.attrs["t"]

    def run(name, args):
        rc = main([f"scene={scene}", *extra, *common, *args, f"hydra.run.dir={tmp_path / name}"])
        return rc, tmp_path / name

    common = ["scene.t_end=10", "output.every=0.005", "runtime.dtype=float64"]
    rc, full = run("full", ["output.max_steps=60"])
    assert rc == 0
    rc, first = run("first", ["output.max_steps=25"])
    assert rc == 0
    ck = first / "checkpoint.pt"
    assert ck.exists()
    rc, second = run("second", ["output.max_steps=35", f"restart={ck}"])
    assert rc == 0
    a, ta = last_frame(full)
    b, tb = last_frame(second)
    assert ta == tb
    order_a, order_b = np.argsort(a["id"]), np.argsort(b["id"])
    for k in ("x", "v", "p", "rho"):
        assert np.array_equal(a[k][order_a], b[k][order_b]), k
    assert torch.get_default_dtype() == torch.float32  # the run did not leak global state


@pytest.mark.parametrize("policy", ["remove", "error"])
def test_particle_leaving_the_domain(policy):
    """A fluid particle thrown out of the tank is removed (and counted) or stops the run."""
    import warnings

    from torchsph.cli import compose
    from torchsph.simulation import Simulation, SimulationError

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
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out, info = sim.run(s, n_steps=40, check_every=5)
    assert out.n == s.n - 1 and sim.n_lost == 1
    assert int(s.id[k]) not in set(out.id.tolist())
    assert any("removed 1 fluid particle" in str(x.message) for x in w)


@pytest.mark.parametrize("scheme", ["wcsph", "isph"])
def test_spray_removal(scheme):
    """A dam break with three extra fluid particles in the air above the column: an isolated
    fast one (spray: removed and counted), an isolated slow one and a fast one inside the
    column (both kept); with neighbours.spray_speed=0 nothing is removed."""
    from torchsph.cli import compose
    from torchsph.simulation import Simulation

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


def test_periodic_box_too_small_is_a_config_error(tmp_path, capsys):
    rc = main(
        [
            "scene=taylor_green",
            "scene.dx=0.125",
            "kernel.h_factor=1.5",
            "output.progress=false",
            f"hydra.run.dir={tmp_path}",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "scene.dx" in err and "periodic axis" in err, err


@pytest.mark.parametrize("policy", ["retry", "stop"])
def test_failed_step_retry_policy(policy):
    """runtime.on_failure=retry halves dt until the step succeeds; stop raises at once."""
    from torchsph.cli import compose
    from torchsph.linalg import SolverDivergence
    from torchsph.simulation import Simulation, SimulationError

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
    with pytest.warns(UserWarning, match="retrying with dt"):
        out, info = sim.run(s, n_steps=3)
    assert info.steps == 3 and sim.n_retries == 6
    assert dts[:3] == [3e-4, 1.5e-4, 7.5e-5]
    assert abs(out.t - 3 * 7.5e-5) < 1e-15


@pytest.mark.parametrize(
    "override, words",
    [
        ("kernel.h_factor=0.5", ["kernel.h_factor", "0.5", "[1, 3]"]),
        ("runtime.device=cuda:7", ["runtime.device", "cuda:7"]),
        ("runtime.device=tpu", ["runtime.device", "tpu"]),
        ("scene.dx=0.2", ["scene.dx", "too coarse"]),
        ("scene.t_end=0", ["scene.t_end"]),
        ("output.fields=[x,vorticity]", ["output.fields", "vorticity"]),
        ("neighbours.out_of_domain=ignore", ["neighbours.out_of_domain", "ignore", "remove"]),
        ("runtime.retry_factor=2", ["runtime.retry_factor", "(0, 1)"]),
        ("solver.rtol=-1", ["solver", "rtol"]),
        ("scheme.dt=0", ["scheme.dt", "> 0"]),
    ],
)
def test_more_bad_inputs(tmp_path, capsys, override, words):
    rc, _ = _run(tmp_path, "bad", ["scene.t_end=0.01", override])
    err = capsys.readouterr().err
    assert rc == 2, err
    for w in words:
        assert w in err, (w, err)


@pytest.mark.parametrize("content", [None, b"not a checkpoint"])
def test_missing_or_corrupt_restart(tmp_path, capsys, content):
    ck = tmp_path / "ck.pt"
    if content is not None:
        ck.write_bytes(content)
    rc, _ = _run(tmp_path, "r", ["scene.t_end=0.01", f"restart={ck}"])
    err = capsys.readouterr().err
    assert rc == 2 and "ck.pt" in err, err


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
    import os
    import signal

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
    from torchsph.cli import compose
    from torchsph.io.checkpoint import load_checkpoint
    from torchsph.simulation import Simulation, SimulationError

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


def test_report_experiment_composes():
    """experiment=lobovsky_report composes with every scheme into the report's case."""
    from torchsph.cli import compose
    from torchsph.config.validate import validate

    for scheme in ("isph", "vms", "wcsph"):
        extra = [] if scheme == "wcsph" else ["scheme.dt=1e-4"]
        c = compose(["experiment=lobovsky_report", f"scheme={scheme}", *extra])
        validate(c)  # every key known, every value allowed
        assert c["scene"]["name"] == "dam_break" and c["scene"]["dx"] == 0.0025
        assert c["scene"]["t_end"] == 1.4 and c["output"]["probe_every"] == 1e-4
        assert c["neighbours"]["max_lost"] == 0.10
