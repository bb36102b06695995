"""Consistent first and second derivatives on the pair list (NUMERICS §3).

Operator sets, by name (``make_operators``):

- ``standard``: difference-form SPH gradient and the Morris Laplacian (first-order gradient,
  Laplacian inconsistent on disordered particles).
- ``corrected``: kernel-corrected gradient (Bonet & Lok 1999, L_i) and the Fatehi & Manzari
  (2011) consistent Laplacian (per-pair weights, exact for quadratics on disordered particles).
- ``second_order``: the full-inverse (FI) Hessian and the FI gradient
  ``<grad f>_i = L_i sum_j V_j [f_j - f_i - 1/2 x_ji x_ji : H_i] gradW_ij``, iterated to their
  joint fixed point (both exact for quadratics; second-order truncation for smooth fields).

Hessian reconstruction (Asai et al. 2023, CMAME 415:116203; derived in NUMERICS §3):

    delta_ij = f_j - f_i - x_ji . <grad f>_i = 1/2 r_ij^2 (e_ij (x) e_ij) : H_i + O(r^3)
    b_i = sum_j w_ij delta_ij e_ij (x) e_ij = M_i : H_i,
    M_i = 1/2 sum_j w_ij r_ij^2 e (x) e (x) e (x) e,     w_ij = -V_j W'(r_ij) / r_ij > 0,

a symmetric d x d unknown (3 components in 2D, 6 in 3D) solved per particle by one batched
``torch.linalg.solve``. FI couples all components; BD solves the normal block and the cross
block separately. Rows whose moment matrix is ill-conditioned (truncated supports at free
surfaces) fall back to the standard Morris Laplacian (H = lap/d I); they are counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .operators import Pairs, correction_matrix, gradient, laplacian_morris

OPERATOR_SETS = ("standard", "corrected", "second_order")


def _components(d: int):
    """Symmetric-tensor components (m, n), m <= n: diagonal first, then the cross terms."""
    diag = [(k, k) for k in range(d)]
    cross = [(m, n) for m in range(d) for n in range(m + 1, d)]
    return diag + cross


def _ee(pairs: Pairs) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit vectors e_ij = x_ji / r (P, d) (x_ji = x_j - x_i) and r (P,), zero-safe."""
    r = pairs.r_ij
    e = -pairs.x_ij / r.clamp(min=1e-12 * pairs.h)[:, None]
    return e, r


def hessian_moments(V: torch.Tensor, pairs: Pairs, *, mask: torch.Tensor | None = None):
    """Per-pair weights w_ij (P,), component products E (P, nc) and M_i (N, nc, nc).

    E[:, c] = e_m e_n for component c = (m, n); M_i[c, c'] = 1/2 sum_j w r^2 E_c E_c' mult_c'
    with mult = 1 on diagonal, 2 on cross components (H is symmetric).
    """
    d = pairs.dim
    e, r = _ee(pairs)
    comps = _components(d)
    w = -V[pairs.j] * pairs.dw_ij / r.clamp(min=1e-12 * pairs.h)
    w = torch.where(r > 0, w, torch.zeros_like(w))
    if mask is not None:
        w = w * mask[pairs.j].to(w.dtype)
    E = torch.stack([e[:, m] * e[:, n] for m, n in comps], -1)  # (P, nc)
    mult = torch.tensor([1.0 if m == n else 2.0 for m, n in comps], device=E.device, dtype=E.dtype)
    wr2 = 0.5 * w * r * r
    M = pairs.sum_i(wr2[:, None, None] * E[:, :, None] * (E * mult)[:, None, :])
    return w, E, M


@dataclass
class HessianSolver:
    """Factorised per-particle moment matrices for repeated Hessian reconstructions.

    Build once per step (geometry), apply to many fields. ``kind``: 'FI' or 'BD'.
    ``fallback`` (N,) marks rows using the Morris Laplacian instead.
    """

    w: torch.Tensor
    E: torch.Tensor
    lu: tuple
    fallback: torch.Tensor
    kind: str
    d: int

    @classmethod
    def build(cls, V, pairs: Pairs, *, kind: str = "FI", rcond: float = 1e-6, mask=None):
        if kind not in ("FI", "BD"):
            raise ValueError(f"Hessian kind = {kind!r}: allowed ['FI', 'BD']")
        d = pairs.dim
        w, E, M = hessian_moments(V, pairs, mask=mask)
        if kind == "BD":  # decouple normal (diagonal) and cross components
            nd = d
            keep = torch.zeros_like(M[0], dtype=torch.bool)
            keep[:nd, :nd] = True
            keep[nd:, nd:] = True
            M = torch.where(keep, M, torch.zeros_like(M))
        # conditioning relative to the row's own scale (a full support has O(1) entries)
        scale = torch.diagonal(M, dim1=-2, dim2=-1).abs().amax(-1).clamp(min=1e-300)
        det = torch.linalg.det(M / scale[:, None, None])
        fallback = ~(det.abs() > rcond) | ~torch.isfinite(det)
        eye = torch.eye(M.shape[-1], device=M.device, dtype=M.dtype)
        Ms = torch.where(fallback[:, None, None], eye.expand_as(M), M)
        lu = torch.linalg.lu_factor(Ms)
        return cls(w=w, E=E, lu=lu, fallback=fallback, kind=kind, d=d)

    def hessian(self, f, V, pairs: Pairs, grad: torch.Tensor | None) -> torch.Tensor:
        """Symmetric components (N, nc) of H_i for the scalar field f (N,).

        ``grad``: (N, d) gradient used in the Taylor remainder (None: no gradient term).
        """
        df = f[pairs.j] - f[pairs.i]
        if grad is not None:
            df = df + (pairs.x_ij * grad[pairs.i]).sum(-1)  # - x_ji . grad
        b = pairs.sum_i((self.w * df)[:, None] * self.E)
        h = torch.linalg.lu_solve(*self.lu, b[:, :, None])[:, :, 0]
        return h

    def laplacian(self, f, V, pairs: Pairs, grad: torch.Tensor | None) -> torch.Tensor:
        """tr H_i (N,), Morris Laplacian on fallback rows."""
        lap = self.hessian(f, V, pairs, grad)[:, : self.d].sum(-1)
        if bool(self.fallback.any()):
            lap = torch.where(self.fallback, laplacian_morris(f, V, pairs), lap)
        return lap


@dataclass
class FatehiManzari:
    """Consistent Laplacian of Fatehi & Manzari (2011), per-pair weights a_ij (geometry only):

        <lap f>_i = sum_j a_ij [(f_i - f_j) / r_ij - e_ij . <grad f>_i],
        a_ij = 2 (Lhat_i : e_ij e_ij) W'(r_ij) V_j,   e_ij = x_ij / r_ij,

    with <grad f> the corrected gradient (G_i = L_i) and the symmetric Lhat_i solving, for all
    (m, n), sum_op Lhat^op sum_j V_j W' e^o e^p [x^(m e^n) + A^kmn e^k] = -delta^mn, where
    A_i^kmn = sum_j V_j (G_i gradW_ij)^k x_ij^m x_ij^n absorbs the gradient's error on
    quadratics: exact for quadratic f on disordered particles (derived in the module tests).
    """

    a: torch.Tensor  # (P,) pair weights
    ae: torch.Tensor  # (N, d) sum_j a_ij e_ij
    fallback: torch.Tensor

    @classmethod
    def build(cls, V, pairs: Pairs, L: torch.Tensor, *, rcond: float = 1e-6, mask=None):
        d = pairs.dim
        comps = _components(d)
        x = pairs.x_ij
        r = pairs.r_ij.clamp(min=1e-12 * pairs.h)
        e = x / r[:, None]
        Vj = V[pairs.j] if mask is None else V[pairs.j] * mask[pairs.j].to(V.dtype)
        Vj = torch.where(pairs.r_ij > 0, Vj, torch.zeros_like(Vj))
        Gw = torch.einsum("pab,pb->pa", L[pairs.i], pairs.gradW_ij)  # G_i gradW_ij
        X = torch.stack([x[:, m] * x[:, n] for m, n in comps], -1)  # (P, nc)
        A = pairs.sum_i((Vj[:, None, None] * Gw[:, :, None]) * X[:, None, :])  # (N, d, nc)
        xe = torch.stack([0.5 * (x[:, m] * e[:, n] + x[:, n] * e[:, m]) for m, n in comps], -1)
        q = xe + torch.einsum("pkc,pk->pc", A[pairs.i], e)  # (P, nc)
        mult = torch.tensor([1.0 if m == n else 2.0 for m, n in comps], dtype=x.dtype)
        E = torch.stack([e[:, m] * e[:, n] for m, n in comps], -1) * mult.to(x.device)
        wv = Vj * pairs.dw_ij
        K = pairs.sum_i(wv[:, None, None] * q[:, :, None] * E[:, None, :])  # (N, nc, nc)
        rhs = torch.tensor([-1.0 if m == n else 0.0 for m, n in comps], dtype=x.dtype)
        rhs = rhs.to(x.device).expand(K.shape[0], -1)
        scale = torch.diagonal(K, dim1=-2, dim2=-1).abs().amax(-1).clamp(min=1e-300)
        det = torch.linalg.det(K / scale[:, None, None])
        fallback = ~(det.abs() > rcond) | ~torch.isfinite(det)
        eye = torch.eye(K.shape[-1], device=K.device, dtype=K.dtype)
        K = torch.where(fallback[:, None, None], eye.expand_as(K), K)
        lhat = torch.linalg.solve(K, rhs)  # (N, nc)
        a = 2.0 * (E * lhat[pairs.i]).sum(-1) * wv
        return cls(a=a, ae=pairs.sum_i(a[:, None] * e), fallback=fallback)

    def laplacian(self, f, V, pairs: Pairs, grad: torch.Tensor) -> torch.Tensor:
        """<lap f>_i (N,) with the corrected gradient ``grad`` (N, d); Morris on fallback rows."""
        r = pairs.r_ij.clamp(min=1e-12 * pairs.h)
        lap = pairs.sum_i(self.a * (f[pairs.i] - f[pairs.j]) / r) - (self.ae * grad).sum(-1)
        if bool(self.fallback.any()):
            lap = torch.where(self.fallback, laplacian_morris(f, V, pairs), lap)
        return lap


def gradient_fi(f, V, pairs: Pairs, L: torch.Tensor, H: torch.Tensor) -> torch.Tensor:
    """Second-order gradient L_i sum_j V_j [f_j - f_i - 1/2 x_ji x_ji : H_i] gradW_ij (N, d).

    H: (N, nc) symmetric components (``HessianSolver.hessian``).
    """
    d = pairs.dim
    comps = _components(d)
    x_ji = -pairs.x_ij
    Hi = H[pairs.i]
    quad = sum(
        (1.0 if m == n else 2.0) * x_ji[:, m] * x_ji[:, n] * Hi[:, c]
        for c, (m, n) in enumerate(comps)
    )
    df = f[pairs.j] - f[pairs.i] - 0.5 * quad
    g = pairs.sum_i((V[pairs.j] * df)[:, None] * pairs.gradW_ij)
    return torch.einsum("nab,nb->na", L, g)


class Operators:
    """Gradient and Laplacian of one operator set on one step's pairs (geometry cached).

    Args:
        name: 'standard' | 'corrected' | 'second_order'. V: (N,) volumes. pairs: geometry.
        iterations: gradient/Hessian fixed-point passes of the second-order set; 0 = the
            exact fixed point by one joint per-particle solve.
        mask: (N,) bool, particles j that contribute to corrections (e.g. fluid only).
        cond_max: Bonet-Lok rows above this condition number fall back (``correction_matrix``).
    Attributes: ``fallback`` (N,) rows of the Hessian solve that fell back (or None);
    ``n_fallback`` their count (host int, computed once).
    """

    def __init__(
        self, name: str, V, pairs: Pairs, *, iterations: int = 0, mask=None, cond_max=None
    ):
        if name not in OPERATOR_SETS:
            raise ValueError(f"operators = {name!r}: allowed {list(OPERATOR_SETS)}")
        self.name, self.V, self.pairs, self.iterations = name, V, pairs, int(iterations)
        self.L = None
        self.hs = None
        if name != "standard":
            Vm = V if mask is None else V * mask.to(V.dtype)
            self.L, self.L_fallback = correction_matrix(Vm, pairs, cond_max=cond_max)
            if name == "corrected":
                self.hs = FatehiManzari.build(V, pairs, self.L, mask=mask)
            else:
                self.hs = HessianSolver.build(V, pairs, kind="FI", mask=mask)
        self.fallback = None if self.hs is None else self.hs.fallback
        self.n_fallback = 0 if self.hs is None else int(self.hs.fallback.sum())

    def gradient(self, f: torch.Tensor) -> torch.Tensor:
        if self.name == "standard":
            return gradient(f, self.V, self.pairs)
        g = gradient(f, self.V, self.pairs, self.L)
        if self.name == "corrected":
            return g
        return self.gradient_and_hessian(f)[0]

    def _joint(self):
        """Geometry of the joint solve: C (N, d, nc), D (N, nc, d) and the LU of M - D C.

        The FI pair  g = a - C H  (a: corrected gradient) and  M H = b - D g  has the fixed
        point (M - D C) H = b - D a, g = a - C H: one nc x nc solve per particle instead of
        the passes (which converge linearly, ~0.4 per pass, on 0.3 dx disorder).
        """
        if getattr(self, "_jc", None) is None:
            pairs, V = self.pairs, self.V
            d = pairs.dim
            comps = _components(d)
            x_ji = -pairs.x_ij
            mult = [1.0 if m == n else 2.0 for m, n in comps]
            X = torch.stack([mu * x_ji[:, m] * x_ji[:, n] for mu, (m, n) in zip(mult, comps)], -1)
            Cn = pairs.sum_i(
                0.5 * V[pairs.j][:, None, None] * pairs.gradW_ij[:, :, None] * X[:, None, :]
            )
            C = torch.einsum("nab,nbc->nac", self.L, Cn)  # (N, d, nc)
            D = pairs.sum_i((self.hs.w[:, None, None] * self.hs.E[:, :, None]) * x_ji[:, None, :])
            M = torch.linalg.lu_solve(
                *self.hs.lu,
                torch.eye(C.shape[-1], dtype=C.dtype, device=C.device).expand(C.shape[0], -1, -1),
            )
            # M above is M^-1 (from the stored LU); the joint matrix is M - D C = M (I - M^-1 D C)
            J = torch.eye(C.shape[-1], dtype=C.dtype, device=C.device) - M @ (D @ C)
            self._jc = (C, D, M, torch.linalg.lu_factor(J))
        return self._jc

    def gradient_and_hessian(self, f: torch.Tensor):
        """(grad (N, d), H (N, nc)) of the second-order set at the fixed point of
        gradient -> FI Hessian -> FI gradient (joint solve; ``iterations`` > 0 for passes)."""
        if self.iterations > 0:
            g = gradient(f, self.V, self.pairs, self.L)
            H = None
            for _ in range(self.iterations):
                H = self.hs.hessian(f, self.V, self.pairs, g)
                g = gradient_fi(f, self.V, self.pairs, self.L, H)
            return g, H
        C, D, Minv, J = self._joint()
        a = gradient(f, self.V, self.pairs, self.L)
        b = self.hs.hessian(f, self.V, self.pairs, None)  # M^-1 b (no gradient term)
        rhs = b - (Minv @ (D @ a[:, :, None]))[:, :, 0]
        H = torch.linalg.lu_solve(*J, rhs[:, :, None])[:, :, 0]
        g = a - (C @ H[:, :, None])[:, :, 0]
        return g, H

    def laplacian(self, f: torch.Tensor) -> torch.Tensor:
        if self.name == "standard":
            return laplacian_morris(f, self.V, self.pairs)
        if self.name == "corrected":
            return self.hs.laplacian(f, self.V, self.pairs, gradient(f, self.V, self.pairs, self.L))
        g, H = self.gradient_and_hessian(f)
        lap = H[:, : self.pairs.dim].sum(-1)
        if self.n_fallback:
            lap = torch.where(self.hs.fallback, laplacian_morris(f, self.V, self.pairs), lap)
        return lap
