"""SPH operators on a pair list: gather -> per-pair expression -> one scatter.

Notation (NUMERICS.md §1): x_ij = x_i - x_j, r_ij = |x_ij|, gradW_ij = W'(r_ij) x_ij / r_ij
(gradient with respect to x_i), V_j = m_j / rho_j. Every operator takes the per-step
:class:`Pairs` geometry so that W and gradW are computed once per step and reused by every
operator and Krylov iteration.
"""

from __future__ import annotations

import torch

from .neighbourhood import Neighbourhood
from .pairs import Pairs, dot, pair_geometry, scatter_sum

__all__ = [
    "Neighbourhood",
    "Pairs",
    "artificial_viscosity",
    "continuity",
    "correction_matrix",
    "density_summation",
    "divergence",
    "dot",
    "gradient",
    "gradient_sum",
    "gradient_symmetric",
    "laplacian_morris",
    "morris_coefficient",
    "morris_weights",
    "pair_geometry",
    "scatter_sum",
    "shepard",
    "viscous_morris",
]


def density_summation(m: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """rho_i = m_i W(0) + sum_j m_j W_ij  [kg/m^3], (N,)."""
    return m * pairs.w0 + pairs.sum_i(m[pairs.j] * pairs.w_ij)


def shepard(V: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """Kernel sum (Shepard factor) S_i = V_i W(0) + sum_j V_j W_ij (1 inside the fluid)."""
    return V * pairs.w0 + pairs.sum_i(V[pairs.j] * pairs.w_ij)


def continuity(rho: torch.Tensor, v: torch.Tensor, V: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """drho_i/dt = -rho_i <div v>_i = rho_i sum_j V_j (v_i - v_j) . gradW_ij  [kg/m^3/s]."""
    v_ij = v[pairs.i] - v[pairs.j]
    return rho * pairs.sum_i(V[pairs.j] * dot(v_ij, pairs.gradW_ij))


# ---------------------------------------------------------------------- gradient / divergence
def gradient(f: torch.Tensor, V: torch.Tensor, pairs: Pairs, L: torch.Tensor | None = None):
    """Difference-form gradient <grad f>_i = L_i sum_j V_j (f_j - f_i) gradW_ij.

    Args:
        f: (N,) scalar or (N, k) field. V: (N,) volumes. L: optional (N, d, d) correction
            matrices (``correction_matrix``); exact for linear f when given.
    Returns: (N, d) or (N, k, d).
    """
    df = f[pairs.j] - f[pairs.i]
    w = V[pairs.j]
    if f.dim() == 1:
        g = pairs.sum_i((w * df)[:, None] * pairs.gradW_ij)
        return g if L is None else torch.einsum("nab,nb->na", L, g)
    g = pairs.sum_i((w[:, None] * df)[:, :, None] * pairs.gradW_ij[:, None, :])
    return g if L is None else torch.einsum("nab,nkb->nka", L, g)


def gradient_symmetric(f: torch.Tensor, rho: torch.Tensor, m: torch.Tensor, pairs: Pairs):
    """Momentum-conserving form (grad f / rho)_i = sum_j m_j (f_i/rho_i^2 + f_j/rho_j^2) gradW_ij.

    Returns (N, d), units of f / (rho m). Used for the pressure force -grad p / rho.
    """
    a = f / (rho * rho)
    return pairs.sum_i((m[pairs.j] * (a[pairs.i] + a[pairs.j]))[:, None] * pairs.gradW_ij)


def gradient_sum(f: torch.Tensor, V: torch.Tensor, pairs: Pairs) -> torch.Tensor:
    """Sum-form gradient sum_j V_j (f_i + f_j) gradW_ij (N, d); = -D^T in the V inner product."""
    return pairs.sum_i((V[pairs.j] * (f[pairs.i] + f[pairs.j]))[:, None] * pairs.gradW_ij)


def divergence(u: torch.Tensor, V: torch.Tensor, pairs: Pairs, L: torch.Tensor | None = None):
    """Difference-form divergence <div u>_i = sum_j V_j (u_j - u_i) . (L_i gradW_ij), (N,)."""
    du = u[pairs.j] - u[pairs.i]
    g = pairs.gradW_ij if L is None else torch.einsum("pab,pb->pa", L[pairs.i], pairs.gradW_ij)
    return pairs.sum_i(V[pairs.j] * dot(du, g))


def correction_matrix(
    V: torch.Tensor,
    pairs: Pairs,
    *,
    mask: torch.Tensor | None = None,
    rcond: float = 1e-3,
    cond_max: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Kernel-gradient correction L_i = [sum_j V_j gradW_ij (x) (x_j - x_i)]^-1 (Bonet-Lok).

    Rows whose moment matrix B_i is ill-conditioned fall back to the identity (the plain
    kernel gradient): |det B_i| below ``rcond`` (truncated support near a free surface, the
    full-support value being 1), or, given ``cond_max``, a Frobenius condition number
    kappa_i = ||B_i||_F ||B_i^-1||_F / d above it (1 for an isotropic support; a support
    squeezed into near-lines, as at the hyperbolic points of a Taylor-Green vortex, reaches
    kappa ~ 50 and its inverse amplifies round-off and noise into a blow-up).
    ``mask`` (N,) bool limits which particles j contribute (e.g. fluid only).

    Returns (L (N, d, d), fallback (N,) bool).
    """
    d = pairs.dim
    Vm = V if mask is None else V * mask.to(V.dtype)
    nl = pairs.nl
    fast = V.dtype == torch.float64 and pairs.x is not None and nl is not None
    if fast and not any(nl.grid.periodic) and pairs.grad_matrices() is not None:
        # B[a, b] = sum_j V_j (gradW_ij)_a (x_j - x_i)_b: x_j - x_i is x_ji without wraps
        B = pairs.grad_tensor(pairs.x, Vm).transpose(1, 2)
    else:  # per pair; gradW_ij = (W'/r) x_ij makes B symmetric: d(d+1)/2 sums, not d^2
        g = pairs.gradW_ij * Vm[pairs.j][:, None]
        x = pairs.x_ij
        B = g.new_empty((pairs.n, d, d))
        for a in range(d):  # one 1-D pair sum per entry (stacking pair columns costs more)
            for b in range(a, d):
                B[:, a, b] = B[:, b, a] = -pairs.sum_i(g[:, a] * x[:, b])
    eye = torch.eye(d, device=B.device, dtype=B.dtype).expand_as(B)
    if d == 2:  # closed form: no batched LAPACK call
        a, b, c, e = B[:, 0, 0], B[:, 0, 1], B[:, 1, 0], B[:, 1, 1]
        det = a * e - b * c
        bad = ~(det.abs() > rcond) | ~torch.isfinite(det)
        if cond_max is not None:  # ||B||_F ||B^-1||_F = ||B||_F^2 / |det B| for 2 x 2
            kappa = (a * a + b * b + c * c + e * e) / (2.0 * det.abs().clamp(min=1e-300))
            bad = bad | (kappa > cond_max)
        det = torch.where(bad, torch.ones_like(det), det)
        Linv = torch.stack([torch.stack([e, -b], -1), torch.stack([-c, a], -1)], -2)
        Linv = Linv / det[:, None, None]
        return torch.where(bad[:, None, None], eye, Linv), bad
    det = torch.linalg.det(B) if B.shape[0] else B.new_zeros(0)
    bad = ~(det.abs() > rcond) | ~torch.isfinite(det)
    B = torch.where(bad[:, None, None], eye, B)
    L = torch.linalg.inv(B)
    if cond_max is not None:
        kappa = torch.linalg.matrix_norm(B) * torch.linalg.matrix_norm(L) / d
        bad = bad | (kappa > cond_max)
        L = torch.where(bad[:, None, None], eye, L)
    return L, bad


# ---------------------------------------------------------------------- second derivatives
def laplacian_morris(f: torch.Tensor, V: torch.Tensor, pairs: Pairs, eta2: float | None = None):
    """Morris Laplacian <lap f>_i = 2 sum_j V_j (f_i - f_j) (x_ij . gradW_ij) / (r_ij^2 + eta^2).

    f: (N,) or (N, k). eta^2 = 0.001 h^2 by default. Symmetric after row scaling by V_i.
    """
    if eta2 is None:
        eta2 = 0.001 * pairs.h**2
    c = 2.0 * V[pairs.j] * (pairs.dw_ij * pairs.r_ij) / (pairs.r_ij**2 + eta2)
    df = f[pairs.i] - f[pairs.j]
    return pairs.sum_i(c * df if f.dim() == 1 else c[:, None] * df)


def morris_weights(V: torch.Tensor, pairs: Pairs, eta2: float | None = None) -> torch.Tensor:
    """Per-pair Morris Laplacian weights a_ij = 2 V_j (x_ij . gradW_ij)/(r^2 + eta^2) (<= 0).

    <lap f>_i = sum_j a_ij (f_i - f_j); the operator's diagonal is sum_j a_ij.
    """
    if eta2 is None:
        eta2 = 0.001 * pairs.h**2
    return 2.0 * V[pairs.j] * (pairs.dw_ij * pairs.r_ij) / (pairs.r_ij**2 + eta2)


def morris_coefficient(m_j, rho_i, rho_j, mu: float, pairs: Pairs, eta2=None) -> torch.Tensor:
    """Per-pair c_ij = 2 mu m_j W'_ij r_ij / (rho_i rho_j (r_ij^2 + eta^2)) (P,), eta^2 =
    0.001 h^2 by default: (nu lap v)_i = sum_j c_ij v_ij (Morris, Fox & Zhu 1997)."""
    if eta2 is None:
        eta2 = 0.001 * pairs.h**2
    r = pairs.r_ij
    return (2.0 * mu) * m_j * (pairs.dw_ij * r) / (rho_i * rho_j * (r * r + eta2))


def viscous_morris(
    v: torch.Tensor,
    m: torch.Tensor,
    rho: torch.Tensor,
    mu: float,
    pairs: Pairs,
    eta2=None,
    pair_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Laminar viscous acceleration (Morris, Fox & Zhu 1997), constant dynamic viscosity mu:

        (nu lap v)_i = sum_j m_j 2 mu (x_ij . gradW_ij) / (rho_i rho_j (r_ij^2 + eta^2)) v_ij.

    ``pair_mask`` (P,) weights pairs (e.g. 0 for fluid-wall pairs of free-slip walls).
    Returns (N, d) [m/s^2].
    """
    c = morris_coefficient(m[pairs.j], rho[pairs.i], rho[pairs.j], mu, pairs, eta2)
    if pair_mask is not None:
        c = c * pair_mask
    return pairs.sum_i(c[:, None] * (v[pairs.i] - v[pairs.j]))


def artificial_viscosity(
    v: torch.Tensor,
    m: torch.Tensor,
    rho: torch.Tensor,
    pairs: Pairs,
    *,
    alpha: float,
    c0: float,
    eta2=None,
) -> torch.Tensor:
    """Monaghan artificial viscosity acceleration, (N, d) [m/s^2]:

    -sum_j m_j Pi_ij gradW_ij,  Pi_ij = -alpha c0 h mu_ij / rho_bar,
    mu_ij = v_ij . x_ij / (r_ij^2 + eta^2) for v_ij . x_ij < 0, else 0.
    """
    if eta2 is None:
        eta2 = 0.001 * pairs.h**2
    v_ij = v[pairs.i] - v[pairs.j]
    vx = dot(v_ij, pairs.x_ij)
    mu_ij = torch.clamp(vx, max=0.0) / (pairs.r_ij**2 + eta2)
    rho_bar = 0.5 * (rho[pairs.i] + rho[pairs.j])
    pi_ij = -alpha * c0 * pairs.h * mu_ij / rho_bar
    return pairs.sum_i((-m[pairs.j] * pi_ij)[:, None] * pairs.gradW_ij)
