"""An explicit blow-up from a fixed dt above the stability limit: the message names that cause
by the measured factor (not spray or lost particles), a warning says so at the start, and
``runtime.on_failure=retry`` covers the failure (issue 24 item 7)."""

import re

import pytest

from tests.cli_runs import run_cli

TOO_LARGE_DT = ["scheme=wcsph", "scheme.dt=0.01", "scene.t_end=0.3"]


def _factor(err):
    m = re.search(
        r"fixed time step 0\.01 s \(scheme\.dt\) is ([\d.e+]+) x the scheme's stability limit", err
    )
    assert m, err
    return float(m.group(1))


def test_the_message_names_the_fixed_dt(tmp_path, capsys):
    with pytest.warns(UserWarning, match="x the scheme's stability limit"):
        rc, run_dir = run_cli(tmp_path, "run", TOO_LARGE_DT)
    err = capsys.readouterr().err
    assert rc == 3, err
    assert _factor(err) > 2, err
    assert "spray_speed" not in err and "max_lost" not in err, err
    assert (run_dir / "checkpoint.failed.pt").is_file()


def test_retry_covers_the_blow_up(tmp_path, capsys):
    with pytest.warns(UserWarning) as record:
        rc, _ = run_cli(tmp_path, "retry", [*TOO_LARGE_DT, "runtime.on_failure=retry"])
    err = capsys.readouterr().err
    retried = [str(w.message) for w in record if "retrying with dt" in str(w.message)]
    assert retried, [str(w.message) for w in record]
    assert rc == 3, err
    assert "still failing after 3 retries" in err and _factor(err) > 2, err
