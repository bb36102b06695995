# Jacobi (diagonal) preconditioned CG: the robust baseline (iterations grow ~ 1/dx).
# Read by torchsph.linalg.make_solver(cfg) into a SolveSpec; every key is checked by its entry
# in torchsph.linalg.spec.SOLVER_KEYS: unknown keys or bad values raise ConfigError.
name: jacobi_cg         # label for logs
method: cg              # Krylov method: cg | bicgstab | gmres
preconditioner: jacobi  # none | jacobi | multigrid
rtol: 1.0e-8            # stop at ||b - A x|| <= max(rtol ||b||, atol)
atol: 0.0               # absolute tolerance
maxiter: 20000          # iteration limit (Jacobi-PCG needs ~ 2-3 x particles per side)
divergence_factor: 1.0e+6  # raise SolverDivergence when ||r|| > this x ||r0||
raise_on_fail: false    # true: raise SolverNotConverged instead of returning converged=False
fallback: none          # none | jacobi (only used by multigrid solves)
