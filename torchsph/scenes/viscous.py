"""Viscous validation scenes for the implicit schemes (NUMERICS §7).

* ``couette``: start-up Couette flow between a fixed plate y = 0 and a plate y = L moving at V0,
  periodic in x; series solution u = V0 y/L + sum_n 2 V0 (-1)^n/(n pi) sin(n pi y/L)
  exp(-n^2 pi^2 nu t/L^2).
* ``narrow_channel``: body-force-driven Poiseuille flow in a channel only ``n_across`` particle
  spacings wide: every fluid particle has both walls inside its kernel support (the case
  projection ISPH gets wrong, report Fig. 2). Steady u = F y (gap - y) / (2 nu), p = const.
* ``step_tank``: water at rest over a step (an L-shaped floor), so particles near the step
  see three wall faces (floor, riser, upper floor) in one support; p = rho g (H - z).
* ``viscous_gravity_current``: a block of very viscous fluid released on a no-slip floor,
  spreading both ways (symmetric about x = 0). Huppert (1982) 2D similarity law for the half
  current of area A: x_N = 1.411 (g A^3 t / (3 nu))^(1/5), valid once thin (Re << 1).
"""

from __future__ import annotations

import math

import torch

from .base import Scene, assemble, lattice, layers_for, wall_layers

G = 9.81  # gravity [m/s^2] (as torchsph.scenes.builders)

HUPPERT_ETA_N = 1.411  # 2D front constant (NUMERICS §7; re-derived 1.41124)


def _periodic_length(support: float, dx: float, min_length: float) -> float:
    """A periodic length holding at least 4 neighbour cells, a multiple of dx [m]."""
    Lx = max(min_length, 4 * (support * 1.2))
    return dx * math.ceil(Lx / dx - 1e-9)


def couette(
    *,
    dim: int = 2,
    dx: float = 5e-5,
    L: float = 1e-3,
    V0: float = 2.5e-5,
    nu: float = 1e-6,
    rho0: float = 1000.0,
    t_end: float = 1.0,
    support: float,
    device=None,
    dtype=torch.float64,
) -> Scene:
    """Start-up Couette flow: plates y = 0 (at rest) and y = L (moving at V0 along x)."""
    if dim != 2:
        raise ValueError(f"scene.dim = {dim}: couette is 2D only (allowed: 2)")
    nl = layers_for(support, dx)
    Lx = _periodic_length(support, dx, L)
    lo, hi = [0.0, 0.0], [Lx, L]
    fluid = lattice(lo, hi, dx, device=device, dtype=dtype)
    wall = wall_layers(lo, hi, dx, nl, [(False, False), (True, True)], device=device, dtype=dtype)
    state = assemble(fluid, wall, rho0=rho0, dx=dx)
    top = (state.kind == 1) & (state.x[:, 1] > L)
    vw = torch.zeros_like(state.x)
    vw[top, 0] = V0
    state = state.replace(v=torch.where(state.kind[:, None] == 1, vw, state.v)).with_extra(
        v_wall=vw
    )

    def v_exact(x, t=None, n_terms: int = 400):
        y = x[:, 1]
        u = V0 * y / L
        if t is not None:
            for n in range(1, n_terms + 1):
                u = u + 2 * V0 * (-1) ** n / (n * math.pi) * torch.sin(
                    n * math.pi * y / L
                ) * math.exp(-(n * n) * math.pi**2 * nu * t / (L * L))
        out = torch.zeros_like(x)
        out[:, 0] = u
        return out

    pad = nl * dx
    return Scene(
        name="couette",
        state=state,
        dx=dx,
        lo=[0.0, -pad],
        hi=[Lx, L + pad],
        periodic=[True, False],
        gravity=[0.0, 0.0],
        rho0=rho0,
        nu=nu,
        u_ref=V0,
        t_end=t_end,
        free_surface=False,
        length=L,
        info={"L": L, "V0": V0, "t_diffusion": L * L / nu},
        analytic={"v": v_exact},
    )


def narrow_channel(
    *,
    dim: int = 2,
    dx: float = 2.5e-4,
    n_across: int = 3,
    F: float = 2e-4,
    nu: float = 1e-6,
    rho0: float = 1000.0,
    t_end: float = 1.0,
    support: float,
    device=None,
    dtype=torch.float64,
) -> Scene:
    """Poiseuille flow in a gap of n_across particle spacings (both walls in every support)."""
    if dim != 2:
        raise ValueError(f"scene.dim = {dim}: narrow_channel is 2D only (allowed: 2)")
    if n_across < 2:
        raise ValueError(f"scene.n_across = {n_across}: need at least 2 particles across")
    gap = n_across * dx
    nl = layers_for(support, dx)
    Lx = _periodic_length(support, dx, gap)
    lo, hi = [0.0, 0.0], [Lx, gap]
    fluid = lattice(lo, hi, dx, device=device, dtype=dtype)
    wall = wall_layers(lo, hi, dx, nl, [(False, False), (True, True)], device=device, dtype=dtype)
    state = assemble(fluid, wall, rho0=rho0, dx=dx)

    def v_exact(x, t=None):
        y = x[:, 1]
        out = torch.zeros_like(x)
        out[:, 0] = F * y * (gap - y) / (2 * nu)
        return out

    pad = nl * dx
    return Scene(
        name="narrow_channel",
        state=state,
        dx=dx,
        lo=[0.0, -pad],
        hi=[Lx, gap + pad],
        periodic=[True, False],
        gravity=[F, 0.0],
        rho0=rho0,
        nu=nu,
        u_ref=F * gap * gap / (8 * nu),
        t_end=t_end,
        free_surface=False,
        length=gap,
        info={"gap": gap, "F": F, "u_max": F * gap * gap / (8 * nu), "n_across": n_across},
        analytic={"v": v_exact},
    )


def step_tank(
    *,
    dim: int = 2,
    dx: float = 0.02,
    H: float = 0.3,
    W: float = 0.3,
    step_height: float = 0.1,
    step_width: float = 0.1,
    rho0: float = 1000.0,
    nu: float = 0.0,
    g: float = G,
    t_end: float = 1.0,
    support: float,
    device=None,
    dtype=torch.float64,
) -> Scene:
    """Water at rest (surface z = H) in a tank W wide whose floor has a step step_width wide
    and step_height high at the right wall: p = rho g (H - z), v = 0."""
    if dim != 2:
        raise ValueError(f"scene.dim = {dim}: step_tank is 2D only (allowed: 2)")
    nl = layers_for(support, dx)
    t = nl * dx
    fluid = lattice([0.0, 0.0], [W, H], dx, device=device, dtype=dtype)
    eps = 1e-9 * dx
    on_step = (fluid[:, 0] > W - step_width + eps) & (fluid[:, 1] < step_height - eps)
    fluid = fluid[~on_step]
    # walls: the tank box (open top, up to H + 2 support) plus the step block
    box = wall_layers(
        [0.0, 0.0],
        [W, H + 2 * support],
        dx,
        nl,
        [(True, True), (True, False)],
        device=device,
        dtype=dtype,
    )
    block = lattice([W - step_width, 0.0], [W, step_height], dx, device=device, dtype=dtype)
    wall = torch.cat([box, block])
    state = assemble(fluid, wall, rho0=rho0, dx=dx)

    def p_exact(x, t=0.0):
        return rho0 * g * (H - x[:, -1])

    state = state.replace(p=torch.where(state.kind == 0, p_exact(state.x), state.p))
    return Scene(
        name="step_tank",
        state=state,
        dx=dx,
        lo=[-t, -t],
        hi=[W + t, 2 * H + 2 * support],
        periodic=[False, False],
        gravity=[0.0, -g],
        rho0=rho0,
        nu=nu,
        u_ref=math.sqrt(g * H),
        t_end=t_end,
        free_surface=True,
        length=H,
        info={"H": H, "W": W, "step_height": step_height, "step_width": step_width},
        analytic={"p": p_exact},
    )


def viscous_gravity_current(
    *,
    dim: int = 2,
    dx: float = 0.05,
    L: float = 1.0,
    H: float = 1.0,
    domain: float = 8.0,
    rho0: float = 1000.0,
    nu: float = 10.0,
    g: float = G,
    t_end: float = 10.0,
    support: float,
    device=None,
    dtype=torch.float64,
) -> Scene:
    """Block 2L wide, H high, centred on x = 0 on a no-slip floor, released at t = 0; the half
    current has area A = L H. Front x_N(t) = 1.411 (g A^3 t / (3 nu))^(1/5) (Huppert 1982)."""
    if dim != 2:
        raise ValueError(f"scene.dim = {dim}: viscous_gravity_current is 2D only (allowed: 2)")
    nl = layers_for(support, dx)
    t = nl * dx
    fluid = lattice([-L, 0.0], [L, H], dx, device=device, dtype=dtype)
    floor = lattice([-domain, -t], [domain, 0.0], dx, device=device, dtype=dtype)
    state = assemble(fluid, floor, rho0=rho0, dx=dx)
    state = state.replace(
        p=torch.where(state.kind == 0, rho0 * g * (H - state.x[:, 1]).clamp(min=0), state.p)
    )
    A = L * H

    def front(t):
        """Similarity front position x_N(t) [m] of the half current (t measured from a
        virtual origin: fit it, the release is not a similarity state)."""
        return HUPPERT_ETA_N * (g * A**3 * t / (3 * nu)) ** 0.2

    return Scene(
        name="viscous_gravity_current",
        state=state,
        dx=dx,
        lo=[-domain, -t],
        hi=[domain, 2 * H + 2 * support],
        periodic=[False, False],
        gravity=[0.0, -g],
        rho0=rho0,
        nu=nu,
        u_ref=g * H**3 / (3 * nu * L) if nu > 0 else math.sqrt(g * H),
        t_end=t_end,
        free_surface=True,
        length=H,
        info={"A": A, "L": L, "H": H, "eta_N": HUPPERT_ETA_N, "front": front},
    )


SCENES = {
    "couette": couette,
    "narrow_channel": narrow_channel,
    "step_tank": step_tank,
    "viscous_gravity_current": viscous_gravity_current,
}
