"""What the Krylov methods of :mod:`torchsph.linalg.krylov` share: the monitor (tolerance,
history, divergence and breakdown checks, the result), the start from an initial guess, the
exit check of the true residual and the CG inner-product checks."""

from __future__ import annotations

import math
import time

import torch

from .result import SolverBreakdown, SolverDivergence, SolveResult, SolverNotConverged

DEFAULT_MAXITER = 10_000


def identity(r: torch.Tensor) -> torch.Tensor:
    return r


def finite(v: float) -> bool:
    return math.isfinite(v)


# ---------------------------------------------------------------------------- monitor
class Monitor:
    """Tolerance, history, divergence checks and result construction for one solve."""

    def __init__(self, method, b, x, rtol, atol, maxiter, divergence_factor, raise_on_fail):
        if rtol < 0 or atol < 0:
            raise ValueError(f"{method}: rtol and atol must be >= 0, got rtol={rtol}, atol={atol}")
        if rtol == 0 and atol == 0:
            raise ValueError(f"{method}: rtol and atol are both 0 (the solve could never stop)")
        if maxiter is None:
            maxiter = DEFAULT_MAXITER
        if int(maxiter) < 0:
            raise ValueError(f"{method}: maxiter must be >= 0, got {maxiter}")
        if not divergence_factor > 1:
            raise ValueError(f"{method}: divergence_factor must be > 1, got {divergence_factor}")
        self.method = method
        self.rtol, self.atol = float(rtol), float(atol)
        self.maxiter = int(maxiter)
        self.divergence_factor = float(divergence_factor)
        self.raise_on_fail = bool(raise_on_fail)
        self.t0 = time.perf_counter()
        self.history: list[float] = []
        self.b_norm = 0.0
        self.tol = 0.0
        self.r0 = 0.0
        self.matvecs = 0
        self.precond = 0
        self.iterations = 0
        self.x_shape = x.shape

    def start(self, b_norm: float, r0: float) -> None:
        if not (finite(b_norm) and finite(r0)):
            raise SolverDivergence(
                f"{self.method}: non-finite right-hand side or initial residual "
                f"(||b|| = {b_norm}, ||r0|| = {r0})"
            )
        self.b_norm = b_norm
        self.tol = max(self.rtol * b_norm, self.atol)
        self.r0 = r0
        self.history.append(r0)

    def result(self, x, converged, reason, true_residual=None, **info) -> SolveResult:
        return SolveResult(
            x=x,
            iterations=self.iterations,
            residual_history=list(self.history),
            converged=converged,
            seconds=time.perf_counter() - self.t0,
            reason=reason,
            method=self.method,
            matvecs=self.matvecs,
            precond=self.precond,
            true_residual=true_residual,
            b_norm=self.b_norm,
            tolerance=self.tol,
            info=info,
        )

    def record(self, rn: float, x) -> None:
        """Append a residual; raise on NaN/Inf or divergence."""
        self.history.append(rn)
        if not finite(rn):
            raise SolverDivergence(
                f"{self.method}: non-finite residual at iteration {self.iterations}",
                self.result(x, False, "non-finite residual"),
            )
        if rn > self.divergence_factor * max(self.r0, self.tol):
            raise SolverDivergence(
                f"{self.method}: residual {rn:.3e} grew beyond {self.divergence_factor:g} x the "
                f"initial {self.r0:.3e} at iteration {self.iterations}",
                self.result(x, False, "diverged"),
            )

    def breakdown(self, x, what: str) -> SolverBreakdown:
        return SolverBreakdown(
            f"{self.method}: breakdown at iteration {self.iterations}: {what}",
            self.result(x, False, f"breakdown: {what}"),
        )

    def fail(self, x, reason: str, true_residual=None) -> SolveResult:
        res = self.result(x, False, reason, true_residual)
        if self.raise_on_fail:
            raise SolverNotConverged(
                f"{self.method}: not converged after {self.iterations} iterations ({reason}); "
                f"relative residual {res.relative_residual:.3e}, tolerance "
                f"{self.tol / self.b_norm if self.b_norm else self.tol:.3e}",
                res,
            )
        return res


def initial(mon, red, A, b, x0):
    """x, r, ||r|| of the initial guess, and the result if it already meets the tolerance."""
    x, r, mv = start_guess(A, b, x0)
    mon.matvecs += mv
    bn, rn = red.host(red.norm(b), red.norm(r))
    mon.start(bn, rn)
    if rn <= mon.tol:
        return x, r, rn, mon.result(x, True, "initial residual within tolerance", rn)
    return x, r, rn, None


def exit_check(mon, red, A, b, x, converged: bool, check_true_residual: bool):
    """After a cycle of CG / BiCGStab: (result, r, true residual), the result None when the
    recursive residual converged but the true one b - A x misses the tolerance (restart)."""
    if not converged:
        tr = None
        if check_true_residual:
            tr = red.host(red.norm(b - A(x)))[0]
            mon.matvecs += 1
        return mon.fail(x, f"maximum iterations ({mon.maxiter}) reached", tr), None, tr
    if not check_true_residual:
        return mon.result(x, True, "converged"), None, None
    r = b - A(x)
    mon.matvecs += 1
    tr = red.host(red.norm(r))[0]
    if tr <= mon.tol:
        return mon.result(x, True, "converged", tr), r, tr
    return None, r, tr


def cg_cycle_end(mon, red, A, b, x, converged, check_true_residual, restarts, max_restarts, rn):
    """After a CG cycle (plain or fused): (final result or None to restart, r, true residual);
    a restart is refused once ``max_restarts`` or ``maxiter`` is spent (a failed result)."""
    out, r, tr = exit_check(mon, red, A, b, x, converged, check_true_residual)
    if out is None and (restarts >= max_restarts or mon.iterations >= mon.maxiter):
        out = mon.fail(
            x,
            f"true residual {tr:.3e} stays above the tolerance {mon.tol:.3e} "
            f"(recursive residual {rn:.3e}; precision limit?)",
            tr,
        )
    return out, r, tr


def start_guess(A, b, x0):
    """x, r for the initial guess (x0 None -> zeros, r = b without an operator call)."""
    if x0 is None:
        return torch.zeros_like(b), b.clone(), 0
    if x0.shape != b.shape:
        raise ValueError(f"x0 shape {tuple(x0.shape)} != b shape {tuple(b.shape)}")
    x = x0.to(dtype=b.dtype, device=b.device).clone()
    return x, b - A(x), 1


def cg_check(mon, x, p, alpha, pAp_h: float, rz_h: float) -> None:
    """Raise on non-finite or non-positive CG inner products (undoing the last step)."""
    if not (finite(pAp_h) and finite(rz_h)):
        raise SolverDivergence(
            f"cg: non-finite inner products at iteration {mon.iterations} "
            f"(<p, A p> = {pAp_h}, <r, M r> = {rz_h})",
            mon.result(x, False, "non-finite"),
        )
    if not (rz_h > 0) or not (pAp_h > 0):
        if pAp_h != 0:
            x.sub_(alpha * p)  # undo the step
        what = (
            f"<r, M r> = {rz_h:.3e} (preconditioner not positive definite)"
            if not rz_h > 0
            else f"<p, A p> = {pAp_h:.3e} (operator not positive definite)"
        )
        raise mon.breakdown(x, what)
