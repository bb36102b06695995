"""SPH operators on a pair list: gather -> per-pair expression -> one scatter.

Notation (NUMERICS.md §1): x_ij = x_i - x_j, r_ij = |x_ij|, gradW_ij = W'(r_ij) x_ij / r_ij
(gradient with respect to x_i), V_j = m_j / rho_j. Every operator takes the per-step
:class:`Pairs` geometry so that W and gradW are computed once per step and reused by every
operator and Krylov iteration.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import torch

from .kernels import Kernel
from .neighbours import NeighbourList, NeighbourSearch


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise dot product of (P, d) tensors -> (P,). Component sums: faster than
    ``(a * b).sum(-1)`` for d = 2, 3 on CPU."""
    out = a[:, 0] * b[:, 0]
    for k in range(1, a.shape[1]):
        out = out + a[:, k] * b[:, k]
    return out


def scatter_sum(src: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """out[k] = sum of src[p] over pairs p with index[p] = k; out has n rows.

    The single reduction used by all operators (segment_sum in JAX-SPH, PyG ``scatter``).
    """
    out = torch.zeros((n, *src.shape[1:]), device=src.device, dtype=src.dtype)
    return out.index_add_(0, index, src)


@dataclass
class Pairs:
    """Per-step pair geometry.

    Attributes:
        i, j: (P,) pair indices (sorted by i). n: number of particles.
        x_ij: (P, d) separation x_i - x_j (minimum image) [m]. r_ij: (P,) distance [m].
        w_ij: (P,) W(r_ij). dw_ij: (P,) W'(r_ij). gradW_ij: (P, d) gradient wrt x_i.
        w0: kernel self value W(0). h: smoothing length [m].
    """

    i: torch.Tensor
    j: torch.Tensor
    n: int
    x_ij: torch.Tensor
    r_ij: torch.Tensor
    w_ij: torch.Tensor
    dw_ij: torch.Tensor
    gradW_ij: torch.Tensor
    w0: float
    h: float
    nl: NeighbourList | None = None  # the list the pairs come from (CSR row sums)
    x: torch.Tensor | None = None  # (N, d) the positions the geometry is computed at
    _G: list | None = field(default=None, repr=False)  # gradient matrices (grad_matrices)

    @property
    def dim(self) -> int:
        return int(self.x_ij.shape[1])

    def grad_matrices(self) -> list | None:
        """The d sparse (n x n) CSR matrices G_b[i, j] = (gradW_ij)_b on the list's rows
        (int32 indices), built once per pair geometry; None without a whole list attached."""
        nl = self.nl
        if self._G is None and nl is not None and nl.n_pairs == self.i.numel() > 0:
            if nl.n_pairs < 2**31 - 1:
                crow, col = nl.csr_indices()
                with warnings.catch_warnings():  # "sparse CSR support is in beta"
                    warnings.simplefilter("ignore", UserWarning)
                    self._G = [
                        torch.sparse_csr_tensor(
                            crow,
                            col,
                            self.gradW_ij[:, b].contiguous(),
                            (self.n, self.n),
                            check_invariants=False,
                        )
                        for b in range(self.dim)
                    ]
        return self._G

    def grad_tensor(self, F: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
        """T_i[k, b] = sum_j V_j (F_jk - F_ik) (gradW_ij)_b, (n, k, d) for F (n, k): the
        uncorrected gradient of each column of F (the moment matrix for F = x). In float64
        as the SpMMs G_b [V F, V] (no per-pair temporaries; the difference F_j - F_i is
        formed after the sums, a cancellation of eps |F| / |dF| that float32 cannot afford)."""
        G = self.grad_matrices() if F.dtype == torch.float64 else None
        if G is None or F.dtype != self.gradW_ij.dtype:
            dF = F[self.j] - F[self.i]
            w = V[self.j]
            return self.sum_i((w[:, None] * dF)[:, :, None] * self.gradW_ij[:, None, :])
        R = torch.cat([V[:, None] * F, V[:, None]], dim=1)
        outs = [Gb @ R for Gb in G]
        return torch.stack([o[:, :-1] - F * o[:, -1:] for o in outs], dim=-1)

    def sum_i(self, per_pair: torch.Tensor) -> torch.Tensor:
        """Scatter a per-pair quantity onto particle i: (P, ...) -> (n, ...).

        One sparse CSR matmul with the list's summation matrix (pairs are sorted by i);
        ``index_add_`` where no list is attached or the dtype is not floating.
        """
        S = None
        if self.nl is not None and per_pair.is_floating_point() and per_pair.dim() >= 1:
            S = self.nl.summation_matrix(per_pair.dtype)
        if S is None or per_pair.shape[0] != S.shape[1] or per_pair.shape[0] == 0:
            return scatter_sum(per_pair, self.i, self.n)
        tail = per_pair.shape[1:]
        out = S @ per_pair.reshape(per_pair.shape[0], -1)
        return out.reshape((self.n, *tail))


def pair_geometry(
    x: torch.Tensor, nl: NeighbourList, kernel: Kernel, search: NeighbourSearch | None = None
) -> Pairs:
    """Pair geometry for the current positions x (N, d) on the list ``nl``.

    Pairs of the Verlet list beyond the support get W = gradW = 0.
    """
    i, j = nl.i, nl.j
    x_ij = torch.index_select(x, 0, i) - torch.index_select(x, 0, j)
    if search is not None:
        x_ij = search.minimum_image(x_ij)
    r_ij = torch.sqrt(dot(x_ij, x_ij))
    w_ij, dw_ij = kernel.w_dw(r_ij)
    gradW_ij = (dw_ij / r_ij.clamp(min=1e-12 * kernel.h))[:, None] * x_ij
    return Pairs(
        i=i,
        j=j,
        n=nl.n,
        x_ij=x_ij,
        r_ij=r_ij,
        w_ij=w_ij,
        dw_ij=dw_ij,
        gradW_ij=gradW_ij,
        w0=kernel.w0(),
        h=kernel.h,
        nl=nl,
        x=x,
    )


# ---------------------------------------------------------------------- density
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


class Neighbourhood:
    """The neighbour-list life cycle for a scheme: rebuild when the skin is exceeded (the
    caller's decision, jax-md style), reorder the state on rebuild, then the pair geometry.

    Holds topology only (the current :class:`NeighbourList`), never particle fields.

    Args:
        search: a :class:`NeighbourSearch`. kernel: the smoothing kernel.
        sort: reorder particles by cell on every rebuild (locality).
    """

    def __init__(self, search: NeighbourSearch, kernel: Kernel, *, sort: bool = True):
        self.search = search
        self.kernel = kernel
        self.sort = sort
        self.nl: NeighbourList | None = None
        self.n_builds = 0
        self.build_seconds = 0.0  # wall time spent in builds (synchronised on CUDA)
        self.version = 0  # bumped on every rebuild (caches keyed on it)
        self._last = None  # (x, version, pairs) of the last update
        self._walls = None  # (version, WallPairs | None)

    def rebuild(self, state):
        """Build a new list from ``state.x``; returns the state in the list's order."""
        t0 = time.perf_counter()
        self.nl = self.search.build(state.x, sort=self.sort)
        if state.x.is_cuda:
            torch.cuda.synchronize(state.x.device)
        self.build_seconds += time.perf_counter() - t0
        self.n_builds += 1
        self.version += 1
        state = state.permute(self.nl.order) if self.sort else state
        x = self.search.wrap(state.x)
        return state.replace(x=x)

    def update(self, state, *, force: bool = False, geometry: bool = True):
        """Rebuild if needed; return (state, pairs) with pairs at ``state.x``.

        The pair geometry of the last call is reused when ``state.x`` is the very tensor it
        was computed from (a scheme asking again at unchanged positions costs nothing).
        ``geometry=False`` only keeps the list valid and returns (state, None) (for fused
        kernels that form the geometry themselves, ``torchsph.fused``).
        """
        last = self._last
        if not force and last is not None and last[0] is state.x and last[1] == self.version:
            return state, last[2]
        if force or self.nl is None or self.search.needs_rebuild(self.nl, state.x):
            state = self.rebuild(state)
        elif any(self.search.periodic):
            state = state.replace(x=self.search.wrap(state.x))
        if not geometry:
            return state, None
        pairs = pair_geometry(state.x, self.nl, self.kernel, self.search)
        self._last = (state.x, self.version, pairs)
        return state, pairs

    def wall_pairs(self, kind: torch.Tensor, pairs: Pairs):
        """The fluid-wall pairs (:class:`torchsph.boundary.WallPairs`, None without walls) of
        the current list, built once per rebuild and shared by every scheme."""
        if self._walls is not None and self._walls[0] == self.version:
            return self._walls[1]
        from .boundary import WallPairs
        from .state import FLUID, WALL

        wall = kind == WALL
        wp = WallPairs.from_pairs(pairs, wall, kind == FLUID) if bool(wall.any()) else None
        self._walls = (self.version, wp)
        return wp

    def restore(self, x_ref: torch.Tensor) -> None:
        """Rebuild the list exactly as it was from its build positions (restart)."""
        self.nl = self.search.build(x_ref, sort=False)
        self.n_builds += 1
        self.version += 1
