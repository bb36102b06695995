"""A run folder holding a finished run is not overwritten (issue 24 item 3)."""

import h5py

from tests.cli_runs import run_cli

SHORT = ["output.max_steps=3"]


def _frames(run_dir):
    with h5py.File(run_dir / "hydrostatic.h5", "r") as f:
        return len(f["frames"])


def test_a_finished_run_folder_is_refused(tmp_path, capsys):
    rc, run_dir = run_cli(tmp_path, "run", [*SHORT, "output.every=0"])
    assert rc == 0
    n = _frames(run_dir)
    capsys.readouterr()
    rc, _ = run_cli(tmp_path, "run", ["output.max_steps=1"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert str(run_dir) in err and "restart=" in err and "output.overwrite=true" in err, err
    assert _frames(run_dir) == n  # untouched


def test_overwrite_key_and_own_checkpoint_continue(tmp_path):
    rc, run_dir = run_cli(tmp_path, "run", SHORT)
    assert rc == 0
    rc, _ = run_cli(tmp_path, "run", [*SHORT, f"restart={run_dir / 'checkpoint.pt'}"])
    assert rc == 0  # continues that folder's own checkpoint
    rc, _ = run_cli(tmp_path, "run", [*SHORT, "output.overwrite=true"])
    assert rc == 0
