"""The pictures' defaults (issue 25, item 5): a 3D side view titled with its slice position,
the frame time rounded to the frame interval, colour-bar arrows where the range clips, a
per-rank file titled as one rank's particles, the report's grouped panels with units and no
constant series, and the Lobovsky comparison with the experiment on top and the x axis to
``--t-star-max``."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from tests.viz.test_viz import make_run
from torchsph import validate, viz
from torchsph.viz.figure import Canvas, frame_title, time_label
from torchsph.viz.render import (
    colour_extend,
    colour_limits,
    fluid_spacing,
    make_view,
    resolve_slice,
)
from torchsph.viz.source import open_run, read_frame
from torchsph.viz.timeseries import PANELS, panels

# --------------------------------------------------------------------------------------
# plot
# --------------------------------------------------------------------------------------


def test_3d_default_is_a_side_view_titled_with_its_slice(tmp_path):
    run = make_run(tmp_path / "tank3d.h5", dim=3, solver=False)
    view = make_view(None, False, None, None)
    assert view.normal == 1 and not view.project  # normal y: the picture is x-z, z up
    with open_run(run) as r:
        x, wall, _ = read_frame(r, 2, "speed")
        dx = fluid_spacing(x, wall)
        v = resolve_slice(x, wall, 3, view, dx)
        assert v.center == pytest.approx(0.5 * (x[~wall, 1].min() + x[~wall, 1].max()))
        assert v.thickness == pytest.approx(dx)
        title = frame_title(r, 2, 3, v)
    d = max(0, int(np.ceil(-np.log10(dx))) + 1)
    assert f"side view: slice y = {v.center:.{d}f} ± {dx:.{d}f} m" in title
    with open_run(run) as r:
        t_plan = frame_title(
            r, 2, 3, resolve_slice(x, wall, 3, make_view("z", False, 0.3, 0.1), dx)
        )
    assert "plan view: slice z = 0.30 ± 0.10 m" in t_plan
    assert viz.plot_frame(run, out=tmp_path / "side.png").exists()


def test_title_time_is_rounded_to_the_frame_interval(tmp_path):
    assert time_label(0.5001, 0.05) == "t = 0.50 s"
    assert time_label(0.5001, 0.1) == "t = 0.5 s"
    assert time_label(0.04073, 0.02) == "t = 0.04 s"
    assert time_label(1.23456, float("nan")) == "t = 1.235 s"
    run = make_run(tmp_path / "late.h5")
    with h5py.File(run, "a") as f:  # frames written one step after each output time
        for k, name in enumerate(sorted(f["frames"])):
            f["frames"][name].attrs["t"] = 0.1 * k + 1.3e-4
    with open_run(run) as r:
        assert r.frame_interval() == pytest.approx(0.1)
        assert "t = 0.1 s" in frame_title(r, 1, 2, make_view(None, False, None, None))


def test_colour_bar_has_an_arrow_where_the_range_clips():
    vals = np.r_[np.linspace(0.0, 1.0, 1000), 50.0]  # one fast splash particle
    lims = colour_limits("speed", vals)  # 0 .. 99th percentile
    assert colour_extend(vals, lims) == "max"
    lims_p = colour_limits("p", np.r_[-40.0, vals])
    assert colour_extend(np.r_[-40.0, vals], lims_p) == "both"
    assert colour_extend(vals, (0.0, 50.0)) == "neither"
    assert colour_extend(vals, (0.1, 60.0)) == "min"
    cv = Canvas(
        (0, 1, 0, 1), (4, 3), 50, "speed", lims, 2, make_view(None, False, None, None), extend="max"
    )
    assert cv.cbar.extend == "max"


def test_per_rank_file_is_titled_as_one_ranks_particles(tmp_path):
    run = make_run(tmp_path / "dam.rank1.h5")
    with h5py.File(run, "a") as f:
        f.attrs["rank"] = 1
    with open_run(run) as r:
        assert r.rank == 1
        assert "rank 1's particles only" in frame_title(r, 0, 2, make_view(None, False, None, None))
    with open_run(make_run(tmp_path / "whole.h5")) as r:
        assert r.rank is None and "rank" not in frame_title(
            r, 0, 2, make_view(None, False, None, None)
        )


def test_plot_takes_a_run_folder_and_its_xdmf(tmp_path, capsys):
    folder = tmp_path / "run"
    folder.mkdir()
    make_run(folder / "dam.h5")
    (folder / "dam.xdmf").write_text("<Xdmf/>")  # the reader goes to the .h5 beside it
    for arg in (folder, folder / "dam.xdmf"):
        assert viz.main(["plot", str(arg), "--dpi", "40"]) == 0
        assert capsys.readouterr().out.strip() == str(folder / "dam_frame2_speed.png")


# --------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------


def test_report_panels_grouped_with_units_no_constant_series(tmp_path):
    run = make_run(tmp_path / "full.h5", diagnostics=True, probes=True)
    with h5py.File(run, "a") as f:
        f["solver"]["converged"] = np.ones(40, bool)  # a flag that never changed
        f["solver"]["setup_seconds"] = 0.002 + 0.001 * (np.arange(40) % 3)
        f["solver"]["step"] = np.arange(40)
    with open_run(run) as r:
        ps, constant = panels(r)
    by_key = {p["key"]: p for p in ps}
    # the steps' wall time and the set-up share one panel in seconds
    assert [c[0] for c in by_key["wall"]["curves"]] == ["solve (total)", "preconditioner set-up"]
    assert by_key["wall"]["units"] == "s" and by_key["wall"]["log"]
    # the pressure sensors on one panel [Pa], the gauge on another [m]: never Pa and m together
    assert [c[0] for c in by_key["pressure"]["curves"]] == ["P1", "P2"]
    assert by_key["pressure"]["units"] == "Pa" and by_key["level"]["units"] == "m"
    # constant columns (a converged flag, a constant mass) in the footnote, not as panels;
    # step counters nowhere
    assert "mass" not in by_key and "failures" not in by_key
    assert any(c.startswith("converged = True") for c in constant)
    assert "mass = 500 kg" in constant
    names = {c[0] for p in ps for c in p["curves"]}
    assert "step" not in names and "converged" not in names
    # every panel of a known quantity has its units (iterations and residuals have none)
    for p in ps:
        assert p["units"] == PANELS[p["key"]][1]
        assert p["units"] or p["key"] in ("iterations", "residual")
    # panel order: time stepping, linear solve, flow, probes
    order = [p["key"] for p in ps]
    assert order == sorted(order, key=list(PANELS).index)
    assert viz.report(run, out=tmp_path / "r.png", dpi=40).exists()


def test_report_probe_units_from_their_names(tmp_path):
    """A dam break's probes carry no units attribute: S1 is a pressure [Pa], H1 a level [m]."""
    run = make_run(tmp_path / "dam.h5")
    with h5py.File(run, "a") as f:
        pr = f.create_group("probes")
        pr["t"] = np.linspace(0.0, 0.2, 20)
        pr["S1"] = np.linspace(0.0, 3000.0, 20)
        pr["H1"] = np.linspace(0.3, 0.1, 20)
        pr["front"] = np.linspace(0.6, 1.6, 20)
    with open_run(run) as r:
        by_key = {p["key"]: p for p in panels(r)[0]}
    assert by_key["pressure"]["curves"][0][0] == "S1" and by_key["pressure"]["units"] == "Pa"
    assert by_key["level"]["curves"][0][0] == "H1" and by_key["level"]["units"] == "m"
    assert by_key["front"]["units"] == "m"


# --------------------------------------------------------------------------------------
# Lobovsky comparison
# --------------------------------------------------------------------------------------


def _lobovsky_run(path):
    """A dam-break run file with synthetic probes S1-S4 [Pa] and H1-H4 [m] to t = 1.4 s."""
    cfg = "scene:\n  name: dam_break\n  H: 0.3\n  g: 9.81\n  rho0: 1000.0\n  dx: 0.02\nscheme:\n  name: isph\n"
    t = np.linspace(0.0, 1.4, 1401)
    with h5py.File(path, "w") as f:
        f.attrs["config"] = cfg
        f.attrs["dim"] = 2
        g = f.create_group("frames").create_group("000000")
        g["x"], g["kind"] = np.zeros((4, 2)), np.zeros(4, np.int8)
        g.attrs["t"] = 0.0
        pr = f.create_group("probes")
        pr["t"] = t
        for i in range(4):
            pr[f"S{i + 1}"] = 3000.0 * np.exp(-(((t - 0.43) / 0.01) ** 2)) + 2000.0 * (t > 0.43)
            pr[f"H{i + 1}"] = 0.3 * np.clip(1.0 - t, 0.0, 1.0)
    return path


def test_lobovsky_experiment_on_top_and_x_axis_to_t_star_max(tmp_path):
    matplotlib = pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    run = _lobovsky_run(tmp_path / "dam_break.h5")
    m = validate.metrics(run, t_star_max=4.0)
    fig = validate.comparison_figure(run, m)
    try:
        axes = fig.axes
        assert len(axes) == 8
        for ax in axes:
            assert ax.get_xlim() == pytest.approx((0.0, 4.0))
            assert ax.get_legend() is None  # the legend is the figure's, off the data
            model = [
                ln for ln in ax.get_lines() if ln.get_color() == "C0" and len(ln.get_xdata()) > 1
            ]
            exp = [
                ln for ln in ax.get_lines() if matplotlib.colors.same_color(ln.get_color(), "black")
            ]
            assert model and exp
            assert min(ln.get_zorder() for ln in exp) > max(ln.get_zorder() for ln in model)
            assert max(np.max(ln.get_xdata()) for ln in model) <= 4.0
        assert len(fig.legends) == 1
    finally:
        plt.close(fig)
    m8 = validate.metrics(run)
    fig = validate.comparison_figure(run, m8)
    try:
        assert fig.axes[0].get_xlim() == pytest.approx((0.0, validate.T_STAR_MAX))
    finally:
        plt.close(fig)
