"""A full disk: one clear message naming the file and the bytes needed, exit 3, the last good
checkpoint intact, no partial or ``.tmp`` file left, the HDF5 file readable (issue 24 item 1).

The disk is filled by a byte budget on ``os.write`` (always runs) and, as root, by a real 2 MB
tmpfs under the command line."""

import errno
import os
import shutil
import subprocess
import sys

import h5py
import pytest
import torch

from tests.cli_runs import BASE, run_cli
from torchsph.io.checkpoint import load_checkpoint, save_checkpoint
from torchsph.io.files import DiskFullError
from torchsph.io.writer import RunWriter
from torchsph.state import ParticleState


class Budget:
    """``os.write`` that fails with ENOSPC once ``left`` bytes are used up (a disk filling)."""

    def __init__(self, left: int):
        self.left, self.real = left, os.write

    def __call__(self, fd, data):
        n = len(memoryview(data))
        if n > self.left:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.left -= n
        return self.real(fd, data)


def _state(n=50, t=0.0):
    return ParticleState(
        x=torch.rand(n, 2, dtype=torch.float64),
        v=torch.zeros(n, 2, dtype=torch.float64),
        p=torch.zeros(n, dtype=torch.float64),
        rho=torch.full((n,), 1000.0, dtype=torch.float64),
        m=torch.ones(n, dtype=torch.float64),
        kind=torch.zeros(n, dtype=torch.int8),
        id=torch.arange(n),
        t=t,
    )


def _tmp_files(root):
    return sorted(str(p) for p in root.rglob("*.tmp"))


def test_a_checkpoint_on_a_full_disk_keeps_the_old_one(tmp_path, monkeypatch):
    ck = tmp_path / "checkpoint.pt"
    save_checkpoint(ck, {"state": _state(), "step": 7})
    monkeypatch.setattr(os, "write", Budget(1000))
    with pytest.raises(DiskFullError, match=r"checkpoint\.pt: \d+ bytes needed") as info:
        save_checkpoint(ck, {"state": _state(5000), "step": 8})
    monkeypatch.undo()
    assert info.value.needed > 1000 and info.value.path == ck
    assert load_checkpoint(ck)["step"] == 7
    assert _tmp_files(tmp_path) == []


def test_a_frame_on_a_full_disk_leaves_a_readable_file(tmp_path, monkeypatch):
    w = RunWriter(tmp_path / "run.h5", config_yaml="a: 1")
    w.write_frame(_state())
    monkeypatch.setattr(os, "write", Budget(100))
    with pytest.raises(DiskFullError, match="frames"):
        w.write_frame(_state(t=0.1))
    try:  # the failure path's flush does not mask the error
        raise RuntimeError("the run failed")
    except RuntimeError:
        w.flush()
    monkeypatch.undo()
    assert _tmp_files(tmp_path) == []
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert list(f["frames"]) == ["000000"] and f["frames/000000/x"].shape == (50, 2)


def test_the_disk_filling_during_a_run_exits_3(tmp_path, monkeypatch, capsys):
    args = ["scene.t_end=0.3", "output.every=0.01", "output.checkpoint_every=0.02"]
    rc, _ = run_cli(tmp_path, "full", args)  # how much this run writes
    assert rc == 0
    size = sum(p.stat().st_size for p in (tmp_path / "full").rglob("*") if p.is_file())
    capsys.readouterr()
    monkeypatch.setattr(os, "write", Budget(size // 3))
    rc, run_dir = run_cli(tmp_path, "run", args)
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "no space left on device writing" in err and "bytes needed" in err, err
    assert "Traceback" not in err and err.count("no space left") <= 2, err
    assert _tmp_files(run_dir) == []
    ck = load_checkpoint(run_dir / "checkpoint.pt")
    if "is intact" in err:  # no room for the failure checkpoint either
        assert f"step {ck['step']}" in err, err
    else:  # the smaller failure checkpoint still fitted
        assert "last good state saved to" in err, err
        assert load_checkpoint(run_dir / "checkpoint.failed.pt")["step"] >= ck["step"]
    with h5py.File(next(run_dir.glob("*.h5")), "r") as f:
        assert len(f["frames"]) > 1
        f["frames"][sorted(f["frames"])[-1]]["x"][()]


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() != 0 or shutil.which("mount") is None,
    reason="a real 2 MB tmpfs needs root (mount -t tmpfs)",
)
def test_a_real_full_tmpfs_exits_3(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2M", "tmpfs", str(disk)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"mount failed: {mounted.stderr.decode().strip()}")
    try:
        cmd = [sys.executable, "-m", "torchsph", *BASE, "scene.dx=0.02", "scene.t_end=0.5"]
        cmd += ["output.every=0.001", "output.checkpoint_every=0.01", f"hydra.run.dir={disk}/run"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert done.returncode == 3, done.stderr[-3000:]
        assert "no space left on device writing" in done.stderr
        assert "Traceback" not in done.stderr, done.stderr[-3000:]
        assert _tmp_files(disk) == []
        load_checkpoint(disk / "run" / "checkpoint.pt")
        with h5py.File(disk / "run" / "hydrostatic.h5", "r") as f:
            assert len(f["frames"]) > 1
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_the_run_folders_small_files_on_a_full_disk_exit_3(tmp_path, monkeypatch, capsys):
    """The .hydra/ record and config_resolved.yaml go through the same atomic writes: a full
    disk is one line naming the file, exit 3, no .tmp left (before: Hydra's own writes and
    ``Path.write_text``, a traceback)."""
    monkeypatch.setattr(os, "write", Budget(0))
    rc, run_dir = run_cli(tmp_path, "run", ["output.max_steps=2"])
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert rc == 3, err
    assert f"no space left on device writing {run_dir / '.hydra' / 'config.yaml'}" in err, err
    assert "Traceback" not in err and _tmp_files(tmp_path) == []


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_the_log_file_on_a_full_disk_exits_3(tmp_path, capsys):
    """torchsph.log on a full disk (a link to /dev/full: every write ENOSPC): the start
    banner's log line stops the run with the full-disk message, exit 3, no logging traceback."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "torchsph.log").symlink_to("/dev/full")
    rc, _ = run_cli(tmp_path, "run", ["output.max_steps=2"])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert f"no space left on device writing {run_dir / 'torchsph.log'}" in err, err
    assert "Logging error" not in err and "Traceback" not in err, err
    assert not (run_dir / "checkpoint.pt").exists()


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() != 0 or shutil.which("mount") is None,
    reason="a real tmpfs needs root (mount -t tmpfs)",
)
def test_a_full_tmpfs_at_the_first_write_exits_3(tmp_path):
    """A 4 kB tmpfs: the first files of the run folder do not fit (before: Hydra's traceback,
    exit 1)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4k", "tmpfs", str(disk)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"mount failed: {mounted.stderr.decode().strip()}")
    try:
        cmd = [sys.executable, "-m", "torchsph", *BASE, "output.max_steps=2"]
        done = subprocess.run(
            [*cmd, f"hydra.run.dir={disk}/run"], capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 3, done.stderr[-3000:]
        assert "no space left on device writing" in done.stderr
        assert "Traceback" not in done.stderr, done.stderr[-3000:]
        assert _tmp_files(disk) == []
    finally:
        subprocess.run(["umount", str(disk)], check=False)
