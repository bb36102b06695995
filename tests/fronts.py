"""Martin & Moyce (1952) surge-front comparison shared by the scheme tests.

Column a wide and 2a high (n^2 = 2); T = t sqrt(2g/a), Z = z/a. The experiments start the
clock when the gate starts to move; a simulated column is released at once, so its front leads
by a near-constant delay: we fit that delay (bounded by 0.4 in T, 40 ms at a = 0.2 m), then
measure the largest relative error of the front against every data point with 1.2 < Z < 4.6
and the front speed dZ/dT on T in [1.5, 3.4].
"""

from __future__ import annotations

import csv
import math

import numpy as np

from torchsph.simulation import Simulation

SERIES = ("martin_moyce_1952_n2_a2.25in.csv", "martin_moyce_1952_n2_a1.125in.csv")


def front_series(reference_data) -> dict[str, np.ndarray]:
    out = {}
    for name in SERIES:
        rows = [
            r for r in open(reference_data / "martin_moyce1952" / name) if not r.startswith("#")
        ]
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


def simulate_front(overrides=(), *, a: float = 0.2, dx: float | None = None):
    """Run the n^2 = 2 column (a = 0.2 m, tank 1 m long) up to the far-wall impact.

    Returns (T, Z, sim): nondimensional time and front position of the fluid below 0.25 a."""
    from torchsph.cli import compose

    dx = a / 16 if dx is None else dx
    sc = dict(dx=dx, L=a, H=2 * a, tank_length=1.0, tank_height=0.8, t_end=1.0)
    ov = ["scene=dam_break"] + [f"scene.{k}={v}" for k, v in sc.items()] + list(overrides)
    sim = Simulation.from_config(compose(ov))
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
    return np.array(Ts), np.array(Zs), sim


def front_metrics(Ts, Zs, reference_data) -> dict[str, dict]:
    """Per series: fitted delay dT, max relative error, simulated and measured dZ/dT."""
    out = {}
    for name, d in front_series(reference_data).items():
        d = d[(d[:, 1] > 1.2) & (d[:, 1] < 4.6) & (d[:, 0] <= Ts[-1])]
        err, dT = front_agreement(Ts, Zs, d)
        late = (d[:, 0] >= 1.5) & (d[:, 0] <= 3.4)
        slope_exp = np.polyfit(d[late, 0], d[late, 1], 1)[0]
        k = (Ts >= 1.5) & (Ts <= 3.4)
        slope_sim = np.polyfit(Ts[k], Zs[k], 1)[0]
        out[name] = dict(delay=dT, error=err, slope_sim=slope_sim, slope_exp=slope_exp)
        print(
            f"{name}: delay dT = {dT:.2f}, max rel error {err:.3f}, "
            f"dZ/dT sim {slope_sim:.3f} exp {slope_exp:.3f}"
        )
    return out
