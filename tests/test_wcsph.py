"""WCSPH validation: hydrostatic tank, Taylor-Green decay, dam-break surge front."""

import math

import numpy as np
import pytest
import torch

from torchsph.simulation import Simulation


def cfg(scene: dict, scheme: dict | None = None, kernel=None):
    from omegaconf import OmegaConf

    from torchsph.cli import compose

    return OmegaConf.to_container(compose([f"scene={scene.pop('name')}"] +
                                          [f"scene.{k}={v}" for k, v in scene.items()] +
                                          [f"scheme.{k}={v}" for k, v in (scheme or {}).items()] +
                                          ([f"kernel={kernel}"] if kernel else [])))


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
    for name in ("martin_moyce_1952_n2_a2.25in.csv", "koshizuka_oka_1996.csv"):
        rows = [r for r in open(shared_data / "dambreak_front" / name) if not r.startswith("#")]
        data = list(csv.reader(rows))[1:]
        out[name] = np.array([[float(a), float(b)] for a, b in data])
    return out


def test_dam_break_surge_front_follows_experiments(shared_data):
    # Martin & Moyce n^2 = 2 geometry: column a wide, 2a high; T = t sqrt(2g/a), Z = z/a
    a = 0.2
    sim = Simulation.from_config(cfg({"name": "dam_break", "dx": 0.01, "L": a, "H": 2 * a,
                                      "tank_length": 1.0, "tank_height": 0.8, "t_end": 1.0}))
    state = sim.initial_state()
    T_scale = math.sqrt(2 * 9.81 / a)
    Ts, Zs = [], []
    while True:
        state = sim(state, sim.stable_dt(state))
        f = state.kind == 0
        front = state.x[f & (state.x[:, 1] < 0.05), 0].max().item()
        Ts.append(state.t * T_scale)
        Zs.append(front / a)
        if front > 0.95 * 1.0 or state.t > 0.5:  # up to the impact on the far wall (Z = 5)
            break
    Ts, Zs = np.array(Ts), np.array(Zs)
    data = _front_series(shared_data)
    for name, d in data.items():
        d = d[(d[:, 1] > 1.2) & (d[:, 1] < 4.6) & (d[:, 0] <= Ts[-1])]
        sim_Z = np.interp(d[:, 0], Ts, Zs)
        rel = np.abs(sim_Z - d[:, 1]) / d[:, 1]
        assert rel.max() < 0.10, (name, rel.max(), list(zip(d[:, 0], d[:, 1], sim_Z)))
