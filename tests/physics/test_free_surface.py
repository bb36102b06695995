"""torchsph.physics.free_surface: the Dirichlet surface value and the air-ghost flux."""

from __future__ import annotations

import torch

from torchsph.cli import compose
from torchsph.operators import morris_weights
from torchsph.pairs import dot
from torchsph.physics.free_surface import (
    air_ghost_flux,
    hydrostatic_surface_pressure,
    kernel_sum_gradient,
    laplacian_moment,
    outward_normal,
    surface_pressure,
)
from torchsph.simulation import Simulation
from torchsph.state import FLUID


def test_hydrostatic_surface_value():
    """p_s = rho0 delta max(0, -g . n): rho0 g delta under a flat surface, 0 where n . g > 0."""
    n = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)
    g = torch.tensor([0.0, -9.81], dtype=torch.float64)
    p = hydrostatic_surface_pressure(n, g, 1000.0 * 0.5 * 0.02)
    assert torch.allclose(p, torch.tensor([98.1, 0.0, 0.0], dtype=torch.float64))


def test_surface_pressure_gravity_estimate_and_ramp():
    n = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.6, 0.8]], dtype=torch.float64)
    gp = torch.tensor([0.0, -9810.0], dtype=torch.float64).expand(3, 2)  # rho0 g
    p = surface_pressure(gp, n, 0.01)
    # full value under a flat surface, 0 on a vertical one, ramp 2 cos clamped to 1 at cos 0.8
    assert torch.allclose(p, torch.tensor([98.1, 0.0, 98.1], dtype=torch.float64))
    # the old ISPH formula, bitwise
    gmag = torch.linalg.vector_norm(gp, dim=-1)
    cos = -dot(n, gp) / gmag.clamp(min=1e-30)
    old = (0.5 * 0.02 * gmag * (2.0 * cos).clamp(0.0, 1.0)).clamp(min=0.0)
    assert torch.equal(surface_pressure(gp, n, 0.5 * 0.02), old)


def test_air_ghost_flux_vanishes_in_the_bulk_and_is_linear():
    sim = Simulation.from_config(
        compose(["scene=hydrostatic", "scene.dx=0.05", "scene.H=0.4", "scheme=isph"])
    )
    s, pairs = sim.neighbours.update(sim.initial_state())
    V = s.m / 1000.0
    a = morris_weights(V, pairs)
    fluid = s.kind == FLUID
    m = laplacian_moment(a, torch.ones_like(fluid), pairs)
    gp = torch.tensor([0.0, -9810.0], dtype=s.dtype).expand_as(s.v)
    q = air_ghost_flux(gp, m)
    y = s.x[:, 1]
    top = float(y[fluid].max())
    bulk = fluid & (y < top - 3 * 0.05) & (y > 3 * 0.05)
    assert bool(bulk.any())
    scale = float(q[fluid].abs().max())
    assert scale > 0 and float(q[bulk].abs().max()) < 1e-10 * scale  # full support: no ghosts
    assert torch.equal(air_ghost_flux(2.0 * gp, m), 2.0 * q)
    # the kernel-sum gradient points into the fluid at the surface: n = -gC / |gC|
    gC = kernel_sum_gradient(V, pairs)
    n = outward_normal(V, pairs)
    surf = fluid & (y > top - 0.5 * 0.05) & (s.x[:, 0] > 0.2) & (s.x[:, 0] < 0.4)
    assert bool((n[surf, 1] > 0.9).all()) and bool((gC[surf, 1] < 0).all())
