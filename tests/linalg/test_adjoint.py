"""Gradients through implicit solves by the adjoint system, checked by finite differences."""

import pytest
import torch

from torchsph.cli import compose
from torchsph.linalg.adjoint import linear_solve
from torchsph.operators import laplacian_morris
from torchsph.simulation import Simulation


def _dense_problem(n=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    B = torch.randn(n, n, generator=g, dtype=torch.float64)
    K = torch.randn(n, n, generator=g, dtype=torch.float64)
    return B @ B.T + n * torch.eye(n, dtype=torch.float64), K


def test_gradcheck_symmetric_and_nonsymmetric():
    A0, K = _dense_problem()
    b = torch.randn(A0.shape[0], dtype=torch.float64, requires_grad=True)
    d = torch.rand(A0.shape[0], dtype=torch.float64, requires_grad=True)
    s = torch.tensor(0.3, dtype=torch.float64, requires_grad=True)

    def sym(v, d):
        return A0 @ v + (1.0 + d) * v

    def nonsym(v, d, s):
        return A0 @ v + s * (K @ v) + d * v

    assert torch.autograd.gradcheck(lambda b, d: linear_solve(sym, b, d, symmetric=True), (b, d))
    assert torch.autograd.gradcheck(lambda b, d, s: linear_solve(nonsym, b, d, s), (b, d, s))
    # the solve itself equals the dense oracle
    x = linear_solve(nonsym, b, d, s)
    ref = torch.linalg.solve(A0 + s * K + torch.diag(d), b)
    assert torch.allclose(x, ref, atol=1e-10)


def test_gradcheck_particle_poisson_volumes():
    """Screened particle Poisson operator (V-weighted Morris Laplacian + V): the pressure
    depends on the particle volumes; its gradient through the adjoint matches FD."""
    sim = Simulation.from_config(compose(["scene=taylor_green", "scene.dx=0.1"]))
    s = sim.initial_state()
    s, pairs = sim.neighbours.update(s)
    V0 = (s.m / s.rho).detach()
    f = torch.sin(2 * torch.pi * s.x[:, 0]) + 0.5

    def apply(p, V):
        return V * (p - laplacian_morris(p, V, pairs))

    V = V0.clone().requires_grad_(True)
    fq = f.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda fq, V: linear_solve(apply, V * fq, V, symmetric=False), (fq, V), atol=1e-6
    )


def test_gradcheck_wcsph_step_velocity_and_viscosity():
    """Autograd through one explicit WCSPH step (Taylor-Green, periodic): d(x, v)/d(v0, nu)."""
    sim = Simulation.from_config(
        compose(["scene=taylor_green", "scene.dx=0.1", "scheme.shifting=0"])
    )
    s0 = sim.initial_state()
    s0 = sim.scheme.initialise(s0)
    dt = 0.5 * sim.stable_dt(s0)
    scheme = sim.scheme

    def step(v, nu):
        scheme.nu = nu
        s = s0.replace(v=v).with_extra(dv_dt=s0.extra["dv_dt"])
        out = scheme.step(s, dt)
        return out.x, out.v

    v = s0.v.detach().clone().requires_grad_(True)
    nu = torch.tensor(0.01, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(step, (v, nu), fast_mode=True)


@pytest.mark.parametrize(
    "overrides, seed",
    [
        # ISPH: PPE at x^n; the pressure solve is adjoint multigrid-PCG
        (["scheme=isph", "scheme.time_integration=euler"], 3),
        # VMS: adjoint FGMRES with the block preconditioner, A^T by autograd
        (["scheme=vms", "solver=mg_fgmres", "scheme.wall_guard=0"], 4),
    ],
    ids=["isph", "vms"],
)
def test_gradcheck_implicit_step_through_the_solve(overrides, seed):
    """One implicit step (hydrostatic tank, perturbed velocities) whose solve runs as
    linear_solve: d(v, p)/d(v0) matches finite differences of the full step. Solved to 1e-13
    so that the differences are not noise."""
    sim = Simulation.from_config(
        compose(["scene=hydrostatic", "scene.dx=0.06", "solver.rtol=1e-13", *overrides])
    )
    scheme = sim.scheme
    s0 = scheme.initialise(sim.initial_state())
    g = torch.Generator().manual_seed(seed)
    fluid = (s0.kind == 0)[:, None]
    v0 = torch.where(fluid, 0.05 * torch.randn(s0.v.shape, generator=g, dtype=s0.dtype), 0.0)
    dt = 0.5 * scheme.stable_dt(s0)

    def step(v):
        out = scheme.step(s0.replace(v=v), dt)
        return out.v, out.p

    v = v0.clone().requires_grad_(True)
    p = step(v)[1]
    assert scheme.last_stats["converged"] and p.requires_grad
    assert torch.autograd.gradcheck(step, (v,), fast_mode=True, atol=1e-6, rtol=1e-4)
