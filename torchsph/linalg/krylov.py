"""Krylov solvers on plain tensors with operator callables: CG, BiCGStab, flexible GMRES(m).

Conventions shared by all methods:

* ``A`` and ``M`` are callables ``v -> A v`` and ``r -> z ~ A^-1 r`` on tensors shaped like
  ``b``. ``b`` may be (N,) or (N, k) (or any shape): the unknowns are all its entries, and
  inner products run over all of them (one packed vector, e.g. velocity + pressure).
* Stopping: ``||r|| <= max(rtol * ||b||, atol)`` with r = b - A x in the Euclidean norm
  (for a V-weighted Poisson operator this is the V-weighted residual). At convergence the
  true residual ``b - A x`` is recomputed once (``check_true_residual``); if it misses the
  tolerance the method restarts from x (at most ``max_restarts`` times), else it reports
  ``converged=False``. ``maxiter`` bounds every loop: nothing runs forever.
* Every dot product and norm goes through a :class:`~torchsph.linalg.reduce.Reducer`
  (argument ``reducer``; default local), the hook a distributed run uses for all_reduce.
* One host synchronisation per iteration: the scalars needed for the convergence and
  breakdown checks are copied together (:meth:`Reducer.host`). Step lengths stay on the
  device as 0-d tensors.
* Failures are typed: :class:`SolverDivergence` (non-finite residual, or growth beyond
  ``divergence_factor`` x the initial residual), :class:`SolverBreakdown` (a zero or
  negative curvature / inner product: operator or preconditioner not SPD for CG, a
  BiCGStab breakdown), :class:`SolverNotConverged` (only with ``raise_on_fail``; otherwise
  a result with ``converged=False`` is returned). All carry the partial ``result``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import torch

from .fused_cg import cg_fused
from .monitor import DEFAULT_MAXITER  # noqa: F401  (re-exported)
from .monitor import Monitor as _Monitor
from .monitor import cg_check as _cg_check
from .monitor import cg_cycle_end as _cg_cycle_end
from .monitor import exit_check as _exit_check
from .monitor import finite as _finite
from .monitor import identity as _identity
from .monitor import initial as _initial
from .monitor import start_guess as _start
from .preconditioners import IdentityPreconditioner, JacobiPreconditioner, Preconditioner
from .reduce import Reducer, as_reducer
from .result import (
    SolverBreakdown,
    SolverDivergence,
    SolverError,
    SolveResult,
    SolverNotConverged,
)

__all__ = [
    "DEFAULT_MAXITER",
    "METHODS",
    "IdentityPreconditioner",
    "JacobiPreconditioner",
    "Operator",
    "Preconditioner",
    "SolveResult",
    "SolverBreakdown",
    "SolverDivergence",
    "SolverError",
    "SolverNotConverged",
    "bicgstab",
    "cg",
    "cg_fused",
    "gmres",
    "solve",
]

Operator = Callable[[torch.Tensor], torch.Tensor]


# ---------------------------------------------------------------------------- CG
def cg(
    A: Operator,
    b: torch.Tensor,
    *,
    x0: torch.Tensor | None = None,
    M: Operator | None = None,
    rtol: float = 1e-8,
    atol: float = 0.0,
    maxiter: int | None = None,
    reducer: Reducer | None = None,
    divergence_factor: float = 1e6,
    raise_on_fail: bool = False,
    check_true_residual: bool = True,
    max_restarts: int = 2,
    callback: Callable[[int, float], None] | None = None,
) -> SolveResult:
    """Preconditioned conjugate gradients for SPD ``A`` with SPD preconditioner ``M``.

    Args:
        A: operator callable (SPD). b: right-hand side, any shape.
        x0: initial guess (warm start), shape of b; default zero.
        M: preconditioner callable (SPD, fixed); default identity.
        rtol, atol: stop at ||r|| <= max(rtol ||b||, atol).
        maxiter: iteration limit (default 10000).
        reducer: dot-product/norm helper (default local).
        divergence_factor: raise SolverDivergence if ||r|| exceeds this x ||r0||.
        raise_on_fail: raise SolverNotConverged instead of returning converged=False.
        check_true_residual: recompute b - A x at convergence (one extra operator call).
        max_restarts: restarts from x when the true residual misses the tolerance.
        callback: ``callback(iteration, residual_norm)`` after each iteration (host floats).
    """
    red = as_reducer(reducer)
    M = _identity if M is None else M
    mon = _Monitor("cg", b, b, rtol, atol, maxiter, divergence_factor, raise_on_fail)
    x, r, rn, done = _initial(mon, red, A, b, x0)
    if done is not None:
        return done
    restarts = 0
    while True:
        x, r, rn, converged = _cg_cycle(A, M, red, mon, x, r, callback)
        out, r, tr = _cg_cycle_end(
            mon, red, A, b, x, converged, check_true_residual, restarts, max_restarts, rn
        )
        if out is not None:
            return out
        restarts += 1
        mon.history.append(tr)


def _cg_cycle(A, M, red, mon, x, r, callback):
    """CG iterations from residual r until convergence or maxiter: (x, r, ||r||, converged)."""
    z = M(r)
    mon.precond += 1
    rz = red.dot(r, z)
    p = z
    rn = mon.history[-1]
    while mon.iterations < mon.maxiter:
        Ap = A(p)
        mon.matvecs += 1
        pAp = red.dot(p, Ap)
        alpha = rz / pAp
        x.add_(alpha * p)
        r = r - alpha * Ap  # out of place: r may alias p (identity preconditioner)
        rr = red.dot(r, r)
        rr_h, pAp_h, rz_h = red.host(rr, pAp, rz)
        mon.iterations += 1
        _cg_check(mon, x, p, alpha, pAp_h, rz_h)
        rn = math.sqrt(max(rr_h, 0.0))
        mon.record(rn, x)
        if callback is not None:
            callback(mon.iterations, rn)
        if rn <= mon.tol:
            return x, r, rn, True
        z = M(r)
        mon.precond += 1
        rz_new = red.dot(r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, r, rn, False


# ---------------------------------------------------------------------------- BiCGStab
def bicgstab(
    A: Operator,
    b: torch.Tensor,
    *,
    x0: torch.Tensor | None = None,
    M: Operator | None = None,
    rtol: float = 1e-8,
    atol: float = 0.0,
    maxiter: int | None = None,
    reducer: Reducer | None = None,
    divergence_factor: float = 1e6,
    raise_on_fail: bool = False,
    check_true_residual: bool = True,
    max_restarts: int = 2,
    breakdown_tol: float = 1e-30,
    callback: Callable[[int, float], None] | None = None,
) -> SolveResult:
    """Right-preconditioned BiCGStab (van der Vorst 1992) for non-symmetric ``A``.

    Same arguments as :func:`cg`; ``M`` must be a fixed (linear) preconditioner. A
    breakdown is raised when |<r_hat, r>| or |<r_hat, v>| falls below ``breakdown_tol``
    times the product of the norms, or when omega vanishes before convergence; restarts
    (fresh shadow vector) are tried first, at most ``max_restarts`` in all.
    """
    red = as_reducer(reducer)
    M = _identity if M is None else M
    mon = _Monitor("bicgstab", b, b, rtol, atol, maxiter, divergence_factor, raise_on_fail)
    x, r, rn, done = _initial(mon, red, A, b, x0)
    if done is not None:
        return done
    restarts = 0
    while True:
        x, r, rn, converged, trouble = _bicgstab_cycle(
            A, M, red, mon, x, r, rn, breakdown_tol, callback
        )
        if trouble is not None:
            if restarts >= max_restarts:
                raise mon.breakdown(x, trouble)
            restarts += 1
            r = b - A(x)
            mon.matvecs += 1
            rn = red.host(red.norm(r))[0]
            mon.history.append(rn)
            continue
        out, r, tr = _exit_check(mon, red, A, b, x, converged, check_true_residual)
        if out is not None:
            return out
        if restarts >= max_restarts or mon.iterations >= mon.maxiter:
            return mon.fail(
                x, f"true residual {tr:.3e} stays above the tolerance {mon.tol:.3e}", tr
            )
        restarts += 1
        rn = tr
        mon.history.append(tr)


def _bicgstab_cycle(A, M, red, mon, x, r, rn, breakdown_tol, callback):
    """BiCGStab iterations with the shadow vector r_hat = r: (x, r, ||r||, converged,
    trouble), ``trouble`` naming a breakdown (the caller restarts) or None."""
    r_hat = r.clone()
    rhat_n = rn
    rho_old = alpha = omega = None
    p = v = None
    while mon.iterations < mon.maxiter:
        rho = red.dot(r_hat, r)
        if p is None:
            p = r.clone()
        else:
            beta = (rho / rho_old) * (alpha / omega)
            p = r + beta * (p - omega * v)
        phat = M(p)
        v = A(phat)
        rv = red.dot(r_hat, v)
        alpha = rho / rv
        s = r - alpha * v
        shat = M(s)
        t = A(shat)
        mon.matvecs += 2
        mon.precond += 2
        ts, tt, ss = red.dots([(t, s), (t, t), (s, s)])
        omega = torch.where(tt > 0, ts / torch.where(tt > 0, tt, torch.ones_like(tt)), 0 * tt)
        x_new = x + alpha * phat + omega * shat
        r_new = s - omega * t
        rr = red.dot(r_new, r_new)
        rho_h, rv_h, ss_h, rr_h, om_h = red.host(rho, rv, ss, rr, omega)
        mon.iterations += 1
        scale = rhat_n * math.sqrt(max(rr_h, ss_h, 0.0)) + 1e-300
        if not (_finite(rho_h) and _finite(rv_h)):
            raise SolverDivergence(
                f"bicgstab: non-finite inner products at iteration {mon.iterations}",
                mon.result(x, False, "non-finite"),
            )
        if abs(rho_h) <= breakdown_tol * rhat_n * mon.history[-1] or abs(rv_h) <= (
            breakdown_tol * scale
        ):
            return x, r, rn, False, f"<r_hat, r> = {rho_h:.3e}, <r_hat, v> = {rv_h:.3e}"
        sn = math.sqrt(max(ss_h, 0.0))
        if _finite(sn) and sn <= mon.tol:
            # converged at the half step: x_half = x + alpha phat
            x = x_new - omega * shat
            mon.record(sn, x)
            return x, r, rn, True, None
        x, r = x_new, r_new
        rn = math.sqrt(max(rr_h, 0.0))
        mon.record(rn, x)
        if callback is not None:
            callback(mon.iterations, rn)
        if rn <= mon.tol:
            return x, r, rn, True, None
        if om_h == 0.0:
            return x, r, rn, False, "omega = 0 (stagnation)"
        rho_old = rho
    return x, r, rn, False, None


# ---------------------------------------------------------------------------- FGMRES
def gmres(
    A: Operator,
    b: torch.Tensor,
    *,
    x0: torch.Tensor | None = None,
    M: Operator | None = None,
    rtol: float = 1e-8,
    atol: float = 0.0,
    maxiter: int | None = None,
    restart: int = 30,
    reducer: Reducer | None = None,
    divergence_factor: float = 1e6,
    raise_on_fail: bool = False,
    callback: Callable[[int, float], None] | None = None,
) -> SolveResult:
    """Flexible restarted GMRES(m) (Saad 1993), right-preconditioned.

    Flexible: the preconditioned vectors z_k = M(v_k) are stored, so ``M`` may change from
    one application to the next (a multigrid cycle with a tolerance, an inner Krylov
    solve). Orthogonalisation: classical Gram-Schmidt applied twice (CGS2; two batched
    reductions per iteration). Givens rotations run on the host on the (k+2) Hessenberg
    entries copied once per iteration. ``maxiter`` counts inner iterations over all cycles;
    the true residual is recomputed at every restart and at exit.
    """
    red = as_reducer(reducer)
    M = _identity if M is None else M
    if restart < 1:
        raise ValueError(f"gmres: restart must be >= 1, got {restart}")
    mon = _Monitor("gmres", b, b, rtol, atol, maxiter, divergence_factor, raise_on_fail)
    shape = b.shape
    bf = b.reshape(-1)
    n = bf.numel()
    Af, Mf = partial(_flat_apply, A, shape), partial(_flat_apply, M, shape)

    x, r, mv = _start(A, b, x0)
    mon.matvecs += mv
    x = x.reshape(-1)
    r = r.reshape(-1)
    bn, beta = red.host(red.norm(bf), red.norm(r))
    mon.start(bn, beta)
    if beta <= mon.tol:
        return mon.result(x.view(shape), True, "initial residual within tolerance", beta)
    m = min(int(restart), max(n, 1))
    V = torch.zeros((m + 1, n), device=b.device, dtype=b.dtype)
    Z = torch.zeros((m, n), device=b.device, dtype=b.dtype)
    stagnant_cycles = 0
    while True:
        V[0] = r / beta
        H, g, k_used = _arnoldi_cycle(Af, Mf, red, mon, V, Z, beta, x.view(shape), callback)
        if k_used > 0:
            x = x + _cycle_correction(H, g, k_used, Z)
        r = bf - Af(x)
        mon.matvecs += 1
        new_beta = red.host(red.norm(r))[0]
        mon.history.append(new_beta)
        if not _finite(new_beta):
            raise SolverDivergence(
                "gmres: non-finite true residual", mon.result(x.view(shape), False, "non-finite")
            )
        stagnant_cycles = stagnant_cycles + 1 if new_beta >= 0.999999 * beta else 0
        done = _restart_verdict(mon, x.view(shape), new_beta, stagnant_cycles)
        if done is not None:
            return done
        beta = new_beta


def _restart_verdict(mon, x_view, beta: float, stagnant_cycles: int) -> SolveResult | None:
    """The result of a GMRES restart with true residual norm ``beta``: converged, out of
    iterations, or stagnated (3 cycles without a decrease by 1e-6 relative); None: go on."""
    if beta <= mon.tol:
        return mon.result(x_view, True, "converged", beta)
    if mon.iterations >= mon.maxiter:
        return mon.fail(x_view, f"maximum iterations ({mon.maxiter}) reached", beta)
    if stagnant_cycles >= 3:
        msg = f"stagnation: no residual decrease over 3 restart cycles ({beta:.3e})"
        return mon.fail(x_view, msg, beta)
    return None


def _flat_apply(op: Operator, shape, v: torch.Tensor) -> torch.Tensor:
    """``op`` on a flat vector v (n,): op(v viewed as ``shape``) flattened to (n,)."""
    return op(v.view(shape)).reshape(-1)


def _cycle_correction(H, g: list, k: int, Z: torch.Tensor) -> torch.Tensor:
    """The (n,) FGMRES update ``sum_j y_j z_j``, z_j = M(v_j) the rows of Z (m, n): y (k,)
    solves the rotated triangular Hessenberg system ``H[:k, :k] y = g[:k]`` (host, float64)."""
    y = torch.linalg.solve_triangular(
        H[:k, :k], torch.tensor(g[:k], dtype=torch.float64)[:, None], upper=True
    )[:, 0]
    return y.to(device=Z.device, dtype=Z.dtype) @ Z[:k]


def _arnoldi_cycle(Af, Mf, red, mon, V, Z, beta: float, x_view, callback):
    """One FGMRES cycle from V[0] = r / beta: fills V, Z and returns (H, g, k_used), the
    rotated (m+1, m) Hessenberg matrix (host, float64), the rotated right-hand side and the
    number of Arnoldi steps taken. ``x_view`` is the cycle's start (for error results)."""
    m = Z.shape[0]
    H = torch.zeros((m + 1, m), dtype=torch.float64)
    cs = [0.0] * m
    sn = [0.0] * m
    g = [0.0] * (m + 1)
    g[0] = beta
    k_used = 0
    for k in range(m):
        if mon.iterations >= mon.maxiter:
            break
        Z[k] = Mf(V[k])
        w = Af(Z[k])
        mon.matvecs += 1
        mon.precond += 1
        Vk = V[: k + 1]
        h1 = red.inner(Vk, w)
        w = w - h1 @ Vk
        h2 = red.inner(Vk, w)
        w = w - h2 @ Vk
        hcol = h1 + h2
        hn = red.norm(w)
        vals = red.host(hcol, hn)
        mon.iterations += 1
        k_used = k + 1
        hk = vals[:-1]
        hnext = vals[-1]
        if not all(_finite(v) for v in vals):
            raise SolverDivergence(
                f"gmres: non-finite Arnoldi coefficients at iteration {mon.iterations}",
                mon.result(x_view, False, "non-finite"),
            )
        _givens(hk, hnext, k, cs, sn, g, mon, x_view)
        H[: k + 1, k] = torch.tensor(hk, dtype=torch.float64)
        est = abs(g[k + 1])
        mon.record(est, x_view)
        if callback is not None:
            callback(mon.iterations, est)
        happy = hnext <= 1e-14 * max(abs(v) for v in vals)
        if not happy:
            V[k + 1] = w / hn
        if est <= mon.tol or happy:
            break
    return H, g, k_used


def _givens(hk: list, hnext: float, k: int, cs: list, sn: list, g: list, mon, x_view) -> None:
    """Apply the previous rotations to the new Hessenberg column hk (in place), form the
    k-th rotation from (hk[k], hnext) and rotate the right-hand side g."""
    for i in range(k):
        a, c = hk[i], hk[i + 1]
        hk[i] = cs[i] * a + sn[i] * c
        hk[i + 1] = -sn[i] * a + cs[i] * c
    denom = math.hypot(hk[k], hnext)
    if denom == 0.0:
        raise mon.breakdown(x_view, "zero Hessenberg column (A M singular?)")
    cs[k], sn[k] = hk[k] / denom, hnext / denom
    hk[k] = denom
    g[k + 1] = -sn[k] * g[k]
    g[k] = cs[k] * g[k]


METHODS = {"cg": cg, "bicgstab": bicgstab, "gmres": gmres, "cg_fused": cg_fused}


def solve(method: str, A: Operator, b: torch.Tensor, **kwargs) -> SolveResult:
    """Dispatch to ``cg``, ``bicgstab`` or ``gmres`` by name."""
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown Krylov method {method!r}; allowed: {sorted(METHODS)}") from None
    return fn(A, b, **kwargs)
