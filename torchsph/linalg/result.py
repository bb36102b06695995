"""The outcome of a Krylov solve and the typed solver errors (PhiML's ``SolveInfo`` and
``NotConverged`` / ``Diverged``): every error carries the partial result."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class SolveResult:
    """Outcome of a Krylov solve.

    Attributes:
        x: the solution (shape of ``b``).
        iterations: iterations done (CG/GMRES: one operator application each; BiCGStab: two).
        residual_history: ||r|| after each iteration, starting with the initial residual
            (unscaled; divide by ``b_norm`` for relative values). For GMRES the entries are
            the Arnoldi estimates, and the true residual at each restart.
        converged: the (true, if checked) residual met the tolerance.
        seconds: wall time of the solve (host clock, includes the final synchronisation).
        reason: why it stopped, in words.
        method: "cg", "bicgstab" or "gmres".
        matvecs: operator applications. precond: preconditioner applications.
        true_residual: ||b - A x|| recomputed at exit (None where not computed).
        b_norm: ||b||. tolerance: the absolute tolerance max(rtol ||b||, atol).
    """

    x: torch.Tensor
    iterations: int
    residual_history: list[float]
    converged: bool
    seconds: float
    reason: str
    method: str = ""
    matvecs: int = 0
    precond: int = 0
    true_residual: float | None = None
    b_norm: float = 0.0
    tolerance: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def relative_residual(self) -> float:
        """Final residual / ||b|| (the true residual where it was computed)."""
        r = self.true_residual if self.true_residual is not None else self.residual_history[-1]
        return r / self.b_norm if self.b_norm > 0 else r

    def summary(self) -> dict:
        """The statistics without the solution tensor (for logs and HDF5 attributes)."""
        return {
            "method": self.method,
            "iterations": self.iterations,
            "converged": self.converged,
            "reason": self.reason,
            "seconds": self.seconds,
            "matvecs": self.matvecs,
            "precond": self.precond,
            "relative_residual": self.relative_residual,
        }


class SolverError(RuntimeError):
    """A Krylov solve failed; ``result`` holds the state at the failure (may be None)."""

    def __init__(self, message: str, result: SolveResult | None = None):
        super().__init__(message)
        self.result = result


class SolverDivergence(SolverError):
    """Non-finite residual, or residual growth beyond the divergence factor."""


class SolverBreakdown(SolverError):
    """A Krylov breakdown (zero/negative curvature, vanishing inner product)."""


class SolverNotConverged(SolverError):
    """Maximum iterations reached (raised only with ``raise_on_fail=True``)."""
