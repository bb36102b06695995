"""Differentiable linear solves: x = A(theta)^-1 b with gradients by the adjoint system.

Backward does not differentiate through the Krylov iterations. For a loss l(x):

    A^T lambda = dl/dx,      dl/db = lambda,      dl/dtheta = -lambda^T (dA/dtheta) x,

the last term by one autograd vector-Jacobian product of the matrix-free operator at the
converged x (Giles & Pierce 2000; the usual adjoint of a linear constraint). The adjoint
solve uses the same Krylov method and preconditioner as the forward solve. For a symmetric
operator (``symmetric=True``, e.g. the particle Poisson operator) A^T = A; otherwise A^T v
comes from autograd as the vector-Jacobian product of ``apply`` with respect to its input,
so any operator written in torch has a transpose for free.

    x = linear_solve(apply, b, theta1, theta2, solver=lambda op, rhs: cg(op, rhs, M=M).x)

``apply(v, *params)`` must be a torch function of v and the parameter tensors (the pair
list and masks are closed over: topology carries no gradient).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from .krylov import SolverError, SolveResult, cg, gmres

Apply = Callable[..., torch.Tensor]
Solver = Callable[[Callable[[torch.Tensor], torch.Tensor], torch.Tensor], torch.Tensor]


def default_solver(symmetric: bool, rtol: float = 1e-12) -> Solver:
    """CG (symmetric) or GMRES to ``rtol``, unpreconditioned: for small problems and tests."""

    def run(op, rhs):
        res: SolveResult = (cg if symmetric else gmres)(
            op, rhs, rtol=rtol, maxiter=10 * rhs.numel()
        )
        if not res.converged:
            raise RuntimeError(f"linear_solve: solver did not converge ({res.summary()})")
        return res.x

    return run


def _transpose(apply: Apply, params) -> Callable[[torch.Tensor], torch.Tensor]:
    def apply_T(v):
        with torch.enable_grad():
            u = torch.zeros_like(v, requires_grad=True)
            y = apply(u, *params)
            (g,) = torch.autograd.grad(y, u, grad_outputs=v)
        return g

    return apply_T


class _LinearSolve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, apply, solver, symmetric, b, *params):
        ps = [p.detach() for p in params]
        with torch.no_grad():
            x = solver(lambda v: apply(v, *ps), b.detach())
        ctx.op, ctx.solver, ctx.symmetric = apply, solver, symmetric
        ctx.save_for_backward(x, *params)
        return x

    @staticmethod
    def backward(ctx, grad_x):
        x, *params = ctx.saved_tensors
        ps = [p.detach() for p in params]
        if ctx.symmetric:
            op_T = lambda v: ctx.op(v, *ps)
        else:
            op_T = _transpose(ctx.op, ps)
        with torch.no_grad():
            lam = ctx.solver(op_T, grad_x.contiguous())
        grads = [None] * len(params)
        need = [i for i, p in enumerate(params) if ctx.needs_input_grad[4 + i]]
        if need:
            with torch.enable_grad():
                leaves = [p.detach().requires_grad_(k in need) for k, p in enumerate(params)]
                y = ctx.op(x.detach(), *leaves)
                got = torch.autograd.grad(
                    y, [leaves[k] for k in need], grad_outputs=-lam, allow_unused=True
                )
            for k, g in zip(need, got):
                grads[k] = g
        return (None, None, None, lam, *grads)


def linear_solve(
    apply: Apply,
    b: torch.Tensor,
    *params: torch.Tensor,
    solver: Solver | None = None,
    symmetric: bool = False,
) -> torch.Tensor:
    """x solving apply(x, *params) = b, differentiable in b and params (adjoint backward).

    Args:
        apply: matrix-free operator ``apply(v, *params) -> A(params) v`` (same shape as v).
        b: right-hand side. params: tensors the operator depends on (may require grad).
        solver: ``solver(op, rhs) -> x`` used for the forward and the adjoint solve; default
            CG (symmetric) or GMRES to 1e-12 without preconditioner.
        symmetric: A^T = A (skip the autograd transpose).
    """
    solver = solver or default_solver(symmetric)
    return _LinearSolve.apply(apply, solver, symmetric, b, *params)


def solve_with_adjoint(
    apply: Callable[[torch.Tensor], torch.Tensor],
    b: torch.Tensor,
    solve: Callable[[Callable, torch.Tensor, bool], SolveResult],
    *,
    symmetric: bool,
    name: str,
) -> SolveResult:
    """A scheme's solve with an adjoint backward: :func:`linear_solve` over the fixed
    operator ``apply``, with ``solve(op, rhs, first)`` running the scheme's own Krylov method
    (``first``: the forward solve, which may warm-start). Returns the forward
    :class:`SolveResult` with ``x`` replaced by the differentiable solution; raises
    :class:`SolverError` when either solve does not converge."""
    box: dict = {}

    def run(op, rhs):
        r = solve(op, rhs, not box)
        if not r.converged:
            raise SolverError(f"{name} (differentiable): {r.summary()}", r)
        box.setdefault("forward", r)
        return r.x

    x = linear_solve(apply, b, solver=run, symmetric=symmetric)
    return dataclasses.replace(box["forward"], x=x)
