"""Embed a torchsph step in your own PyTorch loop.

A hydrostatic tank is stepped by ``Simulation.forward`` inside a plain Python loop; each
step is an ordinary torch computation on ``ParticleState`` tensors, so anything (a learned
correction, a controller, a loss) can sit between steps. Here a user-side probe records the
pressure at the bottom centre by kernel interpolation.

    .venv/bin/python examples/embed_step.py [--steps 200]
"""

from __future__ import annotations

import argparse

import torch

from torchsph.cli import compose
from torchsph.simulation import Simulation


def probe_pressure(state, point, h):
    """Shepard-normalised Gaussian-weighted fluid pressure near ``point`` (a user function)."""
    fluid = state.kind == 0
    r2 = ((state.x - point) ** 2).sum(-1)
    w = torch.exp(-r2 / h**2) * fluid
    return (w * state.p).sum() / w.sum()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=200)
    a = ap.parse_args(argv)
    sim = Simulation.from_config(
        compose(["scene=hydrostatic", "scene.dx=0.05", "scene.H=0.5", "scene.W=0.5"])
    )
    state = sim.initial_state()
    point = torch.tensor([0.25, 0.05], dtype=state.dtype)
    rho_g_H = sim.scene.rho0 * 9.81 * sim.scene.info["H"]
    series = []
    for _ in range(a.steps):
        state = sim(state, sim.stable_dt(state))  # one step: state in, new state out
        series.append(probe_pressure(state, point, 0.05))
    p = torch.stack(series)
    exact = rho_g_H * (1 - 0.05 / sim.scene.info["H"])
    print(
        f"{a.steps} steps to t = {state.t:.3f} s; probe p mean {p.mean():.1f} Pa "
        f"(hydrostatic {exact:.1f} Pa), max |v| {state.v.abs().max():.2e} m/s"
    )
    return state, p, exact


if __name__ == "__main__":
    main()
