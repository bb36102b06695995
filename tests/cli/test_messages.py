"""What a run says: the start block (scene, scheme, dim, particles, dx, t_end, run folder), the
end block (the HDF5 file, the XDMF, the picture, the checkpoint), warnings as one line each without their
source line, all of it in the run folder's torchsph.log (issue 25 items 2 and 6)."""

import h5py

from tests.cli_runs import run_cli
from torchsph.cli import main

DAM = ["scene.dx=0.05", "runtime.threads=1", "output.progress=false", "output.max_steps=3"]


def test_start_and_end_blocks(tmp_path, capsys):
    rc, run_dir = run_cli(tmp_path, "run", ["output.max_steps=3"])
    out = capsys.readouterr().out.splitlines()
    assert rc == 0
    with h5py.File(run_dir / "hydrostatic.h5", "r") as f:
        n = int(f.attrs["n_particles"])
    head = out[0]
    for word in ["hydrostatic", "wcsph", "2D", f"{n} particles", "dx = 0.05 m", "t_end = "]:
        assert word in head, (word, head)
    assert out[1] == f"  run folder: {run_dir.resolve()}"
    tail = out[-5:]
    assert tail[0].startswith("hydrostatic/wcsph: ") and "3 steps" in tail[0], tail
    assert tail[1].split() == ["file:", str(run_dir / "hydrostatic.h5")]
    assert tail[2].split() == ["ParaView:", str(run_dir / "hydrostatic.xdmf")]
    assert tail[3].split() == ["checkpoint:", str(run_dir / "checkpoint.pt")]
    assert tail[4] == f"output: {run_dir / 'hydrostatic.h5'}"  # still the last line


def test_warnings_are_one_line_each_and_in_the_log_file(tmp_path, capsys):
    """The dam break at dx = 0.05 snaps its tank (a warning raised by the scene builder) and a
    fixed dt 10 x the stable one warns at the start: each is one stderr line, no source line,
    and the log holds the banner, both warnings and the end block."""
    rc = main([*DAM, "scheme.dt=0.004", "neighbours.spray_speed=0", f"hydra.run.dir={tmp_path}"])
    err = capsys.readouterr().err
    assert rc == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 2 and all(ln.startswith("torchsph: warning: ") for ln in lines), err
    assert "lengths snapped" in lines[0] and "stability limit" in lines[1], err
    assert "warnings.warn(" not in err and ".py:" not in err, err  # no source line
    log = (tmp_path / "torchsph.log").read_text().splitlines()
    assert len(log) == 5, log
    assert [ln.split()[1] for ln in log] == ["WARNING", "INFO", "INFO", "WARNING", "INFO"], log
    assert log[0].endswith(lines[0][len("torchsph: warning: ") :])
    assert "wcsph: c0 = " in log[1] and "scheme.compile = auto: eager" in log[1], log  # once
    assert (
        "INFO torchsph: dam_break / wcsph, 2D, " in log[2] and f"run folder: {tmp_path}" in log[2]
    )
    assert "3 steps" in log[4] and f"checkpoint: {tmp_path / 'checkpoint.pt'}" in log[4], log
