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
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from .reduce import Reducer, as_reducer

Operator = Callable[[torch.Tensor], torch.Tensor]

DEFAULT_MAXITER = 10_000


# ---------------------------------------------------------------------------- results, errors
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


def _identity(r: torch.Tensor) -> torch.Tensor:
    return r


def _finite(v: float) -> bool:
    return math.isfinite(v)


# ---------------------------------------------------------------------------- monitor
class _Monitor:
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
        if not (_finite(b_norm) and _finite(r0)):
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
        if not _finite(rn):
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


def _start(A, b, x0):
    """x, r for the initial guess (x0 None -> zeros, r = b without an operator call)."""
    if x0 is None:
        return torch.zeros_like(b), b.clone(), 0
    if x0.shape != b.shape:
        raise ValueError(f"x0 shape {tuple(x0.shape)} != b shape {tuple(b.shape)}")
    x = x0.to(dtype=b.dtype, device=b.device).clone()
    return x, b - A(x), 1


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
    x, r, mv = _start(A, b, x0)
    mon.matvecs += mv
    bn, rn = red.host(red.norm(b), red.norm(r))
    mon.start(bn, rn)
    if rn <= mon.tol:
        return mon.result(x, True, "initial residual within tolerance", rn)
    restarts = 0
    while True:
        z = M(r)
        mon.precond += 1
        rz = red.dot(r, z)
        p = z
        converged = False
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
            if not (_finite(pAp_h) and _finite(rz_h)):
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
            rn = math.sqrt(max(rr_h, 0.0))
            mon.record(rn, x)
            if callback is not None:
                callback(mon.iterations, rn)
            if rn <= mon.tol:
                converged = True
                break
            z = M(r)
            mon.precond += 1
            rz_new = red.dot(r, z)
            p = z + (rz_new / rz) * p
            rz = rz_new
        if not converged:
            tr = None
            if check_true_residual:
                tr = red.host(red.norm(b - A(x)))[0]
                mon.matvecs += 1
            return mon.fail(x, f"maximum iterations ({mon.maxiter}) reached", tr)
        if not check_true_residual:
            return mon.result(x, True, "converged")
        r = b - A(x)
        mon.matvecs += 1
        tr = red.host(red.norm(r))[0]
        if tr <= mon.tol:
            return mon.result(x, True, "converged", tr)
        if restarts >= max_restarts or mon.iterations >= mon.maxiter:
            return mon.fail(
                x,
                f"true residual {tr:.3e} stays above the tolerance {mon.tol:.3e} "
                f"(recursive residual {rn:.3e}; precision limit?)",
                tr,
            )
        restarts += 1
        mon.history.append(tr)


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
    x, r, mv = _start(A, b, x0)
    mon.matvecs += mv
    bn, rn = red.host(red.norm(b), red.norm(r))
    mon.start(bn, rn)
    if rn <= mon.tol:
        return mon.result(x, True, "initial residual within tolerance", rn)
    restarts = 0
    while True:
        r_hat = r.clone()
        rhat_n = rn
        rho_old = alpha = omega = None
        p = v = None
        converged = False
        trouble = None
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
                trouble = f"<r_hat, r> = {rho_h:.3e}, <r_hat, v> = {rv_h:.3e}"
                break
            sn = math.sqrt(max(ss_h, 0.0))
            if _finite(sn) and sn <= mon.tol:
                # converged at the half step: x_half = x + alpha phat
                x = x_new - omega * shat
                mon.record(sn, x)
                converged = True
                break
            x, r = x_new, r_new
            rn = math.sqrt(max(rr_h, 0.0))
            mon.record(rn, x)
            if callback is not None:
                callback(mon.iterations, rn)
            if rn <= mon.tol:
                converged = True
                break
            if om_h == 0.0:
                trouble = "omega = 0 (stagnation)"
                break
            rho_old = rho
        if trouble is not None:
            if restarts >= max_restarts:
                raise mon.breakdown(x, trouble)
            restarts += 1
            r = b - A(x)
            mon.matvecs += 1
            rn = red.host(red.norm(r))[0]
            mon.history.append(rn)
            continue
        if not converged:
            tr = None
            if check_true_residual:
                tr = red.host(red.norm(b - A(x)))[0]
                mon.matvecs += 1
            return mon.fail(x, f"maximum iterations ({mon.maxiter}) reached", tr)
        if not check_true_residual:
            return mon.result(x, True, "converged")
        r = b - A(x)
        mon.matvecs += 1
        tr = red.host(red.norm(r))[0]
        if tr <= mon.tol:
            return mon.result(x, True, "converged", tr)
        if restarts >= max_restarts or mon.iterations >= mon.maxiter:
            return mon.fail(
                x, f"true residual {tr:.3e} stays above the tolerance {mon.tol:.3e}", tr
            )
        restarts += 1
        rn = tr
        mon.history.append(tr)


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

    def Af(v):
        return A(v.view(shape)).reshape(-1)

    def Mf(v):
        return M(v.view(shape)).reshape(-1)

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
        H = torch.zeros((m + 1, m), dtype=torch.float64)
        cs = [0.0] * m
        sn = [0.0] * m
        g = [0.0] * (m + 1)
        g[0] = beta
        k_used = 0
        happy = False
        est = beta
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
                    mon.result(x.view(shape), False, "non-finite"),
                )
            # apply the previous rotations to the new column
            for i in range(k):
                a, c = hk[i], hk[i + 1]
                hk[i] = cs[i] * a + sn[i] * c
                hk[i + 1] = -sn[i] * a + cs[i] * c
            denom = math.hypot(hk[k], hnext)
            if denom == 0.0:
                raise mon.breakdown(x.view(shape), "zero Hessenberg column (A M singular?)")
            cs[k], sn[k] = hk[k] / denom, hnext / denom
            hk[k] = denom
            g[k + 1] = -sn[k] * g[k]
            g[k] = cs[k] * g[k]
            H[: k + 1, k] = torch.tensor(hk, dtype=torch.float64)
            est = abs(g[k + 1])
            mon.record(est, x.view(shape))
            if callback is not None:
                callback(mon.iterations, est)
            tiny = hnext <= 1e-14 * max(abs(v) for v in vals)
            if tiny:
                happy = True
            else:
                V[k + 1] = w / hn
            if est <= mon.tol or happy:
                break
        if k_used > 0:
            y = torch.linalg.solve_triangular(
                H[:k_used, :k_used],
                torch.tensor(g[:k_used], dtype=torch.float64)[:, None],
                upper=True,
            )[:, 0]
            x = x + y.to(device=b.device, dtype=b.dtype) @ Z[:k_used]
        r = bf - Af(x)
        mon.matvecs += 1
        new_beta = red.host(red.norm(r))[0]
        mon.history.append(new_beta)
        if not _finite(new_beta):
            raise SolverDivergence(
                "gmres: non-finite true residual", mon.result(x.view(shape), False, "non-finite")
            )
        if new_beta <= mon.tol:
            return mon.result(x.view(shape), True, "converged", new_beta)
        if mon.iterations >= mon.maxiter:
            return mon.fail(x.view(shape), f"maximum iterations ({mon.maxiter}) reached", new_beta)
        stagnant_cycles = stagnant_cycles + 1 if new_beta >= 0.999999 * beta else 0
        if stagnant_cycles >= 3:
            return mon.fail(
                x.view(shape),
                f"stagnation: no residual decrease over 3 restart cycles ({new_beta:.3e})",
                new_beta,
            )
        beta = new_beta


# ---------------------------------------------------------------------------- preconditioners
class Preconditioner:
    """Base class: ``__call__(r) -> z`` (a fixed linear map), ``setup_seconds``, ``info()``."""

    setup_seconds: float = 0.0
    symmetric: bool = True

    def __call__(self, r: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def info(self) -> dict:
        return {"type": type(self).__name__, "setup_seconds": self.setup_seconds}


class IdentityPreconditioner(Preconditioner):
    """z = r."""

    def __call__(self, r):
        return r


class JacobiPreconditioner(Preconditioner):
    """z = r / diag(A), from the operator's diagonal (no assembly).

    Args:
        diag: (n,) diagonal of A (rows of an (n, k) residual share it). Entries <= 0 or
            non-finite (rows without couplings) get z = 0 there, so the map stays SPD on
            the remaining unknowns.
    """

    def __init__(self, diag: torch.Tensor):
        t0 = time.perf_counter()
        ok = (diag > 0) & torch.isfinite(diag)
        safe = torch.where(ok, diag, torch.ones_like(diag))
        self.inv_diag = torch.where(ok, 1.0 / safe, torch.zeros_like(diag))
        self.n_bad = int((~ok).sum())
        self.setup_seconds = time.perf_counter() - t0

    def __call__(self, r):
        d = self.inv_diag
        if r.dim() > 1:
            d = d.reshape(-1, *([1] * (r.dim() - 1)))
        return d * r

    def info(self) -> dict:
        return {**super().info(), "zero_rows": self.n_bad}


METHODS = {"cg": cg, "bicgstab": bicgstab, "gmres": gmres}


def solve(method: str, A: Operator, b: torch.Tensor, **kwargs) -> SolveResult:
    """Dispatch to ``cg``, ``bicgstab`` or ``gmres`` by name."""
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown Krylov method {method!r}; allowed: {sorted(METHODS)}") from None
    return fn(A, b, **kwargs)
