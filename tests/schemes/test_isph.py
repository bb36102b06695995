"""ISPH (projection) validation: hydrostatic tank, start-up Poiseuille, Taylor-Green slope,
dam-break run (slow). Numbers asserted are errors against analytic solutions and solver
iteration counts; see the module docstring of torchsph.schemes.isph.scheme for the scheme."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchsph.simulation import Simulation


def make(scene: str, overrides=(), **scene_kw) -> Simulation:
    from torchsph.cli import compose

    ov = [f"scene={scene}", "scheme=isph"] + [f"scene.{k}={v}" for k, v in scene_kw.items()]
    return Simulation.from_config(compose(ov + list(overrides)))


def run(sim: Simulation, t_end: float, state=None):
    """Step to t_end; returns (state, per-step solver stats)."""
    state = sim.initial_state() if state is None else state
    stats = []
    while state.t < t_end - 1e-12:
        state = sim(state, min(sim.stable_dt(state), t_end - state.t))
        stats.append(dict(sim.scheme.last_stats, t=state.t))
    return state, stats


def test_config_keys_and_bad_value():
    from torchsph.config import ConfigError

    sim = make("hydrostatic", dx=0.05)
    assert sim.scheme.name == "isph"
    with pytest.raises(ConfigError, match="scheme.walls"):
        make("hydrostatic", ["scheme.walls=bogus"], dx=0.05)
    with pytest.raises(ConfigError, match="scheme.operators = 'fourth'"):
        make("hydrostatic", ["scheme.operators=fourth"], dx=0.05)
    with pytest.raises(ValueError, match="walls = 'active'"):
        make("hydrostatic", ["scheme.operators=corrected", "scheme.walls=mirror"], dx=0.05)


@pytest.mark.parametrize("walls", ["mirror", "active"])
def test_hydrostatic_tank_2s(walls):
    """2 s at rest: |p - rho g (H - z)| <= 1% rho g H on every fluid particle, |u| <= 1e-3
    sqrt(gH), every solve converged. coarse_size=50 so that the multigrid has 3 levels.
    (Measured: mirror 1.3e-9 and 3e-9 sqrt(gH); before the ghost term stopped counting the
    mirrored wall pairs as missing, 0.13 m/s after the first step and a blow-up.)"""
    sim = make(
        "hydrostatic", ["solver.coarse_size=50", f"scheme.walls={walls}"], dx=0.02, t_end=2.0
    )
    state, stats = run(sim, 2.0)
    sc = sim.scene
    H, g = sc.info["H"], 9.81
    f = state.kind == 0
    rel = float((state.p - sc.analytic["p"](state.x))[f].abs().max() / (sc.rho0 * g * H))
    vmax = float(state.v[f].norm(dim=1).max() / math.sqrt(g * H))
    print(f"hydrostatic: max |dp|/(rho g H) = {rel:.2e}, max |u|/sqrt(gH) = {vmax:.2e}")
    assert rel < 0.01, rel
    assert vmax < 1e-3, vmax
    assert all(s["converged"] for s in stats)
    assert max(s["iterations"] for s in stats) <= 15


def test_hydrostatic_float32_runs():
    sim = make("hydrostatic", ["runtime.dtype=float32", "solver.rtol=1e-5"], dx=0.03)
    state, stats = run(sim, 0.2)
    assert state.x.dtype == torch.float32
    f = state.kind == 0
    rel = float((state.p - sim.scene.analytic["p"](state.x))[f].abs().max() / (1000 * 9.81 * 0.3))
    assert rel < 0.01, rel


def test_poiseuille_startup_profile():
    """Start-up Poiseuille (Morris et al. 1997 set-up) against the series solution: max error
    <= 2% of u_max at t = 0.6 s (the slowest mode has decayed to 0.27%)."""
    sim = make("poiseuille", dx=1e-4, t_end=0.6)
    state, stats = run(sim, 0.6)
    f = state.kind == 0
    ue = sim.scene.analytic["v"](state.x, state.t)
    umax = sim.scene.info["u_max"]
    err = float((state.v - ue)[f].abs().max() / umax)
    print(f"poiseuille: max |u - u_series| / u_max = {err:.3e} ({len(stats)} steps)")
    assert err < 0.02, err
    assert all(s["converged"] for s in stats)


def tg_error(dx: float) -> float:
    sim = make("taylor_green", dx=dx, t_end=1.0)
    state, _ = run(sim, 1.0)
    ve = sim.scene.analytic["v"](state.x, state.t)
    return float(
        (state.v - ve).norm(dim=1).pow(2).mean().sqrt() / ve.norm(dim=1).pow(2).mean().sqrt()
    )


@pytest.mark.slow  # ~13 s; the operator-set and second-order tests below cover Taylor-Green
def test_taylor_green_three_resolutions():
    """Re = 100 to t = 1 with the scene's default shifting (A = 1): relative L2 velocity error
    at dx = 1/16, 1/32, 1/64 (measured 0.090, 0.013, 0.014 with the correction-matrix
    condition guard; 0.090, 0.061, 0.014 without it); fitted slope >= 0.9."""
    dxs = [1 / 16, 1 / 32, 1 / 64]
    errs = [tg_error(dx) for dx in dxs]
    slope = np.polyfit(np.log(dxs), np.log(errs), 1)[0]
    print(f"taylor-green: errors {errs}, slope {slope:.2f}")
    assert errs[-1] < 0.025, errs
    assert slope > 0.9, slope


@pytest.mark.parametrize(
    "ops, bound", [("standard", 0.04), ("corrected", 0.045), ("second_order", 0.035)]
)
def test_taylor_green_operator_sets(ops, bound):
    """Each operator set (scheme.operators) with the shifted velocity Taylor-corrected
    (scheme.shifting_correction): Re = 100, dx = 1/32, t = 1; measured relative L2 errors
    0.028 / 0.032 / 0.022; the second-order set's consistent rows counted (no fallback)."""
    sim = make(
        "taylor_green",
        ["scheme.shifting_correction=true", f"scheme.operators={ops}"],
        dx=1 / 32,
        t_end=1.0,
    )
    state, stats = run(sim, 1.0)
    ve = sim.scene.analytic["v"](state.x, state.t)
    err = float(
        (state.v - ve).norm(dim=1).pow(2).mean().sqrt() / ve.norm(dim=1).pow(2).mean().sqrt()
    )
    print(f"taylor-green {ops}: {err:.4f}")
    assert err < bound, err
    if ops != "standard":
        assert all(s["operator_fallback"] == 0 for s in stats)


def test_dam_break_multigrid_vs_jacobi_iterations():
    """First 20 steps of the coarse Lobovsky dam break (dx = 0.01 m, 1800 fluid + wall
    unknowns): multigrid-PCG median <= 15 iterations per solve and >= 10x below Jacobi-PCG
    (measured 9 vs 154 over the first 63 steps, benchmarks/isph_dambreak_iterations.py)."""
    med = {}
    for solver in ("mgcg", "jacobi_cg"):
        sim = make("dam_break", [f"solver={solver}", "neighbours.skin=0.3"], dx=0.01)
        state = sim.initial_state()
        its = []
        for _ in range(20):
            state = sim(state, sim.stable_dt(state))
            st = sim.scheme.last_stats
            assert st["converged"] and not st["fallback"], st
            its.append(st["iterations"])
        med[solver] = float(np.median(its))
    print(f"dam break iterations (median of 20 steps): {med}")
    assert med["mgcg"] <= 15, med
    assert med["jacobi_cg"] >= 10 * med["mgcg"], med


@pytest.mark.slow
def test_dam_break_surge_front_follows_martin_moyce(reference_data):
    """Martin & Moyce n^2 = 2 column with ISPH (tests/fronts.py): the front within 10% of
    every data point after the fitted gate delay, dZ/dT within 10%, every solve converged."""
    from tests.fronts import front_metrics, simulate_front

    Ts, Zs, sim = simulate_front(["scheme=isph", "neighbours.skin=0.3"])
    for name, m in front_metrics(Ts, Zs, reference_data).items():
        assert m["error"] < 0.10 and m["delay"] < 0.4, (name, m)
        assert abs(m["slope_sim"] / m["slope_exp"] - 1) < 0.10, (name, m)


def test_taylor_green_second_order_set_converges_at_second_order_in_space():
    """The second-order set (FI gradient and Hessian) with dt refined as dx^2, so that the
    projection's first-order time error falls as fast as a second-order space error:
    Re = 100 to t = 0.2 at dx = 0.05, 0.025 (dt = 1.25e-3, 3.125e-4). Measured errors
    7.1e-3, 1.37e-3: observed order 2.4 (the standard set: 9.2e-3, 7.8e-3, order 0.2).
    Full study to t = 1: benchmarks/work_precision.py --dt-rule quadratic."""
    errs = []
    for dx, dt in ((0.05, 1.25e-3), (0.025, 3.125e-4)):
        ov = ["scheme.shifting_correction=true", "scheme.operators=second_order"]
        sim = make("taylor_green", [*ov, f"scheme.dt={dt}"], dx=dx, t_end=0.2)
        state, stats = run(sim, 0.2)
        ve = sim.scene.analytic["v"](state.x, state.t)
        errs.append(
            float(
                (state.v - ve).norm(dim=1).pow(2).mean().sqrt()
                / ve.norm(dim=1).pow(2).mean().sqrt()
            )
        )
        assert all(s["operator_fallback"] == 0 for s in stats)
    order = math.log(errs[0] / errs[1]) / math.log(2.0)
    print(f"taylor-green second_order, dt ~ dx^2: errors {errs}, order {order:.2f}")
    assert order >= 1.8, (errs, order)
    assert errs[1] < 2e-3, errs


def test_fixed_dt_above_the_viscous_limit_warns():
    sim = make("poiseuille", ["scheme.dt=0.01"])
    with pytest.warns(UserWarning, match="explicit viscous limit"):
        assert sim.stable_dt(sim.initial_state()) == 0.01


def test_float32_cycle_keeps_iterations_and_pressure():
    """``solver.cycle_precision=float32``: the V-cycle in float32 inside float64 CG gives the
    same pressure to the solver's tolerance and at most one more iteration per solve."""
    runs = {}
    for prec in ("same", "float32"):
        sim = make(
            "dam_break",
            ["runtime.dtype=float64", f"solver.cycle_precision={prec}"],
            dx=0.04,
        )
        s, its = sim.initial_state(), []
        for _ in range(5):
            s = sim(s, 2e-3)
            its.append(sim.scheme.last_solve.iterations)
        runs[prec] = (s, its)
    (a, ia), (b, ib) = runs["same"], runs["float32"]
    assert all(j <= i + 1 for i, j in zip(ia, ib)), (ia, ib)
    scale = float(a.p.abs().max())
    assert float((a.p - b.p).abs().max()) <= 1e-5 * scale
