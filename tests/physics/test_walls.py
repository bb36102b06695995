"""torchsph.physics.walls: Shepard extrapolation, the Adami closure, the mirrored pressure
difference and the no-penetration guard, against small analytic cases and the formulas the
schemes used before they shared them."""

from __future__ import annotations

import pytest
import torch

from torchsph.cli import compose
from torchsph.pairs import dot, scatter_sum
from torchsph.physics.walls import (
    extrapolate_wall,
    mirrored_pressure_difference,
    no_penetration_guard,
    shepard_to_walls,
    wall_sum,
)
from torchsph.simulation import Simulation
from torchsph.state import FLUID, WALL


@pytest.fixture(scope="module")
def tank():
    sim = Simulation.from_config(
        compose(["scene=hydrostatic", "scene.dx=0.05", "scene.H=0.3", "scheme=isph"])
    )
    s, pairs = sim.neighbours.update(sim.initial_state())
    wp = sim.neighbours.wall_pairs(s.kind, pairs)
    return sim, s, pairs, wp


def test_shepard_constant_exact_and_linear_is_kernel_average(tank):
    _, s, pairs, wp = tank
    n = s.n
    f, has = shepard_to_walls(torch.full((n,), 3.0, dtype=s.dtype), pairs, wp, n)
    wet = has & (s.kind == WALL)
    assert bool(wet.any()) and torch.allclose(f[wet], torch.full_like(f[wet], 3.0), rtol=1e-14)
    assert bool((f[~has] == 0).all())
    # a linear field c . x: the Shepard value is c . (kernel-weighted mean of the fluid x)
    c = torch.tensor([0.3, -1.2], dtype=s.dtype)
    fx, _ = shepard_to_walls(s.x @ c, pairs, wp, n)
    w = pairs.w_ij[wp.index]
    xm = (
        scatter_sum(s.x[wp.j] * w[:, None], wp.i, n)
        / scatter_sum(w, wp.i, n).clamp(min=1e-300)[:, None]
    )
    assert torch.allclose(fx[wet], (xm @ c)[wet], rtol=1e-12, atol=1e-14)
    # vector fields as the old ISPH form fs / S (bitwise)
    v = torch.randn(n, 2, dtype=s.dtype)
    S = scatter_sum(w, wp.i, n)
    old = (
        scatter_sum(v[wp.j] * w[:, None], wp.i, n)
        / torch.where(S > 0, S, torch.ones_like(S))[:, None]
    )
    assert torch.equal(shepard_to_walls(v, pairs, wp, n)[0], old)
    assert torch.equal(wall_sum(v[:, 0], w, wp, n), scatter_sum(v[wp.j, 0] * w, wp.i, n))


def test_adami_hydrostatic_wall_pressure(tank):
    """A hydrostatic fluid p = rho g (H - y) gives wall pressures that continue it (Adami)."""
    sim, s, pairs, wp = tank
    rho0, g = 1000.0, torch.tensor([0.0, -9.81], dtype=s.dtype)
    H = float(s.x[s.kind == FLUID, 1].max())
    p = rho0 * 9.81 * (H - s.x[:, 1])
    pw, _ = extrapolate_wall(
        p=torch.where(s.kind == FLUID, p, 0 * p), rho=torch.full_like(p, rho0), v=s.v,
        pairs=pairs, wp=wp, wall=s.kind == WALL, gravity=g,
    )  # fmt: skip
    _, has = shepard_to_walls(p, pairs, wp, s.n)  # wall rows with a fluid neighbour
    floor = has & (s.kind == WALL) & (s.x[:, 1] < 0) & (s.x[:, 0] > 0.2) & (s.x[:, 0] < 0.6)
    assert bool(floor.any())
    # the kernel average of a linear field plus the hydrostatic correction is exact for it
    assert torch.allclose(pw[floor], p[floor], rtol=1e-10)


def test_mirrored_difference_is_hydrostatic():
    class P:
        x_ij = torch.tensor([[0.0, 0.1], [0.3, 0.0]], dtype=torch.float64)  # x_i - x_j
        j = torch.tensor([1, 1])

    f = torch.tensor([[0.0, -9.81], [0.0, -9.81]], dtype=torch.float64)
    dp = mirrored_pressure_difference(f, P, 1000.0)
    # p_j - p_i = rho0 g . (x_j - x_i): the wall 0.1 m below is 981 Pa higher, beside it 0
    assert torch.allclose(dp, torch.tensor([981.0, 0.0], dtype=torch.float64))


def _old_isph_guard(state, pairs, V, u, v_wall, guard, dx):
    n = state.n
    fw = (state.kind == WALL)[pairs.j]
    sel = torch.nonzero(fw & (state.kind[pairs.i] == FLUID)).flatten()
    gw = scatter_sum(V[pairs.j[sel]][:, None] * pairs.gradW_ij[sel], pairs.i[sel], n)
    nrm = -gw / torch.linalg.vector_norm(gw, dim=-1, keepdim=True).clamp(min=1e-30)
    big = torch.full((n,), float("inf"), dtype=u.dtype, device=u.device)
    dmin = big.scatter_reduce(0, pairs.i[sel], pairs.r_ij[sel], reduce="amin")
    uw = (
        scatter_sum(v_wall[pairs.j[sel]] * pairs.w_ij[sel][:, None], pairs.i[sel], n)
        / scatter_sum(pairs.w_ij[sel], pairs.i[sel], n).clamp(min=1e-30)[:, None]
    )
    un = dot(u - uw, nrm)
    close = (dmin < guard * dx) & (state.kind == FLUID) & (un < 0)
    return torch.where(close[:, None], u - un[:, None] * nrm, u)


def test_guard_removes_only_the_normal_inflow(tank):
    _, s, pairs, _ = tank
    V = s.m / 1000.0
    n = s.n
    u = torch.zeros(n, 2, dtype=s.dtype)
    u[:, 0] = 0.7  # along the floor
    u[:, 1] = -0.5  # into the floor
    out = no_penetration_guard(u, s.kind, pairs, V, 1.2 * 0.05)  # first layer: 1 dx
    near = (s.kind == FLUID) & (s.x[:, 1] < 0.03) & (s.x[:, 0] > 0.1) & (s.x[:, 0] < 0.2)
    far = (s.kind == FLUID) & (s.x[:, 1] > 0.15) & (s.x[:, 0] > 0.1) & (s.x[:, 0] < 0.2)
    assert bool(near.any()) and bool(far.any())
    # next to the flat floor (normal +y): the inflow -0.5 is removed, the tangential 0.7 kept
    assert torch.allclose(out[near, 1], torch.zeros_like(out[near, 1]), atol=1e-12)
    assert torch.allclose(out[near, 0], u[near, 0], atol=1e-12)
    assert torch.equal(out[far], u[far])
    # outflow is left alone
    up = u.abs()  # along and away from the floor
    assert torch.equal(no_penetration_guard(up, s.kind, pairs, V, 1.2 * 0.05)[near], up[near])
    # the old ISPH form, bitwise (resting walls given as zeros or as None)
    ref = _old_isph_guard(s, pairs, V, u, torch.zeros_like(u), 1.2, 0.05)
    assert torch.equal(out, ref)
    vw = torch.where((s.kind == WALL)[:, None], torch.tensor([0.1, 0.0], dtype=s.dtype), 0 * u)
    ref = _old_isph_guard(s, pairs, V, u, vw, 1.2, 0.05)
    assert torch.equal(no_penetration_guard(u, s.kind, pairs, V, 1.2 * 0.05, v_wall=vw), ref)
