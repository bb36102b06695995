"""SIGTERM to ``torchrun --nproc_per_node=2 -m torchsph``: torchrun passes it on to both ranks,
they stop at the same step boundary and rank 0 saves the gathered state as
``checkpoint.interrupted.pt``; a one-rank restart continues it in the same folder, and the stale
interrupted checkpoint goes once passed (issue 24 item 12; the smaller item on stale files;
warnings once, from rank 0: issue 25 item 6)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from torchsph.io.checkpoint import load_checkpoint

pytestmark = pytest.mark.distributed

REPO = Path(__file__).resolve().parents[2]
# the dam break at dx = 0.05 (258 particles, its tank snapped to dx: one warning per rank's
# scene build), long enough to be stopped midway
ARGS = ["scene.dx=0.05", "runtime.threads=1", "output.every=0.01", "output.checkpoint_every=0"]


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1", TORCHSPH_NO_PROGRESS="1")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _interrupted_torchrun(run_dir: Path) -> tuple[int, str]:
    """Start a 2-rank run, SIGTERM torchrun once it is stepping: (return code, stderr)."""
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc_per_node=2", f"--master_port={_free_port()}", "-m"]
    cmd += ["torchsph", *ARGS, "scene.t_end=20", f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 90
    h5 = run_dir / "dam_break.h5"
    while not h5.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # stepping, frames written
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err.decode()


def test_sigterm_to_torchrun_saves_the_gathered_state_and_a_restart_continues(tmp_path):
    run_dir = tmp_path / "run"
    rc, err = _interrupted_torchrun(run_dir)
    assert rc != 0, err  # torchrun itself reports the signal (its own exit code)
    stop = run_dir / "checkpoint.interrupted.pt"
    payload = load_checkpoint(stop)
    n, t_stop, step = payload["state"]["x"].shape[0], payload["state"]["t"], payload["step"]
    assert n == 258 and step > 0 and t_stop > 0  # the gathered state, every particle
    assert sorted(payload["state"]["id"].tolist()) == list(range(n))
    assert err.count("interrupted (SIGTERM)") == 1, err  # rank 0 says it, once
    assert f"at step {step}, t = {t_stop:.6g} s" in err and str(stop) in err, err
    assert err.count("torchsph: warning: scene dam_break: lengths snapped") == 1, err
    log = (run_dir / "torchsph.log").read_text()
    assert "ranks: 2" in log and "interrupted (SIGTERM)" in log, log

    # one rank continues it, in its own folder (no hydra.run.dir) and its own file
    t_end = round(t_stop + 0.03, 6)
    cmd = [sys.executable, "-m", "torchsph", f"restart={stop}", f"scene.t_end={t_end}"]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.splitlines()[-1] == f"output: {run_dir / 'dam_break.h5'}"
    assert not stop.exists()  # passed by the continuation's checkpoint: removed
    end = load_checkpoint(run_dir / "checkpoint.pt")
    assert end["step"] > step and abs(end["state"]["t"] - t_end) < 1e-12
    with h5py.File(run_dir / "dam_break.h5", "r") as f:
        times = np.array([f["frames"][k].attrs["t"] for k in sorted(f["frames"])])
        assert times[0] == 0.0 and np.all(np.diff(times) > 0) and times[-1] == end["state"]["t"]
        assert np.any(times < t_stop) and np.any(times > t_stop)  # both runs in one series
        assert np.all(np.diff(f["diagnostics"]["t"][()]) > 0)
