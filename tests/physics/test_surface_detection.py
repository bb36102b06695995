"""Free-surface detection: the top layers of a resting tank are marked, the bulk and walls not."""

import pytest
import torch

from torchsph.cli import compose
from torchsph.physics import free_surface
from torchsph.simulation import Simulation


@pytest.mark.parametrize("method", ["divergence", "number_density"])
@pytest.mark.parametrize("dim", [2, 3])
def test_tank_surface_marked(method, dim):
    dx = 0.05 if dim == 2 else 0.06
    sim = Simulation.from_config(
        compose(["scene=hydrostatic", f"scene.dim={dim}", f"scene.dx={dx}", "scene.H=0.5"])
    )
    s = sim.initial_state()
    s, pairs = sim.neighbours.update(s)
    V = s.m / s.rho
    fs = free_surface.detect(V, s.kind, pairs, method=method, w0=float(sim.neighbours.kernel.w0()))
    fluid = s.kind == 0
    top = s.x[fluid, dim - 1].max()
    # every fluid particle in the top layer is marked; nothing deeper than 2 dx; no walls
    assert bool(fs[fluid & (s.x[:, dim - 1] > top - 0.5 * dx)].all())
    assert not bool(fs[fluid & (s.x[:, dim - 1] < top - 2.5 * dx)].any())
    assert not bool(fs[s.kind != 0].any())


def test_bulk_divergence_is_dimension():
    sim = Simulation.from_config(compose(["scene=taylor_green", "scene.dx=0.05"]))
    s = sim.initial_state()
    s, pairs = sim.neighbours.update(s)
    div = free_surface.position_divergence(s.m / s.rho, pairs)
    assert torch.allclose(
        div, torch.full_like(div, 2.0), atol=5e-3
    )  # lattice sum of the quintic at h = 1.3 dx: 1.996


def test_bad_method():
    with pytest.raises(ValueError, match="allowed"):
        free_surface.detect(None, None, type("P", (), {"x_ij": torch.zeros(1, 2)})(), method="x")
