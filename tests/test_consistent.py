"""Consistent operators: exactness for polynomials on disordered particles and fitted
truncation-error slopes on perturbed lattices (NUMERICS §3)."""

import math

import numpy as np
import pytest
import torch

from torchsph.consistent import Operators
from torchsph.kernels import make_kernel
from torchsph.neighbours import NeighbourSearch
from torchsph.operators import pair_geometry


def cloud(n_side, disorder, dim=2, seed=0, h_factor=1.3):
    """Perturbed lattice in the unit box; returns (x, V, pairs, interior mask)."""
    dx = 1.0 / n_side
    ax = (torch.arange(n_side, dtype=torch.float64) + 0.5) * dx
    x = torch.stack(torch.meshgrid(*[ax] * dim, indexing="ij"), -1).reshape(-1, dim)
    g = torch.Generator().manual_seed(seed)
    x = x + disorder * dx * (2 * torch.rand(x.shape, generator=g, dtype=torch.float64) - 1)
    kernel = make_kernel("quintic_spline", dim, h_factor * dx)
    search = NeighbourSearch(support=kernel.support, lo=[-dx] * dim, hi=[1 + dx] * dim)
    nl = search.build(x, sort=False)
    pairs = pair_geometry(x, nl, kernel)
    V = torch.full((x.shape[0],), dx**dim, dtype=torch.float64)
    inner = ((x > kernel.support) & (x < 1 - kernel.support)).all(-1)
    return x, V, pairs, inner


@pytest.mark.parametrize("name", ["corrected", "second_order"])
@pytest.mark.parametrize("dim", [2, 3])
def test_quadratic_exact_on_disordered_particles(name, dim):
    n = 24 if dim == 2 else 10
    x, V, pairs, inner = cloud(n, 0.3, dim)
    c = torch.arange(1, dim + 1, dtype=torch.float64)
    f = 1.0 + x @ c + 0.7 * x[:, 0] ** 2 + 0.4 * x[:, 0] * x[:, -1] + 0.2 * x[:, -1] ** 2
    lap_exact = 2 * 0.7 + 2 * 0.2
    ops = Operators(name, V, pairs)
    lap = ops.laplacian(f)
    assert torch.allclose(lap[inner], torch.full_like(lap[inner], lap_exact), atol=1e-9)
    g = ops.gradient(x @ c + 3.0)  # linear field: exact gradient for both sets
    assert torch.allclose(g[inner], c.expand_as(g[inner]), atol=1e-10)
    if name == "second_order":  # FI gradient exact for quadratics as well
        gq = ops.gradient(f)
        ex = c.expand_as(x).clone()
        ex[:, 0] += 1.4 * x[:, 0] + 0.4 * x[:, -1]
        ex[:, -1] += 0.4 * x[:, 0] + 0.4 * x[:, -1]
        assert torch.allclose(gq[inner], ex[inner], atol=1e-8)


def test_standard_laplacian_is_not_consistent_on_disorder():
    x, V, pairs, inner = cloud(24, 0.3)
    f = x[:, 0] ** 2 + x[:, 1] ** 2
    lap = Operators("standard", V, pairs).laplacian(f)
    assert (lap[inner] - 4.0).abs().max() > 0.1  # O(1) error: the reason for the other sets


def fitted_slope(name, which, disorder, sides=(16, 24, 32, 48)):
    errs, hs = [], []
    k = 2 * math.pi
    for n in sides:
        x, V, pairs, inner = cloud(n, disorder)
        f = torch.sin(k * x[:, 0]) * torch.sin(k * x[:, 1])
        ops = Operators(name, V, pairs)
        if which == "laplacian":
            num, ex = ops.laplacian(f), -2 * k * k * f
        else:
            num = ops.gradient(f)
            ex = torch.stack(
                [
                    k * torch.cos(k * x[:, 0]) * torch.sin(k * x[:, 1]),
                    k * torch.sin(k * x[:, 0]) * torch.cos(k * x[:, 1]),
                ],
                -1,
            )
        e = (num - ex)[inner]
        errs.append(float(e.pow(2).mean().sqrt()))
        hs.append(1.0 / n)
    return float(np.polyfit(np.log(hs), np.log(errs), 1)[0]), errs


@pytest.mark.parametrize("disorder", [0.1, 0.3])
def test_second_order_slopes(disorder):
    s_g, eg = fitted_slope("second_order", "gradient", disorder)
    s_l, el = fitted_slope("second_order", "laplacian", disorder)
    assert s_g >= 1.8, (s_g, eg)
    assert s_l >= 0.9, (s_l, el)  # exact for quadratics: local truncation O(h) on disorder
