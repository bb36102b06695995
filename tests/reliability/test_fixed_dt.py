"""An explicit blow-up from a fixed dt above the stability limit: the message names that cause
by the measured factor (not spray or lost particles), a warning says so at the start, and
``runtime.on_failure=retry`` covers the failure (issue 24 item 7)."""

import re

from tests.cli_runs import run_cli

TOO_LARGE_DT = ["scheme=wcsph", "scheme.dt=0.01", "scene.t_end=0.3"]


def _factor(err):
    m = re.search(
        r"fixed time step 0\.01 s \(scheme\.dt\) is ([\d.e+]+) x the scheme's stability limit", err
    )
    assert m, err
    return float(m.group(1))


def test_the_message_names_the_fixed_dt(tmp_path, capsys):
    rc, run_dir = run_cli(tmp_path, "run", TOO_LARGE_DT)
    err = capsys.readouterr().err
    assert rc == 3, err
    warned = [ln for ln in err.splitlines() if ln.startswith("torchsph: warning: ")]
    assert len(warned) == 1 and "x the scheme's stability limit" in warned[0], err
    assert _factor(err) > 2, err
    assert "spray_speed" not in err and "max_lost" not in err, err
    assert (run_dir / "checkpoint.failed.pt").is_file()


def test_retry_covers_the_blow_up(tmp_path, capsys):
    rc, run_dir = run_cli(tmp_path, "retry", [*TOO_LARGE_DT, "runtime.on_failure=retry"])
    err = capsys.readouterr().err
    log = (run_dir / "torchsph.log").read_text()
    retried = [ln for ln in log.splitlines() if "retrying with dt" in ln]
    assert retried and all(" WARNING step " in ln for ln in retried), log
    assert rc == 3, err
    assert "still failing after 3 retries" in err and _factor(err) > 2, err
