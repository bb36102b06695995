"""WCSPH validation: hydrostatic tank, Taylor-Green decay, dam-break surge front."""

import math

import numpy as np
import torch

from tests.fronts import front_metrics, simulate_front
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


def test_dam_break_surge_front_follows_martin_moyce(reference_data):
    """Martin & Moyce n^2 = 2 column (tests/fronts.py): after the fitted gate delay (<= 0.4
    in T) the front within 10% of every data point up to Z = 4.6 and dZ/dT within 10%."""
    Ts, Zs, _ = simulate_front()
    for name, m in front_metrics(Ts, Zs, reference_data).items():
        assert m["error"] < 0.10 and m["delay"] < 0.4, (name, m)
        assert abs(m["slope_sim"] / m["slope_exp"] - 1) < 0.10, (name, m)


def test_compiled_rates_match_eager():
    """scheme.compile=true (the fused kernels of torchsph.fused, compiled by inductor; about
    25 s of compilation from a cold cache) gives the eager trajectory to round-off."""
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
