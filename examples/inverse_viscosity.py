"""Inverse problem: recover the viscosity from an observed Poiseuille start-up profile.

The velocity profile u(y) of a body-force-driven channel at t_obs depends on nu through the
start-up transient. We observe it (a twin experiment: the same simulator at nu_true), then
fit nu by L-BFGS on log(nu), with the gradient by autograd through all WCSPH steps (the
neighbour list is topology and carries no gradient). Converges to nu_true within 1%.

    .venv/bin/python examples/inverse_viscosity.py [--steps 60] [--guess 2.0]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from torchsph.cli import compose
from torchsph.simulation import Simulation


def build(nu: float, dx: float):
    return Simulation.from_config(
        compose(
            [
                "scene=poiseuille",
                f"scene.dx={dx}",
                "scene.L=1e-3",
                f"scene.nu={nu}",
                "scheme.shifting=0",
                "kernel=quintic_spline",
            ]
        )
    )


def simulate(sim, nu, n_steps: int, dt: float) -> torch.Tensor:
    """Fluid velocity u_x (N_f,) after n_steps of dt with viscosity ``nu`` (a tensor)."""
    sim.scheme.nu = nu
    state = sim.initial_state()
    for _ in range(n_steps):
        state = sim(state, dt)
    order = torch.argsort(state.id)  # a fixed particle order for the loss
    s = state.permute(order)
    return s.v[s.kind == 0, 0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=60, help="time steps to t_obs")
    ap.add_argument("--dx", type=float, default=1e-4, help="particle spacing [m]")
    ap.add_argument("--nu-true", type=float, default=1e-6)
    ap.add_argument("--guess", type=float, default=2.0, help="initial nu / nu_true")
    ap.add_argument("--iters", type=int, default=15, help="L-BFGS iterations")
    a = ap.parse_args(argv)
    sim = build(a.nu_true, a.dx)
    # fixed dt at the explicit viscous limit of the largest nu tried
    h = sim.scheme.h
    dt = 0.1 * h * h / (a.nu_true * max(a.guess, 1.0) * 1.5)
    with torch.no_grad():
        u_obs = simulate(sim, torch.tensor(a.nu_true, dtype=torch.float64), a.steps, dt)
    log_nu = torch.tensor(math.log(a.nu_true * a.guess), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([log_nu], lr=1.0, max_iter=a.iters, line_search_fn="strong_wolfe")
    scale = u_obs.abs().max()
    history = []

    def closure():
        opt.zero_grad()
        u = simulate(sim, log_nu.exp(), a.steps, dt)
        loss = ((u - u_obs) / scale).pow(2).mean()
        loss.backward()
        history.append((float(log_nu.detach().exp()), float(loss.detach())))
        return loss

    t0 = time.perf_counter()
    opt.step(closure)
    nu_fit = float(log_nu.detach().exp())
    err = abs(nu_fit / a.nu_true - 1)
    print(
        f"nu_true {a.nu_true:.4g}, start {a.nu_true * a.guess:.4g}, fitted {nu_fit:.6g} "
        f"(relative error {err:.2e}) after {len(history)} simulations, t_obs = {a.steps * dt:.3g} s, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return nu_fit, err, history


if __name__ == "__main__":
    main()
