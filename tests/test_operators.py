import pytest
import torch

from torchsph.kernels import make_kernel
from torchsph.neighbours import NeighbourSearch
from torchsph.operators import (
    Neighbourhood,
    correction_matrix,
    divergence,
    gradient,
    laplacian_morris,
    shepard,
)
from torchsph.state import make_state

from .conftest import tol


def _cloud(n, dx, disorder, dtype, seed=0):
    gen = torch.Generator().manual_seed(seed)
    ax = (torch.arange(n, dtype=torch.float64) + 0.5) * dx
    x = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    x = x + (torch.rand(x.shape, generator=gen, dtype=torch.float64) * 2 - 1) * disorder * dx
    return x.to(dtype)


def _pairs(x, dx, kernel="quintic_spline", hf=1.3, periodic=True):
    k = make_kernel(kernel, 2, hf * dx)
    L = x.max().item() + dx / 2
    nb = Neighbourhood(
        NeighbourSearch(support=k.support, lo=[0, 0], hi=[L, L], periodic=[periodic, periodic]), k
    )
    state = make_state(x, rho0=1000.0, dx=dx)
    return nb.update(state)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("disorder", [0.0, 0.3])
def test_corrected_gradient_exact_for_linear_fields(dtype, disorder):
    dx = 0.02
    state, pairs = _pairs(_cloud(40, dx, disorder, dtype), dx, periodic=False)
    V = state.volume
    L, fallback = correction_matrix(V, pairs)
    x = state.x
    f = 3.0 * x[:, 0] - 2.0 * x[:, 1] + 1.0
    g = gradient(f, V, pairs, L)
    ok = ~fallback
    exact = torch.tensor([3.0, -2.0], dtype=dtype)
    assert ok.float().mean() > 0.95
    err = (g[ok] - exact).abs().max().item()
    assert err < 50 * tol(dtype, f64=1e-13, f32=2e-5), err
    # the divergence of a linear vector field too
    u = torch.stack([2.0 * x[:, 0] + x[:, 1], -x[:, 0] + 5.0 * x[:, 1]], -1)
    d = divergence(u, V, pairs, L)
    assert (d[ok] - 7.0).abs().max().item() < 50 * tol(dtype, f64=1e-13, f32=2e-5)


def test_uncorrected_gradient_is_not_exact_on_disorder():
    dx = 0.02
    state, pairs = _pairs(_cloud(40, dx, 0.3, torch.float64), dx, periodic=False)
    x = state.x
    inner = ((x > 0.15) & (x < 0.65)).all(-1)
    g = gradient(3.0 * x[:, 0], state.volume, pairs)
    assert (g[inner, 0] - 3.0).abs().max() > 0.05  # the oracle above is not trivially met


def test_morris_laplacian_of_quadratic_on_lattice():
    dx = 0.02
    state, pairs = _pairs(_cloud(50, dx, 0.0, torch.float64), dx, periodic=False)
    x = state.x
    inner = ((x > 0.1) & (x < 0.9)).all(-1)
    lap = laplacian_morris(x[:, 0] ** 2 + x[:, 1] ** 2, state.volume, pairs)
    rel = (lap[inner] / 4.0 - 1.0).abs().max().item()
    assert rel < 0.01, rel  # quintic, h = 1.3 dx: within 1 %
    assert shepard(state.volume, pairs)[inner].sub(1).abs().max() < 1e-3


def test_correction_condition_guard_flags_squeezed_supports_only():
    """A lattice stretched to 2.2 dx in x and squeezed to 0.45 dx in y (the state of the
    particles at the hyperbolic points of a Taylor-Green vortex at t ~ 0.13) has
    kappa = ||B|| ||B^-1|| / d = 42 with det B = 0.024 (above the determinant test's 1e-3):
    cond_max = 10 flags every row, the determinant test alone none; a 0.3 dx-disordered
    isotropic lattice is never flagged."""
    dx = 0.02
    state, pairs = _pairs(_cloud(30, dx, 0.3, torch.float64), dx)
    assert not bool(correction_matrix(state.volume, pairs, cond_max=10.0)[1].any())
    sx, sy, nx, ny = 2.2, 0.45, 12, 60
    ax = (torch.arange(nx, dtype=torch.float64) + 0.5) * sx * dx
    ay = (torch.arange(ny, dtype=torch.float64) + 0.5) * sy * dx
    x = torch.stack(torch.meshgrid(ax, ay, indexing="ij"), -1).reshape(-1, 2)
    k = make_kernel("quintic_spline", 2, 1.3 * dx)
    hi = [nx * sx * dx, ny * sy * dx]
    nb = Neighbourhood(NeighbourSearch(support=k.support, lo=[0, 0], hi=hi, periodic=[True] * 2), k)
    st, pr = nb.update(make_state(x, rho0=1000.0, dx=dx))
    V = torch.full((st.n,), sx * sy * dx * dx, dtype=torch.float64)
    L0, fb0 = correction_matrix(V, pr)
    _, fb1 = correction_matrix(V, pr, cond_max=10.0)
    assert not bool(fb0.any()) and bool(fb1.all())
    assert float(L0[:, 0, 0].min()) > 50.0  # the inverse the guard avoids: x-gradients x 59
