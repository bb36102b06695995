"""torchsph.io.reader: the one reader of run files (frames, series, config, per-rank sets,
typed errors for missing, corrupt, truncated and random files) and the tools that read
through it (validate, viz) failing cleanly on such files."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from torchsph import validate, viz
from torchsph.io.reader import RunFile, RunFileError, RunFileNotFoundError, run_paths
from torchsph.io.writer import RunWriter
from torchsph.io.xdmf import write_xdmf_ranks
from torchsph.state import WALL, make_state

CONFIG = "scene:\n  name: dam_break\n  dx: 0.01\nsolver:\n  tol: 1.0e-8\n"


def _state(n: int, dim: int = 2, t: float = 0.0, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dim, generator=g, dtype=torch.float64)
    kind = (torch.arange(n) % 4 == 0).to(torch.int8) * WALL
    v = torch.randn(n, dim, generator=g, dtype=torch.float64)
    p = torch.randn(n, generator=g, dtype=torch.float64)
    return make_state(x, rho0=1000.0, dx=0.01, kind=kind, v=v, p=p).replace(t=t)


def _run(path, n_frames: int = 3, n: int = 40, consolidate: bool = True, **kw):
    """A run file with ``n_frames`` frames, a solver series with units and a segment row."""
    states = [_state(n, t=0.1 * k, seed=k) for k in range(n_frames)]
    w = RunWriter(path, config_yaml=CONFIG, fsync=False, **kw)
    for k, s in enumerate(states):
        w.write_frame(s, extra_fields={"speed": s.v.norm(dim=1)})
        w.write_series("solver", {"t": s.t, "iterations": 3 + k, "residual": 1e-9})
    w.write_series(
        "segments", {"t_start": 0.0, "t_stop": 0.2, "step_start": 0, "step_stop": 2, "seconds": 1.5}
    )
    if consolidate:
        w.close()
    else:
        w.flush()
    return path, states


# ---------------------------------------------------------------------------------- frames
@pytest.mark.parametrize("consolidate", [True, False], ids=["consolidated", "linked"])
def test_frames_and_times(tmp_path, consolidate):
    path, states = _run(tmp_path / "case.h5", consolidate=consolidate)
    with RunFile(path) as rf:
        assert rf.is_linked() is not consolidate
        assert rf.frames() == ["000000", "000001", "000002"] and len(rf) == rf.n_frames == 3
        np.testing.assert_allclose(rf.times(), [0.0, 0.1, 0.2])
        fr = rf.frame(-1)
        assert set(fr) == {"x", "v", "p", "rho", "kind", "id", "speed", "t"}
        np.testing.assert_array_equal(fr["x"], states[2].x.numpy())
        assert fr["t"] == pytest.approx(0.2)
        some = rf.frame("000001", fields=("x", "kind", "m"))  # m is not in the file
        assert set(some) == {"x", "kind", "t"} and some["kind"].dtype == np.int8
        shapes = rf.frame_fields(0)
        assert shapes["x"][0] == (40, 2) and shapes["p"][0] == (40,)
        assert shapes["id"][1] == np.int64
        with pytest.raises(KeyError, match="no frame"):
            rf.frame("000009")


def test_series_config_and_attributes(tmp_path):
    path, _ = _run(tmp_path / "case.h5", metadata={"units_note": "SI"})
    with h5py.File(path, "a") as f:  # a units attribute, as the probes carry
        f["solver"]["residual"].attrs["units"] = "1"
    with RunFile(path) as rf:
        assert rf.series_groups() == ["segments", "solver"]
        assert rf.has_series("solver") and rf.has_series("/segments")
        assert not rf.has_series("probes") and not rf.has_series("frames")
        sv = rf.series("solver")
        assert sv["iterations"].tolist() == [3, 4, 5]
        assert rf.series_units("solver") == {"residual": "1"}
        assert rf.series("segments")["seconds"].tolist() == [1.5]
        with pytest.raises(KeyError, match="available"):
            rf.series("probes")
        assert rf.config == CONFIG and rf.attrs["units_note"] == "SI"
        assert rf.scene == "dam_break"  # from the config (the attribute is empty)
        assert rf.dim == 2 and rf.stem == "case" and rf.ranks == 1 and rf.rank is None


def test_scene_name_from_attribute_config_or_stem(tmp_path):
    path, _ = _run(tmp_path / "a.h5", metadata={"scene": "tank"})
    with RunFile(path) as rf:
        assert rf.scene == "tank"
    with h5py.File(path, "a") as f:
        f.attrs["scene"] = ""
        f.attrs["config"] = "scene: [unclosed\n"  # not YAML: no scene name in it
    with RunFile(path) as rf:
        assert rf.scene == "a"


def test_folder_and_xdmf_open_the_run_file(tmp_path):
    path, states = _run(tmp_path / "run" / "case.h5")
    assert run_paths(tmp_path / "run") == [path]
    assert run_paths(path.with_suffix(".xdmf")) == [path]
    for where in (tmp_path / "run", path.with_suffix(".xdmf")):
        with RunFile(where) as rf:
            assert rf.path == path and rf.n_frames == 3


def test_unreadable_frame_is_an_error_or_skipped(tmp_path):
    path, _ = _run(tmp_path / "live.h5", consolidate=False)
    (tmp_path / "live.frames" / "000001.h5").unlink()  # its file went away
    with RunFile(path) as rf:
        assert rf.n_frames == 3
        with pytest.raises(RunFileError, match="000001.*cannot be read"):
            rf.frame(1)
    with pytest.warns(UserWarning, match="skipping unreadable frame /frames/000001"):
        rf = RunFile(path, skip_unreadable=True)
    with rf:
        assert rf.frames() == ["000000", "000002"]


# ---------------------------------------------------------------------------------- per rank
def _rank_set(folder, n_frames: int = 2):
    """Two per-rank files (rank 0 with the series) and the serial file of the same states."""
    serial = []
    writers = [
        RunWriter(
            folder / f"case.rank{r}.h5",
            config_yaml=CONFIG,
            metadata={"rank": r, "ranks": 2},
            fsync=False,
        )
        for r in range(2)
    ]
    for k in range(n_frames):
        s = _state(30, t=0.1 * k, seed=k)
        serial.append(s)
        mine = torch.arange(s.n) % 3 == 0  # rank 1 owns every third particle
        for r, w in enumerate(writers):
            w.write_frame(s.select(~mine if r == 0 else mine))
        writers[0].write_series("solver", {"t": s.t, "iterations": k})
    paths = [w.close(xdmf=False) for w in writers]
    return paths, serial


def test_per_rank_set_is_assembled_in_id_order(tmp_path):
    paths, serial = _rank_set(tmp_path)
    xdmf = write_xdmf_ranks(paths, tmp_path / "case.xdmf", fsync=False)
    assert run_paths(tmp_path) == paths and run_paths(xdmf) == paths
    for where in (tmp_path, xdmf):
        with RunFile(where) as rf:
            assert rf.ranks == 2 and rf.rank is None and rf.stem == "case"
            assert rf.n_frames == 2 and rf.frame_fields(1)["x"][0] == (30, 2)
            for k, s in enumerate(serial):
                fr = rf.frame(k)
                order = torch.argsort(s.id)
                np.testing.assert_array_equal(fr["id"], s.id[order].numpy())
                np.testing.assert_array_equal(fr["x"], s.x[order].numpy())
                np.testing.assert_array_equal(fr["p"], s.p[order].numpy())
                assert set(rf.frame(k, fields=("p",))) == {"p", "t"}
            assert rf.series("solver")["iterations"].tolist() == [0, 1]  # rank 0's
    with RunFile(paths[1]) as rf:  # one rank's file alone: flagged, its own particles
        assert rf.rank == 1 and rf.ranks == 1
        assert rf.frame(0)["x"].shape == (10, 2)


def test_per_rank_frames_that_differ_are_refused(tmp_path):
    paths, _ = _rank_set(tmp_path)
    with h5py.File(paths[1], "a") as f:
        del f["frames"]["000001"]
    with pytest.raises(RunFileError, match="frames differ"):
        RunFile(tmp_path)


# ---------------------------------------------------------------------------------- errors
def _truncated(tmp_path):
    path, _ = _run(tmp_path / "cut.h5", n=2000)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def _bad_files(tmp_path):
    (tmp_path / "random.h5").write_bytes(np.random.default_rng(0).bytes(4096))
    (tmp_path / "empty.h5").write_bytes(b"")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["data"] = np.zeros(3)
    return {
        "random.h5": "no HDF5 signature",
        "empty.h5": "no HDF5 signature",
        "other.h5": "no /frames group",
        _truncated(tmp_path).name: "truncated or corrupt",
    }


def test_missing_paths_are_not_found_errors(tmp_path):
    with pytest.raises(RunFileNotFoundError, match="does not exist") as err:
        RunFile(tmp_path / "nope.h5")
    assert isinstance(err.value, FileNotFoundError) and err.value.path == tmp_path / "nope.h5"
    (tmp_path / "empty_run").mkdir()
    with pytest.raises(RunFileNotFoundError, match="no .h5 run file"):
        RunFile(tmp_path / "empty_run")
    (tmp_path / "lone.xdmf").write_text("<Xdmf/>")
    with pytest.raises(RunFileNotFoundError, match="lone.h5"):
        RunFile(tmp_path / "lone.xdmf")


def test_corrupt_truncated_and_random_files_raise_run_file_error(tmp_path):
    for name, problem in _bad_files(tmp_path).items():
        with pytest.raises(RunFileError, match=problem) as err:
            RunFile(tmp_path / name)
        assert err.value.path == tmp_path / name and str(tmp_path / name) in str(err.value)
        assert isinstance(err.value, ValueError)


def test_validate_and_viz_report_bad_files_in_one_line(tmp_path, capsys):
    """``python -m torchsph.validate lobovsky FILE`` on a corrupt, truncated or random file:
    one line naming the file and the problem, exit 2 (issue 24, item 9); viz likewise, exit 1."""
    for name, problem in _bad_files(tmp_path).items():
        assert validate.main(["lobovsky", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("torchsph.validate: error:") and len(err.splitlines()) == 1
        assert name in err and problem in err
        assert viz.main(["report", str(tmp_path / name)]) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and name in err and problem in err


def test_validate_refuses_a_run_that_is_not_a_dam_break(tmp_path, capsys):
    path, _ = _run(tmp_path / "case.h5")
    with h5py.File(path, "a") as f:
        pr = f.create_group("probes")
        pr["t"] = np.zeros(2)
    assert validate.main(["lobovsky", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "config lacks scene.H" in err
