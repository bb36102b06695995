"""Tests of torchsph.io: run files (linked and consolidated), series, XDMF, checkpoints, crashes."""

from __future__ import annotations

import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time
import warnings
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest
import torch

from torchsph.io import (
    CheckpointError,
    RunFile,
    RunWriter,
    load_checkpoint,
    save_checkpoint,
    state_from_dict,
    state_to_dict,
    write_xdmf,
)
from torchsph.state import WALL, ParticleState, make_state

REPO = pathlib.Path(__file__).resolve().parents[2]
CONFIG = "scene: dam_break\nsolver:\n  dt: 1.0e-4\n"


def _state(n: int, dim: int, dtype: torch.dtype, t: float = 0.0, seed: int = 0) -> ParticleState:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dim, generator=g, dtype=dtype)
    kind = (torch.arange(n) % 5 == 0).to(torch.int8) * WALL
    v = torch.randn(n, dim, generator=g, dtype=dtype)
    p = torch.randn(n, generator=g, dtype=dtype)
    s = make_state(x, rho0=1000.0, dx=0.01, kind=kind, v=v, p=p, id_offset=7)
    return s.replace(rho=s.rho + torch.rand(n, generator=g, dtype=dtype), t=t)


def _frames_of(path: pathlib.Path) -> list[str]:
    with h5py.File(path, "r") as f:
        return sorted(f["frames"].keys())


def _links(path: pathlib.Path) -> list:
    with h5py.File(path, "r") as f:
        return [f["frames"].get(n, getlink=True) for n in f["frames"]]


def _check_frame(frame: dict, s: ParticleState, speed: torch.Tensor) -> None:
    np.testing.assert_array_equal(frame["x"], s.x.numpy())
    np.testing.assert_array_equal(frame["v"], s.v.numpy())
    np.testing.assert_array_equal(frame["p"], s.p.numpy())
    np.testing.assert_array_equal(frame["rho"], s.rho.numpy())
    np.testing.assert_array_equal(frame["kind"], s.kind.numpy())
    np.testing.assert_array_equal(frame["id"], s.id.numpy())
    np.testing.assert_array_equal(frame["speed"], speed.numpy())
    assert frame["x"].dtype == s.x.numpy().dtype
    assert frame["kind"].dtype == np.int8 and frame["id"].dtype == np.int64
    assert frame["t"] == s.t


# ---------------------------------------------------------------------------------- frames
@pytest.mark.parametrize("dim", [2, 3])
def test_vectors_stored_with_three_components_read_back_as_written(tmp_path, dim):
    """2-D vectors (v, an extra (N, 2) field) are stored (N, 3) with z = 0 and attribute
    ``components`` = 2 (for ParaView's Glyph); RunFile gives them back (N, 2), bitwise; x, 3-D
    fields and files without the attribute are as written."""
    s = _state(40, dim, torch.float64, t=0.5)
    a = torch.randn(40, dim, dtype=torch.float64)
    with RunWriter(tmp_path / "case.h5", config_yaml=CONFIG, fsync=False) as w:
        w.write_frame(s, extra_fields={"a": a, "speed": s.v.norm(dim=1)})
    with h5py.File(tmp_path / "case.h5", "r") as f:
        g = f["frames/000000"]
        assert g["x"].shape == (40, dim) and "components" not in g["x"].attrs
        for name, want in (("v", s.v), ("a", a)):
            assert g[name].shape == (40, 3)
            np.testing.assert_array_equal(g[name][:, :dim], want.numpy())
            if dim == 2:
                assert g[name].attrs["components"] == 2 and not g[name][:, 2].any()
            else:
                assert "components" not in g[name].attrs
    with RunFile(tmp_path / "case.h5") as rf:
        fields, stored = rf.frame_fields(0), rf.frame_fields(0, stored=True)
        assert fields["v"][0] == fields["a"][0] == fields["x"][0] == (40, dim)
        assert stored["v"][0] == stored["a"][0] == (40, 3) and stored["x"][0] == (40, dim)
        fr = rf.frame(0)
        np.testing.assert_array_equal(fr["v"], s.v.numpy())
        np.testing.assert_array_equal(fr["a"], a.numpy())
        assert fr["v"].flags.c_contiguous
    ranks = tmp_path / "ranks"  # a per-rank set, assembled in id order
    for r in range(2):
        part = s.select(torch.arange(s.n) % 2 == r)
        meta = {"rank": r, "ranks": 2}
        with RunWriter(
            ranks / f"case.rank{r}.h5", config_yaml=CONFIG, metadata=meta, fsync=False
        ) as w:
            w.write_frame(part)
    with RunFile(ranks) as rf:
        assert rf.frame_fields(0)["v"][0] == (40, dim)
        np.testing.assert_array_equal(rf.frame(0)["v"], s.v.numpy())
    with h5py.File(tmp_path / "old.h5", "w") as f:  # written before the padding
        f["frames/000000/x"], f["frames/000000/v"] = s.x.numpy(), s.v.numpy()
        f["frames/000000"].attrs["t"] = 0.5
    with RunFile(tmp_path / "old.h5") as rf:
        np.testing.assert_array_equal(rf.frame(0)["v"], s.v.numpy())
        assert rf.frame_fields(0, stored=True)["v"][0] == (40, dim)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_frames_round_trip_linked_then_consolidated(tmp_path, monkeypatch, dim, dtype):
    path = tmp_path / "run" / "case.h5"
    states = [_state(50 + k, dim, dtype, t=0.125 * k, seed=k) for k in range(3)]
    speeds = [s.v.norm(dim=1) for s in states]
    w = RunWriter(path, config_yaml=CONFIG, metadata={"scene": "dam_break", "rank": 0})
    for k, (s, sp) in enumerate(zip(states, speeds)):
        assert w.write_frame(s, extra_fields={"speed": sp}) == k
    w.flush()
    assert w.n_frames == 3 and w.path == path.absolute()

    # Linked form: external links relative to the main file, readable from another cwd.
    assert all(isinstance(link, h5py.ExternalLink) for link in _links(path))
    assert all(not os.path.isabs(link.filename) for link in _links(path))
    assert (tmp_path / "run" / "case.frames").is_dir()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    with h5py.File(path, "r") as f:
        assert sorted(f["frames"].keys()) == ["000000", "000001", "000002"]
        np.testing.assert_array_equal(f["frames/000002/x"][()], states[2].x.numpy())
        assert f["frames/000001"].attrs["t"] == 0.125
    with RunFile(path) as rf:
        assert rf.is_linked()
        np.testing.assert_array_equal(rf.times(), [0.0, 0.125, 0.25])
        for k in range(3):
            _check_frame(rf.frame(k), states[k], speeds[k])

    assert w.close() == path.absolute()
    assert not (tmp_path / "run" / "case.frames").exists()
    assert not any(isinstance(link, h5py.ExternalLink) for link in _links(path))
    with RunFile(path) as rf:
        assert not rf.is_linked()
        assert rf.frames() == ["000000", "000001", "000002"]
        for k in range(3):
            _check_frame(rf.frame(k), states[k], speeds[k])
        _check_frame(rf.frame("000002"), states[2], speeds[2])
        _check_frame(rf.frame(-1), states[2], speeds[2])
        attrs = rf.attrs
        assert rf.config == CONFIG
        assert attrs["scene"] == "dam_break" and attrs["rank"] == 0
        assert attrs["dim"] == dim and attrs["dtype"] == str(dtype).removeprefix("torch.")
        assert attrs["device"] == "cpu"
        assert attrs["torch_version"] == torch.__version__
        assert attrs["h5py_version"] == h5py.__version__
        assert "torchsph_version" in attrs


def test_frame_fields_extra_and_validation(tmp_path):
    s = _state(20, 2, torch.float64, t=0.5).with_extra(a_prev=torch.ones(20, 2))
    w = RunWriter(tmp_path / "f.h5", config_yaml=CONFIG, fields=("x", "m", "extra.a_prev"))
    w.write_frame(s)
    with pytest.raises(ValueError, match="expected"):
        w.write_frame(s.replace(t=0.6), extra_fields={"bad": torch.zeros(3)})
    with pytest.raises(ValueError, match="time order"):
        w.write_frame(s.replace(t=0.1))
    w.close()
    with RunFile(tmp_path / "f.h5") as rf:
        fr = rf.frame(0)
    assert sorted(fr) == ["extra.a_prev", "m", "t", "x"]
    np.testing.assert_array_equal(fr["extra.a_prev"], np.ones((20, 2)))
    with pytest.raises(ValueError, match="unknown frame field"):
        RunWriter(tmp_path / "g.h5", config_yaml=CONFIG, fields=("x", "nope"))


def test_exception_keeps_linked_form(tmp_path):
    path = tmp_path / "err.h5"
    with pytest.raises(RuntimeError, match="boom"):
        with RunWriter(path, config_yaml=CONFIG) as w:
            w.write_frame(_state(10, 3, torch.float32, t=0.0))
            w.write_series("solver", {"t": 0.0, "iterations": 3})
            raise RuntimeError("boom")
    assert (tmp_path / "err.frames").is_dir()
    with RunFile(path) as rf:
        assert rf.is_linked() and rf.n_frames == 1
        assert rf.series("solver")["iterations"].tolist() == [3]


def test_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        RunFile(tmp_path / "missing.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["data"] = np.zeros(3)
    with pytest.raises(ValueError, match="no /frames"):
        RunFile(tmp_path / "other.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(ValueError, match="not a readable HDF5"):
        RunFile(tmp_path / "junk.h5")


# ---------------------------------------------------------------------------------- series
def test_series_append(tmp_path):
    path = tmp_path / "s.h5"
    w = RunWriter(path, config_yaml=CONFIG)
    for k in range(5):
        w.write_series("solver", {"t": 0.1 * k, "iterations": k, "residual": torch.tensor(2.0**-k)})
        w.write_series("/probes", {"t": 0.1 * k, "p": torch.arange(3.0) + k})
    w.flush()
    with RunFile(path) as rf:
        assert rf.series_groups() == ["probes", "solver"]
        solver = rf.series("solver")
        np.testing.assert_array_equal(solver["iterations"], np.arange(5))
        np.testing.assert_allclose(solver["residual"], 2.0 ** -np.arange(5))
        assert rf.series("probes")["p"].shape == (5, 3)
        with pytest.raises(KeyError, match="available"):
            rf.series("nope")
    with h5py.File(path, "r") as f:
        assert f["solver/t"].maxshape == (None,) and f["probes/p"].maxshape == (None, 3)
    w.write_series("solver", {"t": 0.5, "iterations": 5, "residual": 2.0**-5})
    with pytest.raises(ValueError, match="differ"):
        w.write_series("solver", {"t": 0.6})
    with pytest.raises(ValueError, match="shape"):
        w.write_series("probes", {"t": 0.6, "p": torch.zeros(4)})
    with pytest.raises(ValueError, match="invalid series group"):
        w.write_series("frames", {"t": 0.6})
    w.close()
    with RunFile(path) as rf:
        assert rf.series("solver")["t"].shape == (6,)
        assert rf.series("probes")["p"].shape == (5, 3)


# ---------------------------------------------------------------------------------- XDMF
@pytest.mark.parametrize("dim", [2, 3])
def test_xdmf_valid(tmp_path, dim):
    path = tmp_path / "x.h5"
    with RunWriter(path, config_yaml=CONFIG) as w:
        for k in range(4):
            s = _state(30 + k, dim, torch.float32, t=0.01 * k, seed=k)
            w.write_frame(s, extra_fields={"speed": s.v.norm(dim=1)})
    xdmf = tmp_path / "x.xdmf"
    assert xdmf.is_file() and not (tmp_path / "x.xdmf.tmp").exists()
    assert write_xdmf(path) == xdmf
    root = ET.parse(xdmf).getroot()
    assert root.tag == "Xdmf"
    (collection,) = root.find("Domain").findall("Grid")
    assert collection.get("CollectionType") == "Temporal"
    grids = collection.findall("Grid")
    assert len(grids) == 4
    with h5py.File(path, "r") as f:
        for k, grid in enumerate(grids):
            assert float(grid.find("Time").get("Value")) == pytest.approx(0.01 * k)
            topo = grid.find("Topology")
            assert topo.get("TopologyType") == "Polyvertex"
            assert int(topo.get("NumberOfElements")) == 30 + k
            assert grid.find("Geometry").get("GeometryType") == ("XY" if dim == 2 else "XYZ")
            names = {a.get("Name"): a.get("AttributeType") for a in grid.findall("Attribute")}
            assert names["v"] == "Vector" and names["p"] == "Scalar" and names["rho"] == "Scalar"
            assert "speed" in names
            for item in grid.iter("DataItem"):
                if ":/frames/" not in (item.text or ""):  # the connectivity (a HyperSlab)
                    continue
                fname, dset = item.text.strip().split(":")
                assert fname == "x.h5"
                shape = tuple(int(d) for d in item.get("Dimensions").split())
                assert f[dset].shape == shape


# ---------------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_bit_identical(tmp_path):
    s = _state(64, 3, torch.float64, t=0.123456789).with_extra(
        a_prev=torch.randn(64, 3, dtype=torch.float64)
    )
    s.p[3] = float("nan")
    s.p[4] = -0.0
    payload = {
        "state": s,
        "step": 1234,
        "config": CONFIG,
        "scheme": {"dt_prev": torch.tensor(1e-4, dtype=torch.float64), "iters": [3, 4]},
        "neighbours": {"cell_order": torch.randperm(64)},
        "rng": torch.get_rng_state(),
    }
    path = save_checkpoint(tmp_path / "ck" / "step1234.pt", payload)
    assert not path.with_name(path.name + ".tmp").exists()
    back = load_checkpoint(path)
    assert back["step"] == 1234 and back["config"] == CONFIG and back["version"] == 1
    s2 = state_from_dict(back["state"])
    assert s2.t == s.t
    for name, t in s.tensors().items():
        t2 = s2.tensors()[name]
        assert t2.dtype == t.dtype and t2.shape == t.shape
        assert torch.equal(t2.view(torch.uint8), t.contiguous().view(torch.uint8)), name
    assert torch.equal(back["neighbours"]["cell_order"], payload["neighbours"]["cell_order"])
    assert torch.equal(back["rng"], payload["rng"])
    assert back["scheme"]["iters"] == [3, 4]
    d = state_to_dict(s)
    assert set(d) == {"x", "v", "p", "rho", "m", "kind", "id", "t", "extra"}


def test_checkpoint_corrupt_and_missing(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"state": _state(100, 2, torch.float32), "step": 1})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt") as err:
        load_checkpoint(path)
    assert str(path) in str(err.value)
    path.write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match=str(path)):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist") as err:
        load_checkpoint(tmp_path / "nope.pt")
    assert "nope.pt" in str(err.value)
    torch.save({"state": state_to_dict(_state(4, 2, torch.float32)), "step": 3}, tmp_path / "k.pt")
    with pytest.raises(CheckpointError, match=r"lacks required keys \['version'\]"):
        load_checkpoint(tmp_path / "k.pt")
    assert issubclass(CheckpointError, RuntimeError)
    with pytest.raises(ValueError, match="step"):
        save_checkpoint(tmp_path / "d.pt", {"state": _state(4, 2, torch.float32)})
    with pytest.raises(TypeError, match="numpy"):
        save_checkpoint(tmp_path / "e.pt", {"state": {}, "step": 0, "arr": np.zeros(2)})


# ---------------------------------------------------------------------------------- resume
@pytest.mark.parametrize("consolidated", [True, False])
def test_resume_appends_and_truncates(tmp_path, consolidated):
    path = tmp_path / "r.h5"
    first = [_state(40, 2, torch.float64, t=0.1 * k, seed=k) for k in range(5)]
    w = RunWriter(path, config_yaml=CONFIG, metadata={"scene": "tank"})
    for s in first:
        w.write_frame(s)
        w.write_series("solver", {"t": s.t, "iterations": 1})
    w.close(consolidate=consolidated)

    # Restart from a checkpoint at t = 0.2: frames/rows after it go, the frame at 0.2 is redone.
    w = RunWriter(path, config_yaml=CONFIG + "# restarted\n", resume=True, t_restart=0.2 + 1e-9)
    assert w.n_frames == 3
    with RunFile(path) as rf:  # truncation is on disk already
        assert rf.n_frames == 3 and rf.series("solver")["t"].shape == (3,)
    redo = [_state(40, 2, torch.float64, t=0.1 * k, seed=100 + k) for k in range(2, 6)]
    for s in redo:
        w.write_frame(s)
        w.write_series("solver", {"t": s.t, "iterations": 2})
    w.close()
    with RunFile(path) as rf:
        np.testing.assert_allclose(rf.times(), 0.1 * np.arange(6))
        assert rf.frames() == [f"{k:06d}" for k in range(6)]
        for k in range(2):
            np.testing.assert_array_equal(rf.frame(k)["x"], first[k].x.numpy())
        for k in range(2, 6):
            np.testing.assert_array_equal(rf.frame(k)["x"], redo[k - 2].x.numpy())
        np.testing.assert_array_equal(rf.series("solver")["iterations"], [1, 1, 1, 2, 2, 2, 2])
        assert rf.attrs["scene"] == "tank" and rf.config.endswith("# restarted\n")
        assert not rf.is_linked()
    assert not (tmp_path / "r.frames").exists()

    # open_existing without a restart time keeps everything and appends.
    w = RunWriter.open_existing(path)
    w.write_frame(_state(40, 2, torch.float64, t=0.6))
    w.close()
    with RunFile(path) as rf:
        assert rf.n_frames == 7 and rf.config.endswith("# restarted\n")


# ---------------------------------------------------------------------------------- crashes
N_CRASH = 300


def _die(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGKILL)


def _crash_scenario(mode: str, path: pathlib.Path, ready_fd: int | None) -> None:
    """Write frames to ``path`` and get SIGKILLed: by the parent (``loop``) or at a chosen point."""
    base = make_state(torch.rand(N_CRASH, 2, dtype=torch.float64), rho0=1000.0, dx=0.01)
    w = RunWriter(path, config_yaml="crash: 1\n", metadata={"scene": "crash"})
    if ready_fd is not None:
        os.write(ready_fd, b"r")

    def frame(k):
        p = torch.full((N_CRASH,), float(k), dtype=torch.float64)
        s = base.replace(x=base.x + k, p=p, t=0.1 * k)
        w.write_series("solver", {"t": s.t, "iterations": k, "residual": 1.0 / (k + 1)})
        w.write_frame(s, extra_fields={"speed": s.v.norm(dim=1)})

    if mode == "loop":
        k = 0
        while True:
            frame(k)
            k += 1
    for k in range(6):
        frame(k)
    if mode == "in_copy":  # killed in the middle of consolidation
        orig, calls = h5py.Group.copy, [0]

        def copy(self, *args, **kwargs):
            calls[0] += 1
            if calls[0] == 3:
                _die()
            return orig(self, *args, **kwargs)

        h5py.Group.copy = copy
    elif mode == "before_rmtree":  # consolidated file in place, frames folder not yet removed
        shutil.rmtree = _die
    elif mode == "before_main_replace":  # frame file in place, main file not yet replaced
        orig_replace, calls = os.replace, [0]

        def replace(src, dst):
            calls[0] += 1
            if calls[0] == 2:
                _die()
            return orig_replace(src, dst)

        os.replace = replace
        frame(6)
    w.close()


_CHILD = """
import pathlib, sys
sys.path.insert(0, sys.argv[1])
import test_writer
test_writer._crash_scenario("loop", pathlib.Path(sys.argv[2]), None)
"""


def _assert_readable(path: pathlib.Path) -> int:
    """The main file opens and every frame it lists is complete; returns the frame count."""
    with h5py.File(path, "r") as f:
        names = sorted(f["frames"].keys())
        times = []
        for name in names:
            g = f["frames"][name]
            assert g["x"].shape == (N_CRASH, 2)
            for field in ("v", "p", "rho", "kind", "id", "speed"):
                assert g[field].shape[0] == N_CRASH
            times.append(g.attrs["t"])
            np.testing.assert_array_equal(g["p"][()], np.full(N_CRASH, int(name), dtype=float))
        assert names == [f"{k:06d}" for k in range(len(names))]
        assert np.all(np.diff(times) > 0)
        assert f.attrs["scene"] == "crash"
        if "solver" in f:
            assert f["solver/t"].shape[0] == len(f["solver/iterations"])
    with RunFile(path) as rf:
        for k in range(rf.n_frames):
            rf.frame(k)
    return len(names)


def _resume_once(path: pathlib.Path, n: int) -> None:
    """A restarted run appends to whatever survived, then consolidates cleanly."""
    w = RunWriter(path, config_yaml="crash: 1\n", resume=True)
    assert w.n_frames == n
    s = make_state(torch.zeros(N_CRASH, 2, dtype=torch.float64), rho0=1000.0, dx=0.01)
    s = s.replace(p=torch.full((N_CRASH,), float(n), dtype=torch.float64), t=0.1 * n + 0.05)
    w.write_frame(s, extra_fields={"speed": torch.zeros(N_CRASH, dtype=torch.float64)})
    w.close()
    assert _assert_readable(path) == n + 1
    assert not (path.parent / "run.frames").exists()


def _fork_scenario(mode: str, path: pathlib.Path) -> tuple[int, int]:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: never return into pytest
        code = 3
        try:
            os.close(r)
            _crash_scenario(mode, path, w)
            code = 0
        except BaseException:
            import traceback

            traceback.print_exc()
        finally:
            os._exit(code)
    os.close(w)
    return pid, r


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
@pytest.mark.parametrize(
    "mode, delay",
    [("loop", 0.0), ("loop", 0.004), ("loop", 0.02), ("loop", 0.07), ("loop", 0.2)]
    + [("in_copy", None), ("before_rmtree", None), ("before_main_replace", None)],
)
def test_crash_sigkill_forked(tmp_path, mode, delay):
    path = tmp_path / "run.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # fork with threads (py >= 3.12)
        pid, ready = _fork_scenario(mode, path)
    try:
        assert os.read(ready, 1) == b"r", "child failed before it was ready"
        if delay is not None:
            time.sleep(delay)
            os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
    finally:
        os.close(ready)
    assert os.waitstatus_to_exitcode(status) == -signal.SIGKILL
    n = _assert_readable(path)
    if delay is None:
        assert n == 6
    if delay is not None and delay >= 0.2:
        assert n > 0
    _resume_once(path, n)


def test_crash_sigkill_subprocess(tmp_path):
    """A separate interpreter writing frames in a loop, killed once the file lists 3 frames."""
    path = tmp_path / "run.h5"
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    )
    cmd = [sys.executable, "-c", _CHILD, str(pathlib.Path(__file__).parent), str(path)]
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        n = 0
        while n < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
            if path.exists():
                n = len(_frames_of(path))
        proc.send_signal(signal.SIGKILL)
        rc = proc.wait(timeout=60)
        assert rc == -signal.SIGKILL, proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    n = _assert_readable(path)
    assert n >= 3
    _resume_once(path, n)
