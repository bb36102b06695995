"""Probes: hydrostatic wall pressure and water level in a resting tank; dam-break series."""

import json
import math

import h5py
import numpy as np
import pytest
import torch

from torchsph.cli import compose, main
from torchsph.probes import Probes
from torchsph.simulation import Simulation


def test_probes_read_a_resting_tank():
    sim = Simulation.from_config(compose(["scene=hydrostatic", "scene.dx=0.02", "scene.H=0.3"]))
    s = sim.scheme.initialise(sim.initial_state())
    H, W, g, rho = 0.3, sim.scene.info["W"], 9.81, 1000.0
    specs = [
        {"kind": "pressure", "name": "wall", "point": [W, 0.1], "normal": 0, "face": 0.0042},
        {"kind": "level", "name": "level", "x": [0.5 * W], "top": 0.5},
        {"kind": "front", "name": "front", "height": 0.05},
    ]
    pr = Probes(specs, kernel=sim.neighbours.kernel, dx=0.02)
    r = pr.sample(s)
    # interpolation at a wall point from one side: within 2 dx of depth of rho g (H - z)
    assert abs(r["wall"] - rho * g * (H - 0.1)) < rho * g * 2 * 0.02, r
    assert abs(r["level"] - H) < 0.5 * 0.02, r
    assert abs(r["front"] - (W - 0.01)) < 1e-9, r


def test_dam_break_records_probe_series(tmp_path):
    rc = main(
        [
            "scene=dam_break",
            "scene.dx=0.02",
            "scene.t_end=0.02",
            "output.probe_every=0.002",
            "output.progress=false",
            f"hydra.run.dir={tmp_path}",
        ]
    )
    assert rc == 0
    with h5py.File(tmp_path / "dam_break.h5", "r") as f:
        grp = f["probes"]
        names = set(grp.keys())
        assert {"t", "S1", "S2", "S3", "S4", "H1", "H2", "H3", "H4", "front"} <= names
        t = grp["t"][()]
        assert 10 <= len(t) <= 13 and np.all(np.diff(t) > 0)
        # before the front arrives: no pressure on the downstream wall, H1 inside the column
        assert np.all(grp["S1"][()] == 0.0)
        assert abs(grp["H1"][-1] - 0.3) < 0.02
        assert math.isclose(grp["front"][0], 0.6 - 0.01, rel_tol=1e-9)
    assert torch.get_default_dtype() == torch.float32


def _validate_run(tmp_path, dx, t_end, overrides=()):
    from torchsph import validate

    run = tmp_path / "run"
    rc = main(
        [
            "scene=dam_break",
            f"scene.dx={dx}",
            f"scene.t_end={t_end}",
            "output.probe_every=1e-4",
            "output.every=0.1",
            "output.progress=false",
            f"hydra.run.dir={run}",
            *overrides,
        ]
    )
    assert rc == 0
    assert validate.main(["lobovsky", str(run)]) == 0
    import json

    return json.loads((run / "lobovsky_metrics.json").read_text()), run


def test_validate_lobovsky_coarse_through_impact(tmp_path):
    m, run = _validate_run(tmp_path, 0.03, 0.55)
    assert set(m["sensors"]) == {"S1", "S2", "S3", "S4"}
    assert set(m["gauges"]) == {"H1", "H2", "H3", "H4"}
    assert (run / "lobovsky_comparison.png").exists()
    s1 = m["sensors"]["S1"]
    assert s1["peak_P*"] > 0.5 and s1["first_impact_t*"] is not None
    # the front reaches the wall near the experiment's t* (2.44) even this coarse
    assert abs(s1["first_impact_t*"] - s1["exp_first_impact_t*"]) < 0.4
    # the first-impact peak is the run's peak here (the run ends inside the impact window)
    assert 2.0 <= s1["impact_peak_t*"] <= 3.4
    assert s1["impact_peak_P*"] == pytest.approx(s1["peak_P*"])
    # the post-impact plateau (t* 2.8-3.7) is past this run's end; the experiment's is
    # P* 0.90 +- 0.16 at S1 (Fig. 18 run)
    assert s1["plateau_mean_P*"] is None
    assert s1["exp_plateau_mean_P*"] == pytest.approx(0.90, abs=0.01)
    assert s1["exp_plateau_sd_P*"] == pytest.approx(0.16, abs=0.01)
    # the run's cost and particle count come with the metrics (the wall time from /segments)
    r = m["run_summary"]
    assert r["segments"] == 1 and r["wall_seconds"] > 0 and r["wall_complete"]
    assert r["steps"] > 0 and r["n_lost"] >= 0
    assert r["n_fluid"] == int(round(0.6 / 0.03)) * int(round(0.3 / 0.03))
    assert r["n_fluid"] - r["n_fluid_end"] == r["n_lost"]  # the counter matches the frames
    # --t-star-max compares only the start (e.g. of a run that failed later): before the
    # impact no sensor has fired
    from torchsph import validate

    assert validate.main(["lobovsky", str(run), "--t-star-max", "2.0"]) == 0
    m2 = json.loads((run / "lobovsky_metrics.json").read_text())
    assert m2["t_star_end"] <= 2.0 and m2["sensors"]["S1"]["first_impact_t*"] is None


@pytest.mark.slow
@pytest.mark.parametrize(
    "scheme",
    [
        pytest.param(
            "wcsph",
            marks=pytest.mark.xfail(
                reason="S1 peak P* 17.6 at dx = 1 cm (adaptive acoustic step): the explicit "
                "impact rings at the artificial sound speed; the issue's 1-6 window is missed "
                "(measured 2026-12-15; the peaks fall with resolution, 8.3 at 2.5 mm)",
                strict=True,
            ),
        ),
        pytest.param(
            "isph",
            marks=pytest.mark.xfail(
                reason="S1 peak P* 9.67 over the span, 6.13 in the first impact at dx = 1 cm "
                "(adaptive step): above the issue's 1-6 window (measured 2026-12-15, also on "
                "the code of 250ee96; 5.48 at 5 mm)",
                strict=True,
            ),
        ),
        pytest.param(
            "vms",
            marks=pytest.mark.xfail(
                reason="VMS wall pressure at dx = 1 cm is spiky (mirrored walls: S1 peak P* "
                "20.6 in one-step spikes, a fast bed layer arrives at t* = 1.98; the S1 "
                "impulse matches the experiment, 1.24 against 1.23): not solved yet",
                strict=False,
            ),
        ),
    ],
)
def test_validate_lobovsky_dx_001(tmp_path, scheme):
    """The coarse (dx = 1 cm) case to t* = 8 through the comparison tool, every scheme: the
    metrics file is complete and the sensor-1 peak is finite and of the right order."""
    m, _ = _validate_run(tmp_path, 0.01, 1.4, [f"scheme={scheme}", "neighbours.skin=0.3"])
    assert set(m["sensors"]) == {"S1", "S2", "S3", "S4"}
    s1 = m["sensors"]["S1"]
    assert 1.0 < s1["peak_P*"] < 6.0, s1
    assert all(math.isfinite(v["rms_h/H_mean"]) for v in m["gauges"].values())


def test_dry_sensor_does_not_amplify_one_splash_particle():
    """Shepard normalisation alone returns a lone particle's pressure at any sensor within its
    support; with the 1/4 floor a dry sensor 1.5 h from one particle at p = 1e4 Pa reads
    its kernel-weighted share (< 5%), and a particle at the sensor still reads its pressure."""
    from torchsph.kernels import make_kernel
    from torchsph.state import ParticleState

    dx = 0.01
    kernel = make_kernel("quintic_spline", 2, 1.3 * dx)
    spec = [{"kind": "pressure", "name": "S", "point": [1.0, 0.05], "normal": 0, "face": 0.0}]
    pr = Probes(spec, kernel=kernel, dx=dx)
    for dist, lo, hi in ((1.5 * kernel.h, 0.0, 0.05), (0.5 * dx, 0.5, 1.0)):
        x = torch.tensor([[1.0 - dist, 0.05]], dtype=torch.float64)
        one = torch.ones(1, dtype=torch.float64)
        s = ParticleState(
            x=x,
            v=torch.zeros_like(x),
            p=1e4 * one,
            rho=1000 * one,
            m=1000 * dx * dx * one,
            kind=torch.zeros(1, dtype=torch.int8),
            id=torch.zeros(1, dtype=torch.int64),
        )
        r = pr.sample(s)["S"] / 1e4
        assert lo <= r <= hi, (dist, r)


def test_interpolated_level_and_beach_shoreline():
    """The interpolated gauge reads a resting tank's depth to a small fraction of dx; the
    shoreline point of a particle above a 1:2 beach is its normal projection onto it."""
    from torchsph.probes import wet_tip
    from torchsph.state import FLUID, WALL

    sim = Simulation.from_config(compose(["scene=hydrostatic", "scene.dx=0.02", "scene.H=0.3"]))
    s = sim.scheme.initialise(sim.initial_state())
    W = sim.scene.info["W"]
    spec = {"kind": "level", "name": "g", "x": [0.5 * W], "top": 0.5, "interpolate": True}
    r = Probes([spec], kernel=sim.neighbours.kernel, dx=0.02).sample(s)
    assert abs(r["g"] - 0.3) < 0.01 * 0.02, r
    # one fluid particle 0.05 m (normal) above z = (x - 1) / 2 at x = 2, a wall particle higher
    tb = 0.5
    cb, sb = 1 / math.sqrt(1 + tb * tb), tb / math.sqrt(1 + tb * tb)
    x = torch.tensor([[2.0 - 0.05 * sb, 0.5 + 0.05 * cb], [3.0, 2.0]], dtype=torch.float64)
    kind = torch.tensor([FLUID, WALL], dtype=torch.int8)
    xs, zs = wet_tip(x, kind, x_toe=1.0, tan_beta=tb, layer=0.1)
    assert float(xs) == pytest.approx(2.0, abs=1e-12) and float(zs) == pytest.approx(0.5, abs=1e-12)
    _, z_dry = wet_tip(x, kind, x_toe=1.0, tan_beta=tb, layer=0.01)  # the particle too high
    assert z_dry == -math.inf
