"""Tests for torchsph.viz: plot / animate / report on small synthetic run files."""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from PIL import Image  # noqa: E402

from torchsph import viz  # noqa: E402
from torchsph.viz import movie  # noqa: E402
from torchsph.viz.render import WALL_RGBA, particle_spacing  # noqa: E402
from torchsph.viz.source import open_run  # noqa: E402
from torchsph.viz.timeseries import frame_series  # noqa: E402

GREY = round(WALL_RGBA[0] * 255)


# --------------------------------------------------------------------------------------
# synthetic run files
# --------------------------------------------------------------------------------------


def _dam_break_2d(dx=0.05):
    """Water column 1 x 0.5 m in a 2 x 1 m tank with 3 layers of wall particles."""
    xs = (np.arange(int(1.0 / dx)) + 0.5) * dx
    ys = (np.arange(int(0.5 / dx)) + 0.5) * dx
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    fluid = np.stack([X.ravel(), Y.ravel()], -1)
    walls = []
    bx = (np.arange(-3, int(2.0 / dx) + 3) + 0.5) * dx
    by = (np.arange(int(1.0 / dx)) + 0.5) * dx
    for k in range(3):
        o = (k + 0.5) * dx
        walls += [
            np.stack([bx, np.full_like(bx, -o)], -1),
            np.stack([np.full_like(by, -o), by], -1),
            np.stack([np.full_like(by, 2.0 + o), by], -1),
        ]
    wall = np.concatenate(walls)
    kind = np.r_[np.zeros(len(fluid), np.int8), np.ones(len(wall), np.int8)]
    return np.concatenate([fluid, wall]), kind


def _dam_break_3d(dx=0.1):
    xs = (np.arange(int(1.0 / dx)) + 0.5) * dx
    ys = (np.arange(int(0.5 / dx)) + 0.5) * dx
    zs = (np.arange(int(0.6 / dx)) + 0.5) * dx
    fluid = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    bx = (np.arange(-2, int(2.0 / dx) + 2) + 0.5) * dx
    bz = (np.arange(-2, int(0.6 / dx) + 2) + 0.5) * dx
    X, Z = np.meshgrid(bx, bz, indexing="ij")
    floor = [np.stack([X.ravel(), np.full(X.size, -(k + 0.5) * dx), Z.ravel()], -1) for k in (0, 1)]
    wall = np.concatenate(floor)
    kind = np.r_[np.zeros(len(fluid), np.int8), np.ones(len(wall), np.int8)]
    return np.concatenate([fluid, wall]), kind


def _write_frame(g, x, kind, t, k):
    fl = kind == 0
    xt = x.copy()
    xt[fl, 0] += 0.4 * t * xt[fl, 1]  # the column leans as it collapses
    v = np.zeros_like(x)
    v[fl, 0] = (0.5 + k) * x[fl, 1] + 0.1 * x[fl, 0]
    v[fl, 1] = -0.2 * x[fl, 0]
    p = np.where(fl, 1000.0 * 9.81 * (0.5 - x[:, 1]).clip(0), 0.0)
    g["x"], g["v"], g["p"] = xt, v, p
    g["rho"] = 1000.0 + p / 1e4
    g["kind"], g["id"] = kind, np.arange(len(x))
    g.attrs["t"] = t


def make_run(
    path,
    dim=2,
    nframes=3,
    solver=True,
    diagnostics=False,
    probes=False,
    external=False,
    scene_attr=False,
):
    x, kind = _dam_break_2d() if dim == 2 else _dam_break_3d()
    with h5py.File(path, "w") as f:
        f.attrs["config"] = "scene:\n  name: dam_break_test\n  dx: 0.05\nsolver:\n  tol: 1e-8\n"
        f.attrs["dim"] = dim
        if scene_attr:
            f.attrs["scene"] = "scene_from_attr"
        fr = f.create_group("frames")
        for k in range(nframes):
            name = f"{k:06d}"
            if external:
                ext = path.with_name(f"{path.stem}_{name}.h5")
                with h5py.File(ext, "w") as e:
                    _write_frame(e, x, kind, 0.1 * k, k)
                fr[name] = h5py.ExternalLink(ext.name, "/")
            else:
                _write_frame(fr.create_group(name), x, kind, 0.1 * k, k)
        ns = 40
        steps = np.arange(ns)
        if solver:
            s = f.create_group("solver")
            s["t"] = np.linspace(0.0, 0.1 * (nframes - 1), ns)
            s["dt"] = 5e-3 * (1 + 0.2 * np.sin(steps))
            s["iterations"] = 5 + steps % 7
            s["residual"] = 1e-8 * (1 + steps % 3)
            s["seconds"] = 0.01 + 0.001 * (steps % 5)
        if diagnostics:
            d = f.create_group("diagnostics")
            d["t"] = np.linspace(0.0, 0.2, ns)
            d["kinetic_energy"] = 0.5 * steps / ns
            d["mass"] = np.full(ns, 500.0)
            d["dt"] = np.full(ns, 5e-3)
        if probes:
            pr = f.create_group("probes")
            pr["t"] = np.linspace(0.0, 0.2, ns)
            for i in range(2):
                pr[f"P{i + 1}"] = 1000 * np.sin(steps / 5 + i)
                pr[f"P{i + 1}"].attrs["units"] = "Pa"
            pr["H1"] = 0.3 + 0.01 * steps
            pr["H1"].attrs["units"] = "m"
    return path


@pytest.fixture
def run2d(tmp_path):
    return make_run(tmp_path / "dam2d.h5")


@pytest.fixture
def run3d(tmp_path):
    return make_run(tmp_path / "dam3d.h5", dim=3, solver=False, scene_attr=True)


def _image(path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _n_colours(a: np.ndarray) -> int:
    rgb = a.reshape(-1, 3).astype(np.int32)
    return len(np.unique((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]))


def _has_grey(a: np.ndarray) -> bool:
    return bool(np.all(np.abs(a.astype(int) - GREY) <= 2, axis=-1).sum() > 20)


# --------------------------------------------------------------------------------------
# plot
# --------------------------------------------------------------------------------------


def test_plot_default_output(run2d, capsys):
    assert viz.main(["plot", str(run2d)]) == 0
    out = run2d.with_name("dam2d_frame2_speed.png")
    assert capsys.readouterr().out.strip() == str(out)
    a = _image(out)
    assert _n_colours(a) > 10
    assert _has_grey(a)  # walls drawn in grey


def test_plot_size_dpi_fields(run2d, tmp_path):
    for field in ("speed", "p", "rho", "id", "vx", "vy"):
        out = tmp_path / f"img_{field}.png"
        rc = viz.main(
            ["plot", str(run2d), "--field", field, "--frame", "0", "--out", str(out)]
            + ["--size", "5", "3", "--dpi", "60"]
        )
        assert rc == 0
        a = _image(out)
        assert a.shape[:2] == (180, 300)
        assert _n_colours(a) > 5, field


def test_plot_by_time_picks_nearest_frame(run2d, capsys):
    assert viz.main(["plot", str(run2d), "--t", "0.11", "--field", "p"]) == 0
    assert capsys.readouterr().out.strip().endswith("dam2d_frame1_p.png")


def test_plot_frame_python_api(run2d, tmp_path):
    out = viz.plot_frame(run2d, field="vx", frame=-1, out=tmp_path / "sub" / "a.png")
    assert isinstance(out, Path) and out.exists()
    out2 = viz.plot_frame(run2d, t=0.0)
    assert out2 == run2d.with_name("dam2d_frame0_speed.png") and out2.exists()


def test_plot_scatter_method(run2d, tmp_path):
    out = tmp_path / "sc.png"
    assert viz.main(["plot", str(run2d), "--method", "scatter", "--out", str(out)]) == 0
    assert _n_colours(_image(out)) > 10


def test_plot_3d_slice_and_projection(run3d, tmp_path):
    a = tmp_path / "slice.png"
    b = tmp_path / "proj.png"
    c = tmp_path / "side.png"
    assert viz.main(["plot", str(run3d), "--field", "vz", "--out", str(a)]) == 0
    assert viz.main(["plot", str(run3d), "--project", "--out", str(b), "--size", "4", "3"]) == 0
    rc = viz.main(["plot", str(run3d), "--normal", "y", "--slice", "0.2", "--out", str(c)])
    assert rc == 0
    for p in (a, b, c):
        assert _n_colours(_image(p)) > 5
    assert _image(b).shape[:2] == (450, 600)  # default dpi 150 * size


def test_plot_external_links_and_dangling_frame(tmp_path):
    run = make_run(tmp_path / "ext.h5", external=True)
    with h5py.File(run, "a") as f:  # a frame still being written: link target missing
        f["frames"]["000003"] = h5py.ExternalLink("ext_000003.h5", "/")
    with pytest.warns(UserWarning, match="000003"):
        out = viz.plot_frame(run, field="p")
    assert out.name == "ext_frame2_p.png" and out.exists()


def test_scene_name_fallbacks(tmp_path, run3d):
    run = make_run(tmp_path / "a.h5")
    with open_run(run) as r:
        assert r.scene == "dam_break_test"  # from the config YAML
    with open_run(run3d) as r:
        assert r.scene == "scene_from_attr" and r.dim == 3
    with h5py.File(run, "a") as f:
        del f.attrs["config"]
    with open_run(run) as r:
        assert r.scene == "a"  # file stem


def test_spacing_estimate():
    x, kind = _dam_break_2d(dx=0.02)
    assert particle_spacing(x[kind == 0]) == pytest.approx(0.02, rel=0.15)
    x, kind = _dam_break_3d(dx=0.05)
    assert particle_spacing(x[kind == 0]) == pytest.approx(0.05, rel=0.2)


# --------------------------------------------------------------------------------------
# animate
# --------------------------------------------------------------------------------------


def test_animate_gif(run2d, tmp_path, capsys):
    out = tmp_path / "movie.gif"
    rc = viz.main(
        ["animate", str(run2d), "--field", "p", "--out", str(out), "--fps", "5"]
        + ["--size", "4", "3", "--dpi", "50"]
    )
    assert rc == 0
    assert capsys.readouterr().out.strip() == str(out)
    with Image.open(out) as im:
        assert im.size == (200, 150)
        assert im.n_frames == 3
        im.seek(2)
        assert _n_colours(np.asarray(im.convert("RGB"))) > 5


def test_animate_python_api_default_name(run3d):
    out = viz.animate(run3d, field="speed", fps=4, progress=False)
    assert out == run3d.with_name("dam3d_speed.gif") and out.exists()


def test_animate_mp4_needs_ffmpeg(run2d, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(movie.shutil, "which", lambda name: None)
    assert viz.main(["animate", str(run2d), "--out", str(tmp_path / "m.mp4")]) != 0
    assert "ffmpeg" in capsys.readouterr().err


def test_animate_bad_format(run2d, tmp_path, capsys):
    assert viz.main(["animate", str(run2d), "--out", str(tmp_path / "m.avi")]) != 0
    assert ".gif" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------


def test_report_with_solver(run2d, capsys):
    assert viz.main(["report", str(run2d)]) == 0
    out = run2d.with_name("dam2d_report.png")
    assert capsys.readouterr().out.strip() == str(out)
    a = _image(out)
    assert a.shape[0] > 300 and _n_colours(a) > 10


def test_report_all_groups(tmp_path):
    run = make_run(tmp_path / "full.h5", diagnostics=True, probes=True)
    out = viz.report(run, out=tmp_path / "r.png", dpi=50)
    assert out.exists() and _n_colours(_image(out)) > 10


def test_report_frames_only(tmp_path):
    run = make_run(tmp_path / "bare.h5", solver=False)
    panels = None
    with open_run(run) as r:
        panels = frame_series(r)
        assert {p["name"] for p in panels} >= {"ke", "nfluid"}
        assert len(panels[0]["y"]) == 3
    out = viz.report(run)
    assert out == run.with_name("bare_report.png")
    assert _n_colours(_image(out)) > 5


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------


def test_missing_file(tmp_path, capsys):
    missing = tmp_path / "nope.h5"
    for cmd in ("plot", "animate", "report"):
        assert viz.main([cmd, str(missing)]) != 0
        err = capsys.readouterr().err
        assert "not found" in err and "nope.h5" in err


def test_not_an_hdf5_file(tmp_path, capsys):
    bad = tmp_path / "run.h5"
    bad.write_text("hello")
    assert viz.main(["plot", str(bad)]) != 0
    assert "not an HDF5" in capsys.readouterr().err
    empty = tmp_path / "empty.h5"
    h5py.File(empty, "w").close()
    assert viz.main(["report", str(empty)]) != 0
    assert "/frames" in capsys.readouterr().err


def test_unknown_field_lists_allowed(run2d, capsys):
    assert viz.main(["plot", str(run2d), "--field", "temperature"]) != 0
    err = capsys.readouterr().err
    assert "temperature" in err and "speed, p, rho, id, vx, vy" in err
    assert viz.main(["animate", str(run2d), "--field", "vz"]) != 0  # 2D run has no vz
    assert "vz" in capsys.readouterr().err


def test_frame_out_of_range(run2d, capsys):
    assert viz.main(["plot", str(run2d), "--frame", "7"]) != 0
    err = capsys.readouterr().err
    assert "frame 7 out of range" in err and "0..2" in err
    assert viz.main(["plot", str(run2d), "--frame", "-4"]) != 0


def test_time_out_of_range(run2d, capsys):
    assert viz.main(["plot", str(run2d), "--t", "5"]) != 0
    err = capsys.readouterr().err
    assert "out of range" in err and "[0, 0.2]" in err


def test_bad_arguments(run2d, capsys):
    assert viz.main(["plot", str(run2d), "--frame", "1", "--t", "0.1"]) != 0
    assert "not allowed" in capsys.readouterr().err
    assert viz.main(["plot", str(run2d), "--dpi", "0"]) != 0
    assert "positive" in capsys.readouterr().err
    assert viz.main(["render", str(run2d)]) != 0
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(viz.VizError, match="out of range"):
        viz.plot_frame(run2d, frame=3)


def test_reads_files_from_the_run_writer(tmp_path):
    """End to end with torchsph.io.RunWriter: linked frames during a run, then consolidated."""
    torch = pytest.importorskip("torch")
    io = pytest.importorskip("torchsph.io")
    from types import SimpleNamespace

    x, kind = _dam_break_2d(dx=0.1)
    n = len(x)
    state = SimpleNamespace(
        x=torch.as_tensor(x),
        v=torch.randn(n, 2, dtype=torch.float64),
        p=torch.rand(n, dtype=torch.float64),
        rho=torch.full((n,), 1000.0, dtype=torch.float64),
        kind=torch.as_tensor(kind),
        id=torch.arange(n),
        t=0.0,
    )
    path = tmp_path / "live.h5"
    w = io.RunWriter(path, config_yaml="scene:\n  name: live_scene\n", fsync=False)
    for k in range(2):
        state.t = 0.1 * k
        w.write_frame(state)
        w.write_series("solver", dict(t=state.t, dt=1e-3, iterations=5 + k, residual=1e-7))
    w.flush()
    assert viz.main(["plot", str(path), "--field", "p", "--dpi", "40"]) == 0  # linked frames
    w.close()
    assert viz.plot_frame(path, frame=0, dpi=40).exists()  # consolidated file
    with open_run(path) as r:
        assert r.scene == "live_scene" and len(r.frames) == 2
