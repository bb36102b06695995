"""Chronopoulos-Gear CG (one reduction per iteration) against the standard PCG: the same
iterates in exact arithmetic, so the same iteration counts and solutions to the tolerance;
stable on an ill-conditioned problem (the true residual meets the tolerance)."""

from __future__ import annotations

import pytest
import torch

from torchsph.linalg.fused_cg import cg_fused
from torchsph.linalg.krylov import METHODS, cg
from torchsph.linalg.reduce import Reducer


class CountingReducer(Reducer):
    def __init__(self):
        self.calls = 0

    def allreduce(self, t):
        self.calls += 1
        return t


def _laplace_1d(n, dtype=torch.float64):
    """-u'' (Dirichlet) on n points, a dense SPD matrix with condition number ~ 0.4 n^2, and a
    diagonal scaling that makes Jacobi matter."""
    A = 2 * torch.eye(n, dtype=dtype) - torch.diag(torch.ones(n - 1, dtype=dtype), 1)
    A = A - torch.diag(torch.ones(n - 1, dtype=dtype), -1)
    s = torch.linspace(1.0, 10.0, n, dtype=dtype)
    return s[:, None] * A * s[None, :]


@pytest.mark.parametrize("n, rtol", [(60, 1e-10), (400, 1e-8)])
def test_fused_cg_matches_cg(n, rtol):
    A = _laplace_1d(n)
    b = torch.sin(torch.arange(n, dtype=torch.float64))
    d = torch.diagonal(A)
    M = lambda r: r / d  # noqa: E731
    ref = cg(lambda v: A @ v, b, M=M, rtol=rtol, maxiter=5000)
    red = CountingReducer()
    out = cg_fused(lambda v: A @ v, b, M=M, rtol=rtol, maxiter=5000, reducer=red)
    assert ref.converged and out.converged
    assert abs(out.iterations - ref.iterations) <= max(1, ref.iterations // 50)
    x = torch.linalg.solve(A, b)
    for res in (ref, out):  # both meet the tolerance in the true residual
        assert float(torch.linalg.vector_norm(b - A @ res.x)) <= rtol * float(b.norm())
    err = float((out.x - x).norm() / x.norm())
    assert err <= 1e3 * rtol * max(n / 60, 1) ** 2
    # one reduction per iteration, one at the start and one for the true residual
    assert red.calls <= out.iterations + 2 + 2 * out.info.get("restarts", 0) + 2
    assert METHODS["cg_fused"] is cg_fused


def test_fused_cg_already_converged_and_breakdown():
    A = _laplace_1d(20)
    out = cg_fused(lambda v: A @ v, torch.zeros(20, dtype=torch.float64), atol=1e-12)
    assert out.converged and out.iterations == 0
    from torchsph.linalg.result import SolverBreakdown

    with pytest.raises(SolverBreakdown):  # indefinite operator
        cg_fused(lambda v: -(A @ v), torch.ones(20, dtype=torch.float64), rtol=1e-10)
