"""A second SIGTERM/SIGINT during the interrupt save is deferred: the save completes
(issue 24 item 6)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.cli_runs import BASE, run_cli
from torchsph.io.checkpoint import load_checkpoint
from torchsph.run import loop


@pytest.mark.parametrize("second", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_the_interrupt_save_is_deferred(tmp_path, capsys, monkeypatch, second):
    """The first SIGTERM stops the run; another signal arrives while the interrupted
    checkpoint is being written: the save completes, exit 130, the checkpoint loads."""
    from torchsph.schemes.wcsph import WCSPH

    calls = {"n": 0}
    step, save = WCSPH.step, loop.save_checkpoint

    def terminated(self, state, dt):
        calls["n"] += 1
        if calls["n"] == 4:
            os.kill(os.getpid(), signal.SIGTERM)
        return step(self, state, dt)

    def signalled_save(path, payload):
        os.kill(os.getpid(), second)  # the handler runs here, mid-save
        time.sleep(0.02)
        return save(path, payload)

    monkeypatch.setattr(WCSPH, "step", terminated)
    monkeypatch.setattr(loop, "save_checkpoint", signalled_save)
    before = signal.getsignal(signal.SIGINT)
    rc, run_dir = run_cli(tmp_path, "run", ["scene.t_end=0.05"])
    err = capsys.readouterr().err
    assert rc == 130, err
    assert f"{second.name} during the save deferred" in err, err
    payload = load_checkpoint(run_dir / "checkpoint.interrupted.pt")
    assert payload["step"] == 3
    assert not list(run_dir.glob("*.tmp"))
    assert signal.getsignal(signal.SIGINT) == before


def test_two_sigterms_20ms_apart_leave_a_loadable_checkpoint(tmp_path):
    """A subprocess run sent SIGTERM twice, 20 ms apart: checkpoint.interrupted.pt exists
    and loads (exit 130; -SIGTERM only if the second signal came after the run gave its
    handlers back), no traceback."""
    run_dir = tmp_path / "run"
    env = dict(os.environ, TORCHSPH_NO_PROGRESS="1")
    big = ["scene.dx=0.004", "scene.t_end=10", "output.every=0", "output.checkpoint_every=0"]
    big.append("scheme.compile=false")  # stepping within 0.5 s: no one-off compile (auto)
    cmd = [sys.executable, "-m", "torchsph", *BASE, *big, f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.time() + 120
    while not (run_dir / "hydrostatic.h5").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # stepping
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    err = err.decode()
    assert proc.returncode in (130, -signal.SIGTERM), err
    assert "Traceback" not in err, err
    assert load_checkpoint(run_dir / "checkpoint.interrupted.pt")["step"] > 0
