"""The pressure-Verlet step of ISPH (``time_integration = verlet``), second order in time.

A kick-drift-kick step in which the pressure is the Lagrange multiplier of the discrete
divergence constraint imposed at the positions the velocity is reported on (the
half-explicit RATTLE structure: Andersen 1983, J. Comput. Phys. 52:24; Hairer, Lubich &
Wanner, Geometric Numerical Integration, ch. VII.1):

    u^{n+1/2} = u^n + dt/2 a^n,            a^n = f^n - <grad q^n> / rho0   (stored, at x^n)
    x^{n+1}   = x^n + dt u^{n+1/2}         (fluid; walls stay)
    u*        = u^{n+1/2} + dt/2 f^{n+1}   (f = g + nu <lap u>, at x^{n+1}, with u^{n+1/2})
    u^{n+1}   = u* - dt/(2 rho0) <grad p^{n+1}>,  <div u^{n+1}> = 0 at x^{n+1}  (the PPE with
                dt/2 in place of dt: the same SPD Morris matrix, multigrid-PCG)
    q^{n+1}   = (p^{n+1} + p^n) / 2        (the next first kick's pressure)

The pressure impulse is a trapezoid over x^n and x^{n+1} and the positions a Verlet drift, so
both are second order; the velocity is divergence-free on x^{n+1}. q averages two solves:
with q = p^{n+1} the multiplier has an undamped period-2 mode (p^{n+1} = 2p - p^n); with the
average its modes decay by sqrt(1/2) per step. The first step (no stored a^n) kicks with f^0
only and averages p^1 with 0 (the pressure its kick used), so q^1 ~ p, not (p^1 + p^0) / 2.
Shapes: a, f (N, d) [m/s^2]; p, q (N,) [Pa].
"""

from __future__ import annotations

import torch

from ...integrate import closing_drift, kick
from ...state import FLUID, ParticleState

KICK_KEY = "kick_accel"  # extra field: a^n (N, d) [m/s^2] for the next step's first kick


def first_kick_drift(state: ParticleState, a: torch.Tensor, dt: float) -> ParticleState:
    """(x^{n+1}, u^{n+1/2}): u^{n+1/2} = u^n + dt/2 a on the fluid (walls keep theirs),
    x^{n+1} = x^n + dt u^{n+1/2} on the fluid (walls stay)."""
    fl = (state.kind == FLUID)[:, None]
    a = torch.where(fl, a, torch.zeros_like(a))
    v_half = torch.where(fl, kick(state, state.v, a, dt), state.v)
    x_new = closing_drift(state, v_half, dt, midpoint=False, walls_move=False)
    return state.replace(x=x_new, v=v_half)


def kick_acceleration(f: torch.Tensor, grad_q: torch.Tensor, rho0: float, fluid) -> torch.Tensor:
    """a = f - <grad q> / rho0 (N, d) on the fluid, 0 elsewhere."""
    a = f - grad_q / rho0
    return torch.where(fluid[:, None], a, torch.zeros_like(a))
