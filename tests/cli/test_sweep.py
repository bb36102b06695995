"""A sweep (``-m``) runs every job: a failing job is printed with its overrides, the sweep goes
on, and the exit code is the number of failed jobs with a final line ``N of M jobs failed``."""

import os
import subprocess
import sys

from tests.cli_runs import BASE


def _sweep(tmp_path, args):
    env = dict(os.environ, TORCHSPH_NO_PROGRESS="1")
    cmd = [sys.executable, "-m", "torchsph", "-m", *args, f"hydra.sweep.dir={tmp_path / 'sw'}"]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


def test_failing_first_job_does_not_stop_the_second(tmp_path):
    """The issue's reproduction: dt = 0.01 s blows up, the adaptive step runs."""
    args = ["scene.dx=0.03", "scene.t_end=0.06", "neighbours.spray_speed=0"]
    proc = _sweep(tmp_path, [*args, "runtime.threads=1", "scheme.dt=0.01,null"])
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr
    assert err[-1] == "1 of 2 jobs failed"
    failed = [line for line in err if line.startswith("torchsph: job 0 (")]
    assert len(failed) == 1 and "scheme.dt=0.01" in failed[0]
    # the job's own reason: its fixed step against the stability limit (issue 24 item 7)
    assert "simulation failed" in failed[0] and "stability limit" in failed[0], failed[0]
    outputs = [line for line in proc.stdout.splitlines() if line.startswith("output: ")]
    assert len(outputs) == 1 and "scheme.dt=null" in outputs[0]
    assert os.path.exists(outputs[0].removeprefix("output: "))


def test_exit_code_counts_failed_jobs(tmp_path):
    """Two of three jobs refused by validation (a negative spacing, a negative water depth)."""
    proc = _sweep(tmp_path, [*BASE, "scene.t_end=0.01", "scene.dx=-0.05,0.05", "scene.H=0.3,-1"])
    err = proc.stderr.strip().splitlines()
    assert err[-1] == "3 of 4 jobs failed", proc.stderr
    assert proc.returncode == 3
    assert sum(line.startswith("torchsph: job ") for line in err) == 3
    assert sum(line.startswith("output: ") for line in proc.stdout.splitlines()) == 1


def test_sweep_without_failure_exits_0(tmp_path):
    proc = _sweep(tmp_path, [*BASE, "scene.t_end=0.01", "scene.dx=0.05,0.06"])
    assert proc.returncode == 0, proc.stderr
    assert "jobs failed" not in proc.stderr
    assert sum(line.startswith("output: ") for line in proc.stdout.splitlines()) == 2
