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


def _snapshot(folder):
    """(relative path, size, mtime_ns, bytes) of every file under ``folder``."""
    return sorted(
        (str(p.relative_to(folder)), p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
        for p in folder.rglob("*")
        if p.is_file()
    )


def test_a_refused_run_leaves_the_folder_as_it_was(tmp_path, capsys):
    """Nothing of the refused run is written into the folder it refuses: not Hydra's .hydra/
    record, not a log file (issue 24: the refused run must not change the folder)."""
    rc, run_dir = run_cli(tmp_path, "run", [*SHORT, "output.every=0"])
    assert rc == 0
    assert (run_dir / ".hydra" / "overrides.yaml").is_file()
    assert "output.every=0" in (run_dir / ".hydra" / "overrides.yaml").read_text()
    before = _snapshot(run_dir)
    rc, _ = run_cli(tmp_path, "run", ["output.max_steps=1", "scene.t_end=0.5"])
    assert rc == 2, capsys.readouterr().err
    assert _snapshot(run_dir) == before


def test_the_hydra_record_is_written_once_the_run_is_accepted(tmp_path):
    rc, run_dir = run_cli(tmp_path, "run", SHORT)
    assert rc == 0
    rec = run_dir / ".hydra"
    assert sorted(p.name for p in rec.iterdir()) == ["config.yaml", "hydra.yaml", "overrides.yaml"]
    hydra_yaml = (rec / "hydra.yaml").read_text()
    assert "output_subdir: .hydra" in hydra_yaml and "job_logging=none" not in hydra_yaml
    rc, other = run_cli(tmp_path, "none", [*SHORT, "hydra.output_subdir=null"])
    assert rc == 0 and not (other / ".hydra").exists()
