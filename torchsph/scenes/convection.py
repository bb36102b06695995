"""Thermal convection at infinite Prandtl number in a box heated from below (Blankenbach
et al. 1989, GJI 98:23-38), non-dimensional.

Unit depth, aspect ratio ``aspect`` (width), kappa = 1, reference viscosity 1 (at T = 0),
rho0 = alpha = 1 and gravity (0, -Ra): the Boussinesq buoyancy is Ra T e_z; time in
diffusion units d^2 / kappa. T = 1 at the bottom, 0 at the top, insulating sides, free-slip
walls (mirror ghosts: the wall lattice continues the fluid lattice). Initial temperature

    T(x, z) = (1 - z) + amplitude cos(pi x / aspect) sin(pi z)

(Blankenbach's perturbation). Viscosity eta = exp(-gamma T): case 2a gamma = ln 1000.
Reference steady values (Nusselt, Vrms): 1a Ra = 1e4: 4.884409, 42.864947; 1b Ra = 1e5:
10.534095, 193.21454; 1c Ra = 1e6: 21.972465, 833.98977; 2a: 10.0660, 480.4334.
"""

from __future__ import annotations

import math

import torch

from .base import Scene, assemble, lattice, layers_for, wall_layers

BLANKENBACH = {  # case: (Ra, gamma, Nu, Vrms)
    "1a": (1.0e4, 0.0, 4.884409, 42.864947),
    "1b": (1.0e5, 0.0, 10.534095, 193.21454),
    "1c": (1.0e6, 0.0, 21.972465, 833.98977),
    "2a": (1.0e4, math.log(1000.0), 10.0660, 480.4334),
}


def convection(
    *,
    dim: int = 2,
    dx: float = 1.0 / 32,
    aspect: float = 1.0,
    Ra: float = 1.0e4,
    gamma: float = 0.0,
    amplitude: float = 0.01,
    T_bottom: float = 1.0,
    T_top: float = 0.0,
    t_end: float = 0.5,
    support: float,
    device=None,
    dtype=torch.float64,
) -> Scene:
    """The Blankenbach box (module doc): fluid lattice of spacing dx in [0, aspect] x [0, 1],
    mirror-ghost walls; ``state.extra['T']`` the initial temperature (ghosts included)."""
    if dim != 2:
        raise ValueError(f"scene.dim = {dim}: convection is 2D only (allowed: 2)")
    n = round(1.0 / dx)
    if abs(n * dx - 1.0) > 1e-9 or abs(round(aspect / dx) * dx - aspect) > 1e-9:
        raise ValueError(
            f"scene.dx = {dx:g}: must divide the unit depth and scene.aspect = {aspect:g} "
            "into whole cells (e.g. 1/32, 1/64)"
        )
    nl = layers_for(support, dx)
    if nl > n:
        raise ValueError(f"scene.dx = {dx:g}: the box needs at least {nl} cells per axis")
    lo, hi = [0.0, 0.0], [float(aspect), 1.0]
    fluid = lattice(lo, hi, dx, device=device, dtype=dtype)
    wall = wall_layers(lo, hi, dx, nl, [(True, True), (True, True)], device=device, dtype=dtype)
    state = assemble(fluid, wall, rho0=1.0, dx=dx)
    x, z = state.x[:, 0], state.x[:, 1]
    T = T_top + (T_bottom - T_top) * (1.0 - z)
    T = T + amplitude * torch.cos(math.pi * x / aspect) * torch.sin(math.pi * z)
    state = state.with_extra(T=T)
    pad = nl * dx
    return Scene(
        name="convection",
        state=state,
        dx=dx,
        lo=[lo[0] - pad, lo[1] - pad],
        hi=[hi[0] + pad, hi[1] + pad],
        periodic=[False, False],
        gravity=[0.0, -float(Ra)],
        rho0=1.0,
        nu=1.0,
        # velocity scale: 0.5 sqrt(Ra) at the viscosity of T = 1/2 (exp(-gamma / 2) of the
        # T = 0 one): the step's floor and the runtime speed guard's scale
        u_ref=max(1.0, 0.5 * math.sqrt(Ra * math.exp(0.5 * gamma))),
        t_end=t_end,
        free_surface=False,
        length=1.0,
        info={
            "box_lo": lo,
            "box_hi": hi,
            "Ra": float(Ra),
            "gamma": float(gamma),
            "alpha": 1.0,
            "kappa": 1.0,
            "T_bottom": float(T_bottom),
            "T_top": float(T_top),
        },
    )


SCENES = {"convection": convection}
