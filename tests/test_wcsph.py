"""WCSPH validation: hydrostatic tank, Taylor-Green decay, dam-break surge front."""

import math

import numpy as np
import pytest
import torch

from torchsph.simulation import Simulation


def cfg(scene: dict, scheme: dict | None = None, kernel=None):
    from omegaconf import OmegaConf

    from torchsph.cli import compose

    return OmegaConf.to_container(
        compose(
            [f"scene={scene.pop('name')}"]
            + [f"scene.{k}={v}" for k, v in scene.items()]
            + [f"scheme.{k}={v}" for k, v in (scheme or {}).items()]
            + ([f"kernel={kernel}"] if kernel else [])
        )
    )


def test_hydrostatic_tank_pressure_and_rest():
    sim = Simulation.from_config(cfg({"name": "hydrostatic", "dx": 0.02, "t_end": 1.0}))
    state, info = sim.run(sim.initial_state())
    sc = sim.scene
    H = sc.info["H"]
    f = state.kind == 0
    depth_ok = f & (state.x[:, 1] < H - 3 * sc.dx)
    p_exact = sc.analytic["p"](state.x)
    rel = ((state.p - p_exact)[depth_ok].abs().max() / (sc.rho0 * 9.81 * H)).item()
    vmax = (state.v[f].norm(dim=1).max() / math.sqrt(9.81 * H)).item()
    assert rel < 0.03, rel
    assert vmax < 0.02, vmax
    assert info.steps > 1000  # explicit: many steps for 1 s


def test_taylor_green_decay_rate():
    sim = Simulation.from_config(cfg({"name": "taylor_green", "dx": 0.04, "t_end": 0.6}))
    state = sim.initial_state()
    ts, amp = [], []
    while state.t < 0.6 - 1e-12:
        dt = min(sim.stable_dt(state), 0.6 - state.t)
        state = sim(state, dt)
        ts.append(state.t)
        amp.append(state.v.norm(dim=1).max().item())
    t, a = np.array(ts), np.log(np.array(amp))
    keep = t > 0.1  # after the start-up transient
    rate = -np.polyfit(t[keep], a[keep], 1)[0]
    exact = sim.scene.info["decay_rate"]
    assert abs(rate / exact - 1) < 0.05, (rate, exact)


def _front_series(shared_data):
    import csv

    out = {}
    for name in ("martin_moyce_1952_n2_a2.25in.csv", "martin_moyce_1952_n2_a1.125in.csv"):
        rows = [r for r in open(shared_data / "dambreak_front" / name) if not r.startswith("#")]
        data = list(csv.reader(rows))[1:]
        out[name] = np.array([[float(a), float(b)] for a, b in data])
    return out


def front_agreement(Ts, Zs, d, max_shift=0.4):
    """Best start-time offset dT in [0, max_shift] (the experiment's gate removal) and the
    largest relative error of Z_sim(T - dT) against the data points (T, Z)."""
    best = (np.inf, 0.0)
    for dT in np.arange(0.0, max_shift + 1e-9, 0.01):
        sim_Z = np.interp(d[:, 0] - dT, Ts, Zs)
        best = min(best, (float(np.max(np.abs(sim_Z - d[:, 1]) / d[:, 1])), float(dT)))
    return best


def test_dam_break_surge_front_follows_martin_moyce(shared_data):
    """Column a wide and 2a high (Martin & Moyce n^2 = 2); T = t sqrt(2g/a), Z = z/a.

    The experiments start the clock when the gate starts to move; the simulated column is
    released at once, so the front leads by a near-constant delay. We fit that delay (bounded
    by 0.4 in T, 40 ms at a = 0.2 m) and then require the front within 10% of every data point
    up to Z = 4.6, and the front speed dZ/dT on T in [1.5, 3.4] within 10%.
    """
    a = 0.2
    sim = Simulation.from_config(
        cfg(
            {
                "name": "dam_break",
                "dx": a / 16,
                "L": a,
                "H": 2 * a,
                "tank_length": 1.0,
                "tank_height": 0.8,
                "t_end": 1.0,
            }
        )
    )
    state = sim.initial_state()
    T_scale = math.sqrt(2 * 9.81 / a)
    Ts, Zs = [0.0], [float(state.x[state.kind == 0, 0].max()) / a]
    while True:
        state = sim(state, sim.stable_dt(state))
        f = state.kind == 0
        front = state.x[f & (state.x[:, 1] < 0.25 * a), 0].max().item()
        Ts.append(state.t * T_scale)
        Zs.append(front / a)
        if front > 0.95 * 1.0 or state.t > 0.5:  # up to the impact on the far wall (Z = 5)
            break
    Ts, Zs = np.array(Ts), np.array(Zs)
    for name, d in _front_series(shared_data).items():
        d = d[(d[:, 1] > 1.2) & (d[:, 1] < 4.6) & (d[:, 0] <= Ts[-1])]
        err, dT = front_agreement(Ts, Zs, d)
        assert err < 0.10 and dT < 0.4, (name, err, dT)
        late = (d[:, 0] >= 1.5) & (d[:, 0] <= 3.4)
        slope_exp = np.polyfit(d[late, 0], d[late, 1], 1)[0]
        k = (Ts >= 1.5) & (Ts <= 3.4)
        slope_sim = np.polyfit(Ts[k], Zs[k], 1)[0]
        assert abs(slope_sim / slope_exp - 1) < 0.10, (name, slope_sim, slope_exp)
        print(
            f"{name}: delay dT = {dT:.2f}, max rel error {err:.3f}, "
            f"dZ/dT sim {slope_sim:.3f} exp {slope_exp:.3f}"
        )


@pytest.mark.slow
def test_compiled_rates_match_eager():
    """scheme.compile=true (inductor) gives the eager trajectory to round-off."""
    out = {}
    for comp in ("false", "true"):
        sim = Simulation.from_config(
            cfg({"name": "dam_break", "dx": 0.03, "t_end": 1.0}, {"compile": comp})
        )
        s = sim.initial_state()
        for _ in range(30):
            s = sim(s, 1e-4)
        out[comp] = s.sorted_by_id()
    a, b = out["false"], out["true"]
    assert torch.allclose(a.x, b.x, rtol=0, atol=1e-12)
    assert torch.allclose(a.p, b.p, rtol=1e-9, atol=1e-6)
