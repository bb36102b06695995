"""Linear solvers: Krylov methods, preconditioners (Jacobi, background-cell multigrid), the
particle Poisson operator, a configurable Poisson solver and its spec (:class:`SolveSpec`,
:class:`SolveInfo`).

    from torchsph.linalg import ParticleLaplacian, BackgroundCellMultigrid, cg
    A = ParticleLaplacian.from_pairs(pairs, V, dirichlet=free_surface, active=fluid)
    M = BackgroundCellMultigrid(A, nl.grid, x)
    res = cg(A, A.rhs(f), M=M, rtol=1e-8)
    p = A.scatter(res.x)
"""

from .krylov import (
    IdentityPreconditioner,
    JacobiPreconditioner,
    Preconditioner,
    SolverBreakdown,
    SolverDivergence,
    SolverError,
    SolveResult,
    SolverNotConverged,
    bicgstab,
    cg,
    gmres,
    solve,
)
from .multigrid import BackgroundCellMultigrid, hat_prolongation
from .poisson import (
    ParticleLaplacian,
    PoissonSolver,
    connected_components,
    make_solver,
)
from .reduce import LOCAL, Reducer
from .spec import SOLVER_KEYS, SolveInfo, SolveSpec, validate_config

__all__ = [
    "BackgroundCellMultigrid",
    "IdentityPreconditioner",
    "JacobiPreconditioner",
    "LOCAL",
    "ParticleLaplacian",
    "PoissonSolver",
    "Preconditioner",
    "Reducer",
    "SOLVER_KEYS",
    "SolveInfo",
    "SolveResult",
    "SolveSpec",
    "SolverBreakdown",
    "SolverDivergence",
    "SolverError",
    "SolverNotConverged",
    "bicgstab",
    "cg",
    "connected_components",
    "gmres",
    "hat_prolongation",
    "make_solver",
    "solve",
    "validate_config",
]
