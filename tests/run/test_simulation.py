"""The embeddable API: kwargs construction equals from_config; dtype changes; autograd state."""

import torch

from torchsph.cli import compose
from torchsph.kernels import make_kernel
from torchsph.neighbours import NeighbourSearch
from torchsph.operators import Neighbourhood
from torchsph.scenes import build_scene
from torchsph.schemes.wcsph import WCSPH
from torchsph.simulation import Simulation


def _steps(sim, n=15):
    s = sim.initial_state()
    for _ in range(n):
        s = sim(s, 2e-4)
    return s.sorted_by_id()


def test_kwargs_construction_equals_from_config():
    a = _steps(Simulation.from_config(compose(["scene=dam_break", "scene.dx=0.03"])))
    kernel = make_kernel("quintic_spline", 2, 1.3 * 0.03)
    scene = build_scene(
        "dam_break",
        support=kernel.support,
        dx=0.03,
        H=0.3,
        L=0.6,
        tank_length=1.62,
        tank_height=0.6,
        dtype=torch.float64,
    )
    search = NeighbourSearch(
        support=kernel.support,
        lo=scene.lo,
        hi=scene.hi,
        skin=0.15 * kernel.support,
        open_hi=scene.open_hi,
        clamp_outside=True,
    )
    nb = Neighbourhood(search, kernel)
    scheme = WCSPH(
        neighbours=nb,
        rho0=scene.rho0,
        c0=10 * scene.u_ref,
        gravity=scene.gravity,
        nu=scene.nu,
        u_ref=scene.u_ref,
    )
    b = _steps(Simulation(scene=scene, scheme=scheme, neighbours=nb))
    assert torch.equal(a.x, b.x) and torch.equal(a.p, b.p)


def test_float32_state_and_module():
    """``.to(float32)`` on the module and the state runs in float32, close to float64.

    One Simulation steps one state at a time: its neighbour list is a topology cache."""
    cfg = compose(["scene=hydrostatic", "scene.dx=0.05"])
    sim64 = Simulation.from_config(cfg)
    sim32 = Simulation.from_config(cfg).to(torch.float32)
    s64 = sim64.initial_state()
    s32 = sim32.initial_state().to(dtype=torch.float32)
    for _ in range(10):
        s64 = sim64(s64, 5e-4)
        s32 = sim32(s32, 5e-4)
    assert s32.x.dtype == torch.float32 and s32.p.dtype == torch.float32
    a, b = s64.sorted_by_id(), s32.sorted_by_id()
    assert torch.allclose(b.x.double(), a.x, atol=1e-5)
    assert torch.allclose(b.p.double(), a.p, rtol=1e-3, atol=1.0)
