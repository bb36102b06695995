"""``torchsph export RUN --probes|--diagnostics|--solver``: a run's series as CSV."""

import csv

import numpy as np
import pytest

from tests.cli_runs import run_cli
from torchsph.cli import main
from torchsph.io import RunFile


@pytest.fixture(scope="module")
def dam_break_run(tmp_path_factory):
    """A short dam break (its scene has probes) with the explicit scheme."""
    tmp = tmp_path_factory.mktemp("export")
    run_dir = tmp / "db"
    args = ["scene=dam_break", "scene.dx=0.04", "scene.t_end=0.03", "neighbours.spray_speed=0"]
    args += ["runtime.threads=1", "output.progress=false", f"hydra.run.dir={run_dir}"]
    assert main(args) == 0
    return run_dir


def _read(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


@pytest.mark.parametrize("which", ["file", "folder", "xdmf"])
def test_probes_csv_matches_the_run_file(dam_break_run, tmp_path, capsys, which):
    h5 = next(dam_break_run.glob("*.h5"))
    run = {"file": h5, "folder": dam_break_run, "xdmf": h5.with_suffix(".xdmf")}[which]
    out = tmp_path / "probes.csv"
    assert main(["export", str(run), "--probes", "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    header, table = _read(out)
    assert header[0] == "t [s]"
    assert "S1 [Pa]" in header and "H1 [m]" in header and "front [m]" in header
    series = RunFile(h5).series("probes")
    assert table.shape == (len(series["t"]), len(series))
    for k, label in enumerate(header):
        np.testing.assert_array_equal(table[:, k], series[label.split(" [")[0]])


def test_diagnostics_to_stdout(dam_break_run, capsys):
    assert main(["export", str(dam_break_run), "--diagnostics"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("t [s],step,") and "max_speed [m/s]" in lines[0]
    assert len(lines) == 1 + len(RunFile(dam_break_run).series("diagnostics")["t"])


def test_solver_series_of_an_implicit_run(tmp_path):
    rc, run_dir = run_cli(tmp_path, "isph", ["scheme=isph", "scene.t_end=0.02"])
    assert rc == 0
    out = tmp_path / "solver.csv"
    assert main(["export", str(run_dir), "--solver", "--out", str(out)]) == 0
    header, table = _read(out)
    assert header[0] == "t [s]" and "iterations" in header and len(table) > 0


@pytest.mark.parametrize("content", [None, b"not hdf5 at all", b""])
def test_missing_or_corrupt_run_is_one_line_exit_2(tmp_path, capsys, content):
    path = tmp_path / "run.h5"
    if content is not None:
        path.write_bytes(content)
    assert main(["export", str(path), "--probes"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchsph export: error:") and "run.h5" in err[0]


def test_a_run_without_the_series_names_what_it_has(dam_break_run, capsys):
    assert main(["export", str(dam_break_run), "--solver"]) == 2
    err = capsys.readouterr().err
    assert "/solver" in err and "probes" in err


def test_a_group_must_be_named(dam_break_run, capsys):
    assert main(["export", str(dam_break_run)]) == 2
    assert "--probes" in capsys.readouterr().err
