"""The command line: overrides, output layout, error messages, restart from a checkpoint."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from tests.cli_runs import BASE
from tests.cli_runs import run_cli as _run
from torchsph.cli import main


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
        # 2D vectors stored with a zero z component (ParaView's Glyph), read back (n, 2)
        assert fr["x"].shape == (n, 2) and fr["v"].shape == (n, 3)
        assert fr["v"].attrs["components"] == 2 and not fr["v"][:, 2].any()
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
