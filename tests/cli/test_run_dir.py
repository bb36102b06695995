"""A run folder that cannot be written (a path through an existing file, a read-only folder):
one line naming the path and what is wrong, exit 2, before Hydra (no traceback)."""

import pytest

from tests.cli_runs import BASE
from torchsph.cli import main, path_problem


def _refused(capsys, args):
    rc = main([*BASE, "scene.t_end=0.01", *args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


@pytest.mark.parametrize("below", ["", "sub/run"])
def test_run_dir_that_is_a_file(tmp_path, capsys, below):
    f = tmp_path / "taken"
    f.write_text("a file")
    run_dir = f / below if below else f
    rc, err = _refused(capsys, [f"hydra.run.dir={run_dir}"])
    assert rc == 2
    assert len(err) == 1 and "Traceback" not in err[0]
    assert err[0].startswith(f"torchsph: error: hydra.run.dir = {run_dir}: {f}")
    assert "existing file, not a folder" in err[0]
    assert f.read_text() == "a file"


def test_sweep_dir_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("a file")
    rc, err = _refused(capsys, ["-m", f"hydra.sweep.dir={f}", "scene.dx=0.05,0.06"])
    assert rc == 2 and len(err) == 1
    assert f"hydra.sweep.dir = {f}" in err[0] and "existing file" in err[0]


def _writes_despite_0o500(folder) -> bool:
    probe = folder / "probe"
    try:
        probe.write_text("")
    except OSError:
        return False
    probe.unlink()
    return True


def test_read_only_output_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if _writes_despite_0o500(ro):
            pytest.skip(
                "running as root (or without permission checks): chmod 0o500 does not stop writes"
            )
        run_dir = ro / "run"
        rc, err = _refused(capsys, [f"hydra.run.dir={run_dir}"])
        assert rc == 2 and len(err) == 1
        assert f"hydra.run.dir = {run_dir}: folder {ro} is not writable" in err[0]
        assert not run_dir.exists()
    finally:
        ro.chmod(0o700)


def test_path_problem_not_writable_is_reported(tmp_path):
    """The check itself, with a write test answering as for a user without write access
    (root passes every access check)."""
    msg = path_problem("hydra.run.dir", tmp_path / "a" / "b", writable=lambda q: False)
    assert (
        msg
        == f"hydra.run.dir = {tmp_path / 'a' / 'b'}: folder {tmp_path} is not writable (pick another hydra.run.dir)"
    )


def test_writable_new_folder_is_fine(tmp_path):
    assert path_problem("hydra.run.dir", tmp_path / "new" / "run") is None
    assert path_problem("hydra.run.dir", tmp_path) is None
