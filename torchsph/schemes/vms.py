"""Velocity-pressure monolithic implicit scheme with VMS stabilisation (the report's method).

Per step (positions frozen at x^n, implicit Euler; report eq. (6), NUMERICS §5.3), with
beta := tau rho / dt and tau = [tau_dyn rho/dt + c1 mu/h_e^2 + c2 rho |a|/h_e]^-1:

    [ I - (1-beta) dt nu L_v ] u + (dt/rho) G p       = u^n + beta dt nu L_v u^n + dt g
    (1-beta) rho D u         - beta dt L_p p          = -beta rho D u^n

then x^{n+1} = x^n + dt u^{n+1} (plus optional particle shifting). The convective velocity
in tau is a = 0 (Lagrangian) unless shifting is on (then |a| = mean |dr| / dt), so
beta = 1 / (tau_dyn + c1 nu dt / h_e^2 + c2 |a| dt / h_e) is one number per step; h_e = diameter
of the circle (2D) / sphere (3D) with the area (volume) of one background (neighbour-search)
cell. beta -> 1 (water): row 2 is the ISPH pressure Poisson equation; beta -> 0 (very
viscous): fully implicit viscosity with a PSPG-scaled pressure stabilisation (Stokes).

Discrete operators, all from the per-step pair list (fluid rows i, neighbours j fluid or wall):

    (G p)_i   = sum_j V_j (p_j - p_i) L_i gradW_ij       pairing = consistent (default)
    (G p)_i   = sum_j V_j (p_i L_i + p_j L_j) gradW_ij   pairing = adjoint (D = -G^T)
    (D u)_i   = sum_j V_j (u_j - u_i) . L_i gradW_ij                (corrected difference div.)
    (L f)_i   = sum_j a_ij (f_i - f_j),  a_ij = 2 V_j (x_ij . gradW_ij) / (r_ij^2 + eta^2)  (Morris)

with L_i the Bonet-Lok correction (identity when ``correction=False``, on walls and where
ill-conditioned). The adjoint pair satisfies D = -G^T in the volume-weighted inner product
<a, b>_V = sum_i V_i a_i b_i on the whole particle set (NUMERICS §5.4; :func:`sum_gradient`,
tested against dense matrices). The default is the consistent pair, exact for linear p on any
support: a resting tank is then a discrete equilibrium (tests/test_vms.py tank, 2 s:
|u| = 4e-7 sqrt(gH)). With the adjoint pair the same tank drifts: plain kernels |u| = 1e-3
m/s at 0.25 s, 0.11 m/s at 2 s (the sum gradient is inconsistent on the truncated supports
below the free surface); with correction it blows up within 0.75 s. Walls are Adami et al. (2012) dummy
particles closed by affine extrapolation from the fluid: p_w = sum_f p_f W_wf / sum_f W_wf +
g . sum_f rho x_wf W_wf / sum_f W_wf (the hydrostatic Neumann condition n . grad p = rho n .
g), the no-slip viscous ghost u_w = 2 v_wall - sum_f u_f W_wf / sum_f W_wf, and v_wall in the
divergence. That is ``walls = adami``; the default ``walls = mirror`` (the ISPH scheme's)
keeps the geometry and the velocity ghost but closes the pressure pair-wise, as seen from
each fluid row i: p_w - p_i = rho (g - a_w) . (x_w - x_i), a known difference, so the wall
pairs leave the linear operator and carry the hydrostatic Neumann condition exactly.
Measured on the Lobovsky dam break at dx = 1 cm: with Adami walls and the lagged surface
gradient the run stopped at t* = 4.65 (5 % of the fluid lost), mirrored with
``surface_extrapolation = gravity`` it runs to t* = 8. Free-surface particles
(torchsph.free_surface) get the Dirichlet row p = p_s = fs_offset dx |grad p*| (the surface
half a spacing beyond them; grad p* = rho g, or with ``surface_extrapolation = lagged`` the
previous step's G p), and the missing (air) part of their neighbours' supports holds ghosts
p_i + grad p* . x_gi in L_p (a constant flux -2 grad p* . sum_j V_j gradW_ij, the ISPH
scheme's rule): without these air ghosts a resting tank goes unstable after ~1 s. A domain
without a free surface pins p = 0 at one fluid particle (the gauge) and projects the continuity
rows onto zero V-weighted mean, so the pinned row takes no point source. Optional: relaxed
density invariance (alpha), orthogonal subscales (oss), particle shifting (torchsph.shifting;
on by default in disordering scenes; ``shifting_walls = tangential`` drops the part of a shift
into a wall), and a kinematic wall guard (fluid closer than wall_guard dx to a wall loses its
velocity into the wall).

Solver: the block operator is applied matrix-free (one gather-multiply-``index_add_`` pass
over the fluid-row pairs per application); unknowns are scaled to velocities,
q = p dt / (rho h), and row 2 multiplied by h / rho, so every block is O(1):

    [[A11, h G], [(1-beta) h D, -beta h^2 L_p]]  (adjoint pair: A21 = -(1-beta) A12^T).

Flexible GMRES (or BiCGStab) is right-preconditioned by the upper block-triangular
P = [[A11^, A12], [0, S^]]: z_q = S^^-1 r_q, then z_u = A11^^-1 (r_u - A12 z_q), with
a Cahouet-Chabard-type inverse of the Schur complement S = A22 - A21 A11^-1 A12, which is
positive here (symbol h^2 k^2 [beta + (1-beta)/(1 + c k^2)], c = (1-beta) nu dt; NUMERICS
§5.6 up to its sign convention):

    S^-1 ~ (h^2 (-L_p))^-1 + (1-beta) c / h^2 (I + beta c (-L_p))^-1,

each term one background-cell multigrid V-cycle on a V-weighted Morris Laplacian (plain and
shifted; free surface Dirichlet, walls Neumann by truncation), or Jacobi. The shifted
second term (instead of Cahouet-Chabard's mass matrix) is also right for the modes that D G
annihilates (S = beta h^2 k^2 there): 7 instead of 22 FGMRES iterations at nu dt/dx^2 =
1000. A11^^-1 is Jacobi or one V-cycle on V + (1-beta) dt nu V (-L_v) (no-slip walls
Dirichlet, their coupling doubled for the mirrored ghost). The solve starts from the
previous step's (u, p). There is no viscous time-step limit (stable_dt).

Report: shared/seed/report-en.md §3; NUMERICS.md §5. Codina (2001) CMAME 190:2681 (ASGS tau),
Cahouet & Chabard (1988) IJNMF 8:869 (Schur preconditioner).
"""

from __future__ import annotations

import math
import time

import torch

from ..boundary import WallPairs
from ..config.keys import NONNEG, POS, ConfigError, boolean, has_free_surface, number, string
from ..consistent import OPERATOR_SETS, Operators
from ..distributed.solve import owned_sum, unanchored_roots
from ..free_surface import detect, outward_normal
from ..linalg.adjoint import solve_with_adjoint
from ..linalg.krylov import SolverError, bicgstab, gmres
from ..linalg.multigrid import BackgroundCellMultigrid, csr_rows, make_csr
from ..linalg.poisson import ParticleLaplacian
from ..operators import Neighbourhood, Pairs, correction_matrix, dot, morris_weights, scatter_sum
from ..shifting import fluid_speed_max, shift_displacement
from ..state import FLUID, WALL, ParticleState
from . import scene_defaults
from .base import Contract, Scheme, SolveRecord


# ---------------------------------------------------------------------- operator pair
def sum_gradient(p: torch.Tensor, V: torch.Tensor, pairs: Pairs, L: torch.Tensor | None = None):
    """Corrected sum-form gradient (G p)_i = sum_j V_j (p_i L_i + p_j L_j) gradW_ij, (N, d).

    The negative V-adjoint of :func:`difference_divergence`: sum_i V_i q_i (D u)_i =
    -sum_i V_i u_i . (G q)_i for all q, u (gradW_ji = -gradW_ij). With constant L = B^-1
    it is exact for linear p in a full support.
    """
    g = pairs.gradW_ij
    if L is None:
        return pairs.sum_i((V[pairs.j] * (p[pairs.i] + p[pairs.j]))[:, None] * g)
    gi = torch.einsum("pab,pb->pa", L[pairs.i], g)
    gj = torch.einsum("pab,pb->pa", L[pairs.j], g)
    Vj = V[pairs.j][:, None]
    return pairs.sum_i(Vj * (p[pairs.i][:, None] * gi + p[pairs.j][:, None] * gj))


def difference_divergence(
    u: torch.Tensor, V: torch.Tensor, pairs: Pairs, L: torch.Tensor | None = None
):
    """Corrected difference divergence (D u)_i = sum_j V_j (u_j - u_i) . L_i gradW_ij, (N,)."""
    g = pairs.gradW_ij if L is None else torch.einsum("pab,pb->pa", L[pairs.i], pairs.gradW_ij)
    return pairs.sum_i(V[pairs.j] * dot(u[pairs.j] - u[pairs.i], g))


def element_length(cell_size, dim: int) -> float:
    """h_e = diameter of the circle (2D) / sphere (3D) with one background cell's area/volume:
    2 sqrt(A/pi) = 1.1284 r_c (2D), (6 V / pi)^(1/3) = 1.2407 r_c (3D) [m]."""
    vol = math.prod(float(c) for c in cell_size)
    if dim == 2:
        return 2.0 * math.sqrt(vol / math.pi)
    return (6.0 * vol / math.pi) ** (1.0 / 3.0)


def stabilisation_beta(
    *, dt: float, nu: float, h_e: float, tau_dyn=1.0, c1=4.0, c2=2.0, a=0.0
) -> float:
    """beta = tau rho / dt with tau = [tau_dyn rho/dt + c1 mu/h_e^2 + c2 rho |a|/h_e]^-1
    (rho cancels): beta = 1 / (tau_dyn + c1 nu dt / h_e^2 + c2 |a| dt / h_e)."""
    return 1.0 / (tau_dyn + c1 * nu * dt / h_e**2 + c2 * abs(a) * dt / h_e)


# ---------------------------------------------------------------------- per-step system
class _Shifted:
    """CSR operator s_i + c A (A a ParticleLaplacian's V-weighted -Laplacian) for the
    multigrid: the velocity block V + c V (-L_v)."""

    def __init__(self, lap: ParticleLaplacian, shift: torch.Tensor, c: float):
        A = lap.to_csr()
        rows = csr_rows(A)
        cols = A.col_indices().to(torch.int64)
        vals = c * A.values()
        vals = vals + torch.where(rows == cols, shift[rows], torch.zeros_like(vals))
        self._A = make_csr(A.crow_indices(), cols, vals, tuple(A.shape))
        self._diag = shift + c * lap.diagonal()
        self.index = lap.index

    def to_csr(self):
        return self._A

    def diagonal(self):
        return self._diag


def resolve_walls(walls: str | None, pairing: str, operators: str) -> str:
    """The wall model for ``scheme.walls`` (None: mirror where the pairing and operator set
    allow it, else adami); raises ValueError for an unknown or unsupported combination (mirrored
    walls need the consistent difference gradient)."""
    plain = pairing == "consistent" and operators != "second_order"
    if walls is None:
        return "mirror" if plain else "adami"
    if walls not in ("adami", "mirror"):
        raise ValueError(f"scheme.walls = {walls!r}: allowed 'adami', 'mirror'")
    if walls == "mirror" and not plain:
        raise ValueError(
            f"scheme.walls = mirror with scheme.pairing = {pairing}, scheme.operators = "
            f"{operators}: mirrored walls need pairing = consistent and operators = standard or "
            "corrected (a difference gradient); use scheme.walls = adami"
        )
    return walls


class BlockSystem:
    """The scaled VMS block system of one step, applied matrix-free.

    Unknowns X (n_f, d + 1): columns 0..d-1 the fluid velocities u [m/s], column d the scaled
    pressure q = p dt / (rho h) [m/s]. ``apply(X)`` is the linear operator; ``rhs`` the
    right-hand side (wall and hydrostatic constants moved there).

    Args:
        pairs: geometry at x^n. V: (N,) volumes. kind: (N,) kinds. dirichlet: (N,) bool
            (free surface / gauge: p = 0). v_wall: (N, d) wall velocities or None.
        rho, nu, dt, beta, gravity (d,), h: constants. correction: use Bonet-Lok L_i.
        no_slip: no-slip (ghost velocity) or free-slip walls.
        domain: the :class:`~torchsph.distributed.domain.Domain` of a distributed run (rows
            of owned and ghost fluid particles; the gauge mean is taken over owned rows).
    """

    def __init__(
        self,
        pairs: Pairs,
        V: torch.Tensor,
        kind: torch.Tensor,
        dirichlet: torch.Tensor,
        *,
        rho: float,
        nu: float,
        dt: float,
        beta: float,
        gravity: torch.Tensor,
        h: float,
        support: float,
        correction: bool = True,
        no_slip: bool = True,
        v_wall: torch.Tensor | None = None,
        wall_pairs: WallPairs | None = None,
        p_dirichlet: torch.Tensor | None = None,
        p_prev: torch.Tensor | None = None,
        pairing: str = "adjoint",
        dry_walls: bool = True,
        grad_p_air: torch.Tensor | None = None,
        gauge: bool = False,
        cond_max: float | None = None,
        domain=None,
        operators: str = "standard",
        walls: str = "adami",
        a_wall: torch.Tensor | None = None,
    ):
        N, d = pairs.n, pairs.dim
        dev, dtype = V.device, V.dtype
        self.N, self.d = N, d
        self.domain = domain  # distributed: global sums of the gauge projection
        self.owned_f = None
        # consistent operator sets (torchsph.consistent) on the whole pair list: viscous
        # Laplacian (corrected: Fatehi-Manzari; second_order: FI Hessian trace; implicit part
        # Morris, consistent remainder deferred to u^n) and, for second_order, the FI gradient
        # in G and D; the stabilisation Laplacian stays Morris
        self.ops = None
        if operators != "standard":
            self.ops = Operators(operators, V, pairs, cond_max=cond_max)
        self.rho, self.nu, self.dt, self.beta, self.h = rho, nu, dt, beta, h
        self.g = gravity.to(device=dev, dtype=dtype)
        self.fluid = kind == FLUID
        self.wall = kind == WALL
        self.fidx = torch.nonzero(self.fluid).flatten()
        nf = self.nf = int(self.fidx.numel())
        self.pos = torch.full((N,), -1, device=dev, dtype=torch.int64)
        self.pos[self.fidx] = torch.arange(nf, device=dev)
        self.dirichlet = dirichlet & self.fluid
        self.dir_f = self.dirichlet[self.fidx]  # (n_f,) Dirichlet rows
        if domain is not None:  # (n_f,) bool: owned fluid rows
            self.owned_f = domain.owned_mask()[self.fidx]
        self.unk_f = (~self.dir_f).to(dtype)
        pd = torch.zeros(N, device=dev, dtype=dtype) if p_dirichlet is None else p_dirichlet
        self.p_dir = torch.where(self.dirichlet, pd, torch.zeros_like(pd))  # (N,) [Pa]
        self.V = V
        # gauge (no free surface): the continuity rows are projected onto zero V-weighted mean,
        # so the pinned row's own equation is implied by the others (no point source there)
        self.gauge = bool(gauge)
        if self.gauge:  # V of the fluid rows counted in the mean (the owned ones), their sum
            Vf = V[self.fidx]
            self._Vf = Vf if domain is None else Vf * self.owned_f.to(dtype)
            self._Vf_sum = owned_sum(domain, Vf, self.fidx)
        if pairing not in ("adjoint", "consistent"):
            raise ValueError(f"pairing = {pairing!r}: allowed 'adjoint', 'consistent'")
        self.pairing = pairing
        self.walls = resolve_walls(walls, pairing, operators)
        self.no_slip = no_slip
        self.v_wall = v_wall
        self.pairs_all = pairs
        # ---- correction matrices (fluid rows; walls identity)
        self.L = None
        if correction:
            L, _ = correction_matrix(V, pairs, cond_max=cond_max)
            eye = torch.eye(d, device=dev, dtype=dtype).expand(N, d, d)
            self.L = torch.where(self.fluid[:, None, None], L, eye)
        # ---- fluid-row pairs inside the support
        sel = torch.nonzero(self.fluid[pairs.i] & (pairs.r_ij < support)).flatten()
        i, j = pairs.i[sel], pairs.j[sel]
        self.i, self.j, self.row = i, j, self.pos[i]
        gW = pairs.gradW_ij[sel]
        if self.L is not None:
            self.gi = torch.einsum("pab,pb->pa", self.L[i], gW)
            self.gj = torch.einsum("pab,pb->pa", self.L[j], gW)
        else:
            self.gi = self.gj = gW
        self.Vj = V[j]
        a_all = morris_weights(V, pairs)
        self.a = a_all[sel]
        # viscous pair weight: free slip drops the fluid-wall pairs
        self.a_v = self.a if no_slip else self.a * self.fluid[j].to(dtype)
        self.a_all = a_all
        # mirrored walls: seen from fluid row i, p_w - p_i = rho f_w . (x_w - x_i), f_w = g - a_w
        # (a known per-pair difference: the walls carry the Neumann condition pair-wise and
        # take no part in the linear operator)
        self.wj = self.wall[j]
        self.dp_wall = None
        if walls == "mirror":
            f_w = self.g.expand(N, d) if a_wall is None else self.g - a_wall
            dpw = rho * dot(f_w[j], -pairs.x_ij[sel])
            self.dp_wall = torch.where(self.wj, dpw, torch.zeros_like(dpw))
        # ---- wall closures (wall rows of the full arrays)
        self.wp = wall_pairs
        if wall_pairs is not None and wall_pairs.i.numel():
            w = pairs.w_ij[wall_pairs.index]
            S = scatter_sum(w, wall_pairs.i, N)
            has = S > 0
            self._wS = torch.where(has, 1.0 / torch.where(has, S, torch.ones_like(S)), 0 * S)
            self._ww = w
            rx = scatter_sum((rho * w)[:, None] * pairs.x_ij[wall_pairs.index], wall_pairs.i, N)
            self.p_hydro = torch.where(self.wall, (rx @ self.g) * self._wS, 0 * S)
            self._wSv = self._wS  # velocity ghost weights (all walls)
            self.n_dry = 0
            if p_prev is not None and dry_walls and walls == "adami":
                # dry walls: the extrapolation of the previous pressure is negative (a wall
                # particle above the free surface): p_w = 0 there for this step (active set)
                pf = torch.where(self.fluid, p_prev, torch.zeros_like(p_prev))
                w_ = self._ww
                pw0 = scatter_sum(pf[wall_pairs.j] * w_, wall_pairs.i, N) * self._wS
                dry = self.wall & (pw0 + self.p_hydro < 0)
                self.n_dry = int(dry.sum())
                self._wS = torch.where(dry, torch.zeros_like(self._wS), self._wS)
                self.p_hydro = torch.where(dry, torch.zeros_like(self.p_hydro), self.p_hydro)
            self.has_walls = True
        else:
            self.has_walls = False
        # ---- scaled coefficients
        self.cv = (1.0 - beta) * dt * nu  # implicit viscous weight [m^2]
        self.p_scale = rho * h / dt  # p = p_scale q
        # sum_j |a_ij| per fluid row of L_p (mirrored walls: the wall pairs are not in it)
        a_p = self.a if self.dp_wall is None else torch.where(self.wj, 0 * self.a, self.a)
        self.diag_L = scatter_sum(-a_p, self.row, nf)
        # air ghosts: the missing part of a truncated support carries p_i + grad p* . x_gi,
        # so sum_missing a_ig (p_i - p_g) = -2 grad p* . sum_j V_j gradW_ij (a constant)
        self.air = None
        if grad_p_air is not None:
            gC = pairs.sum_i(V[pairs.j][:, None] * pairs.gradW_ij)
            self.air = -2.0 * dot(grad_p_air, gC)[self.fidx]
        self.diag_Lv = scatter_sum(-self.a_v, self.row, nf)

    # ------------------------------------------------------------------ closures
    def _extrap(self, f: torch.Tensor) -> torch.Tensor:
        """Shepard extrapolation onto wall rows: sum_f f_f W_wf / sum_f W_wf, (N, ...)
        (pressure: dry walls get 0; velocity (N, d): all walls)."""
        wp = self.wp
        w = self._ww if f.dim() == 1 else self._ww[:, None]
        s = scatter_sum(f[wp.j] * w, wp.i, self.N)
        return s * (self._wS if f.dim() == 1 else self._wSv[:, None])

    def _full(self, U: torch.Tensor, P: torch.Tensor, const: bool):
        """Full (N,) arrays: viscous velocity, divergence velocity, pressure."""
        N, d = self.N, self.d
        Uf = U.new_zeros((N, d)).index_copy_(0, self.fidx, U)
        Pf = P.new_zeros(N).index_copy_(0, self.fidx, P * self.unk_f)
        if const:
            Pf = Pf + self.p_dir
        Uv, Ud = Uf, Uf
        if self.has_walls:
            wall = self.wall[:, None]
            vw = self.v_wall if (const and self.v_wall is not None) else None
            if self.walls == "adami" or const:  # mirror: wall values for output only
                Pw = self._extrap(Pf)
                if const:
                    Pw = Pw + self.p_hydro
                Pf = torch.where(self.wall, Pw, Pf)
            if self.no_slip:
                ghost = -self._extrap(Uf)
                if vw is not None:
                    ghost = ghost + 2.0 * vw
                Uv = torch.where(wall, ghost, Uf)
            else:
                Uv = torch.where(wall, torch.zeros_like(Uf), Uf)
            Ud = torch.where(wall, vw if vw is not None else torch.zeros_like(Uf), Uf)
        return Uv, Ud, Pf

    def terms(self, U: torch.Tensor, P: torch.Tensor, const: bool):
        """Per fluid row: L_v u (n_f, d), G p (n_f, d), D u (n_f,), L_p p (n_f,) (physical)."""
        Uv, Ud, Pf = self._full(U, P, const)
        i, j = self.i, self.j
        d = self.d
        dp = self._dp(Pf, const)
        lap_p = -self.a * dp
        if self.ops is not None:
            return self._terms_consistent(Uv, Ud, Pf, dp, lap_p, const)
        lap_u = self.a_v[:, None] * (Uv[i] - Uv[j])
        grad = self._grad_pairs(Pf, dp)
        div = self.Vj * dot(Ud[j] - Ud[i], self.gi)
        per = torch.cat([lap_u, grad, div[:, None], lap_p[:, None]], dim=1)
        out = scatter_sum(per, self.row, self.nf)
        lp = out[:, 2 * d + 1]
        if const and self.air is not None:
            lp = lp + self.air
        return out[:, :d], out[:, d : 2 * d], out[:, 2 * d], lp

    def _terms_consistent(self, Uv, Ud, Pf, dp, lap_p, const):
        """:meth:`terms` with the consistent operator set (whole-list operators, fluid rows)."""
        ops, d = self.ops, self.d
        # implicit viscous part: the SPD Morris Laplacian (a consistent Laplacian is not an
        # M-matrix: measured, implicit Fatehi-Manzari blows the Taylor-Green vortex up at the
        # CFL step); the consistent remainder enters explicitly (viscous_correction)
        lap_u = scatter_sum(self.a_v[:, None] * (Uv[self.i] - Uv[self.j]), self.row, self.nf)
        if ops.name == "second_order":
            grad = ops.gradient(Pf)[self.fidx]
            div = sum(ops.gradient(Ud[:, k])[:, k] for k in range(d))[self.fidx]
        else:
            grad = scatter_sum(self._grad_pairs(Pf, dp), self.row, self.nf)
            div = scatter_sum(self.Vj * dot(Ud[self.j] - Ud[self.i], self.gi), self.row, self.nf)
        lp = scatter_sum(lap_p, self.row, self.nf)
        if const and self.air is not None:
            lp = lp + self.air
        return lap_u, grad, div, lp

    def viscous_correction(self, Un: torch.Tensor) -> torch.Tensor:
        """(L_c - L_M) u^n (n_f, d): the consistent viscous Laplacian minus the Morris one,
        at the state velocity with its wall ghosts (deferred correction, explicit)."""
        Uv, _, _ = self._full(Un, Un.new_zeros(self.nf), const=True)
        lap_c = torch.stack([self.ops.laplacian(Uv[:, k]) for k in range(self.d)], dim=1)
        lap_m = scatter_sum(self.a_v[:, None] * (Uv[self.i] - Uv[self.j]), self.row, self.nf)
        return lap_c[self.fidx] - lap_m

    def _rows(self, U, q, const):
        P = self.p_scale * q
        lap_u, grad, div, lap_p = self.terms(U, P, const)
        b = self.beta
        r1 = U - self.cv * lap_u + (self.dt / self.rho) * grad
        r2 = (self.h / self.rho) * ((1.0 - b) * self.rho * div - b * self.dt * lap_p)
        r2 = torch.where(self.dir_f, q, self._project(r2))
        return torch.cat([r1, r2[:, None]], dim=1)

    def _project(self, r2: torch.Tensor) -> torch.Tensor:
        """r2 - <r2>_V over the fluid rows when gauged (else r2): the discrete continuity
        rows sum to zero only on a lattice, and a pinned row would otherwise absorb the
        whole imbalance as a point source (the Taylor-Green vortex then blows up next to
        the gauge particle; the ISPH scheme makes its source compatible the same way)."""
        if not self.gauge:
            return r2
        s = (self._Vf * r2).sum()
        if self.domain is not None:  # the owned rows of all ranks (ghosts carry V = 0 here)
            s = self.domain.allreduce(s.reshape(1))[0]
        return r2 - s / self._Vf_sum

    def apply(self, X: torch.Tensor) -> torch.Tensor:
        """The linear block operator on X (n_f, d + 1)."""
        return self._rows(X[:, : self.d], X[:, self.d], const=False)

    __call__ = apply

    def gradient_q(self, q: torch.Tensor) -> torch.Tensor:
        """A12 q = h G~ q (n_f, d) with the linear wall closure (preconditioner)."""
        P = self.p_scale * q
        Pf = P.new_zeros(self.N).index_copy_(0, self.fidx, P * self.unk_f)
        if self.has_walls and self.walls == "adami":
            Pf = torch.where(self.wall, self._extrap(Pf), Pf)
        grad = self._grad_pairs(Pf, self._dp(Pf, const=False))
        return (self.dt / self.rho) * scatter_sum(grad, self.row, self.nf)

    def _dp(self, Pf: torch.Tensor, const: bool) -> torch.Tensor:
        """Per-pair p_j - p_i (P,); mirrored walls: the known rho f_w . (x_w - x_i) (its
        constant part only when ``const``, 0 in the linear operator)."""
        dp = Pf[self.j] - Pf[self.i]
        if self.dp_wall is None:
            return dp
        if const:
            return torch.where(self.wj, self.dp_wall, dp)
        return dp.masked_fill(self.wj, 0.0)

    def _grad_pairs(self, Pf: torch.Tensor, dp: torch.Tensor) -> torch.Tensor:
        """Per-pair gradient terms: adjoint V_j (p_i L_i + p_j L_j) gradW_ij, or consistent
        V_j (p_j - p_i) L_i gradW_ij with dp = p_j - p_i (P, d)."""
        i, j = self.i, self.j
        if self.pairing == "consistent":
            return (self.Vj * dp)[:, None] * self.gi
        return self.Vj[:, None] * (Pf[i][:, None] * self.gi + Pf[j][:, None] * self.gj)

    def rhs(
        self,
        u_n: torch.Tensor,
        compression: torch.Tensor | None = None,
        div_pi: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """b - A(0) for the state velocity u_n (N, d): wall and hydrostatic constants.

        ``compression`` (n_f,): alpha max(S_i / S_ref - 1, 0), the relaxed density-invariance
        source (Asai et al. 2012) added to row 2 as + rho compression / dt. ``div_pi``
        (n_f,): D pi^n of the previous pressure gradient (orthogonal subscales, Codina 2002):
        the stabilisation becomes -beta dt (L_p p - D pi^n), added as - beta dt D pi^n.
        """
        Un = u_n[self.fidx]
        zq = Un.new_zeros(self.nf)
        lap_un, _, div_n, _ = self.terms(Un, zq, const=True)
        b = self.beta
        b1 = Un + b * self.dt * self.nu * lap_un + self.dt * self.g
        if self.ops is not None:  # nu [(1-b) L u^{n+1} + b L u^n], L = L_M + (L_c - L_M)
            b1 = b1 + self.dt * self.nu * self.viscous_correction(Un)
        src = -b * self.rho * div_n
        if compression is not None:
            src = src + self.rho * compression / self.dt
        if div_pi is not None:
            src = src - b * self.dt * div_pi
        b2 = (self.h / self.rho) * src
        b2 = torch.where(self.dir_f, self.p_dir[self.fidx] / self.p_scale, self._project(b2))
        c0 = self._rows(Un.new_zeros(Un.shape), zq, const=True)
        return torch.cat([b1, b2[:, None]], dim=1) - c0

    def pack(self, v: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Initial guess X from full (N, d) velocity and (N,) pressure fields."""
        q = torch.where(self.dir_f, self.p_dir[self.fidx], p[self.fidx]) / self.p_scale
        return torch.cat([v[self.fidx], q[:, None]], dim=1)

    def pressure(self, q: torch.Tensor) -> torch.Tensor:
        """Full (N,) pressure: fluid p = p_scale q (Dirichlet values on Dirichlet rows),
        walls extrapolated."""
        _, _, Pf = self._full(q.new_zeros((self.nf, self.d)), self.p_scale * q, const=True)
        return Pf

    def to_dense(self) -> torch.Tensor:
        """Dense matrix of :meth:`apply` by columns (TEST ORACLE ONLY, tiny problems)."""
        n = self.nf * (self.d + 1)
        eye = torch.eye(n, dtype=self.V.dtype, device=self.V.device)
        cols = [self.apply(eye[k].view(self.nf, self.d + 1)).reshape(-1) for k in range(n)]
        return torch.stack(cols, dim=1)


class BlockPreconditioner:
    """Upper block-triangular preconditioner for :class:`BlockSystem` (right-preconditioning).

    z_q = M_p(V r_q) / h^2 + (1-beta) nu dt / h^2 M_s(V r_q)   (Cahouet-Chabard type)

    with M_p ~ (V (-L_p))^-1 and M_s ~ (V + beta c V (-L_p))^-1, c = (1-beta) nu dt: the inverse
    of the symbol S = h^2 k^2 [beta + (1-beta)/(1 + c k^2)] of the (positive) Schur complement,
    which is also right for the modes D G annihilates (S = beta h^2 k^2 there). The plain
    Cahouet-Chabard mass term (M_s = I) is off by up to beta c k^2 ~ 20 on those modes.
    z_u = M_u(r_u - A12 z_q),  M_u ~ A11^-1 (Jacobi, or a V-cycle on V + c V (-L_v)).

    Args:
        system: the step's block system. pairs, grid, x: for the multigrid hierarchies.
        schur: 'multigrid' | 'jacobi' | 'none'. velocity: 'multigrid' | 'jacobi'.
        cahouet_chabard: add the (1-beta) nu dt / h^2 mass term to the Schur inverse.
        mg_options: BackgroundCellMultigrid keyword arguments.
    """

    def __init__(
        self,
        system: BlockSystem,
        pairs: Pairs,
        grid,
        x: torch.Tensor,
        *,
        schur: str = "multigrid",
        velocity: str = "jacobi",
        cahouet_chabard: bool = True,
        mg_options: dict | None = None,
    ):
        t0 = time.perf_counter()
        s = system
        self.s = s
        self.d = s.d
        mg = dict(mg_options or {})
        h2 = s.h**2
        b = s.beta
        self.cc = (1.0 - b) * s.nu * s.dt / h2 if cahouet_chabard else 0.0
        self.schur = schur
        self.velocity = velocity
        V = s.V
        fluid = s.fluid
        # ---- pressure: V-weighted -L_p, free surface Dirichlet, walls Neumann (inactive)
        if schur == "multigrid":
            lap = ParticleLaplacian.from_pairs(
                pairs, V, dirichlet=s.dirichlet, active=fluid, isolated="pin"
            )
            self.p_index = s.pos[lap.index]  # unknown -> fluid row
            self.p_vol = V[lap.index]
            self.Mp = BackgroundCellMultigrid(lap, grid, x, **mg)
            if self.cc > 0:  # shifted-Laplacian mass term: (I + beta c (-L))^-1
                shifted = _Shifted(lap, self.p_vol, b * s.cv)
                self.Ms = BackgroundCellMultigrid(shifted, grid, x, **mg)
        elif schur == "jacobi":
            dl = s.diag_L
            c = s.cv
            diag = h2 * dl * (b + (1.0 - b) / (1.0 + c * dl))
            self.p_dinv = torch.where(diag > 0, 1.0 / diag.clamp(min=1e-300), 0 * diag)
            self.s_dinv = 1.0 / (1.0 + b * c * dl)
        # ---- velocity block
        if velocity == "multigrid" and s.cv > 0:
            vel_dir = s.wall if s.no_slip else None
            act = fluid | s.wall if s.no_slip else fluid
            a = s.a_all
            if s.no_slip and s.has_walls:
                # the ghost u_w ~ -u_i doubles the fluid-wall coupling: a_iw (u_i - u_w) ~ 2 a_iw u_i
                a = torch.where(s.wall[pairs.j], 2.0 * a, a)
            lapv = ParticleLaplacian(
                pairs.i, pairs.j, a, V, dirichlet=vel_dir, active=act, isolated="ignore"
            )
            self.u_vol = V[lapv.index]
            self.u_index = s.pos[lapv.index]
            self.Mu = BackgroundCellMultigrid(_Shifted(lapv, self.u_vol, s.cv), grid, x, **mg)
        else:
            self.velocity = "jacobi"
            self.u_dinv = 1.0 / (1.0 + s.cv * s.diag_Lv)
        self.setup_seconds = time.perf_counter() - t0

    def _schur_inv(self, rq: torch.Tensor) -> torch.Tensor:
        s = self.s
        if self.schur == "multigrid":
            z = torch.zeros_like(rq)
            vr = self.p_vol * rq[self.p_index]
            zz = self.Mp(vr) / s.h**2
            if self.cc > 0:
                zz = zz + self.cc * self.Ms(vr)
            z = z.index_copy(0, self.p_index, zz)
        elif self.schur == "jacobi":
            z = self.p_dinv * rq + self.cc * self.s_dinv * rq
        else:
            z = rq + self.cc * rq
        return torch.where(s.dir_f, rq, z)

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        d = self.d
        ru, rq = r[:, :d], r[:, d]
        zq = self._schur_inv(rq)
        ru = ru - self.s.gradient_q(zq)
        if self.velocity == "multigrid":
            zu = torch.zeros_like(ru)
            zu = zu.index_copy(0, self.u_index, self.Mu(self.u_vol[:, None] * ru[self.u_index]))
        else:
            zu = self.u_dinv[:, None] * ru
        return torch.cat([zu, zq[:, None]], dim=1)


# ---------------------------------------------------------------------- the scheme
class VMS(Scheme):
    """Monolithic velocity-pressure implicit SPH with VMS stabilisation (see module doc).

    Distributed runs (``domain`` set by the run loop): the block vector lives on the owned
    and ghost fluid rows, ghost rows are refreshed from their owners before every product,
    reductions count owned rows, the block preconditioner is applied as restricted additive
    Schwarz over ranks (``solver.distributed_overlap`` pair layers); global
    quantities (gauge particle and mean, |u|max, S_ref) are reduced over ranks.

    Args:
        neighbours: the :class:`Neighbourhood`. rho0 [kg/m^3], nu [m^2/s], gravity (d,).
        free_surface: whether the scene has one (Dirichlet p = 0 on detected particles).
        tau_dyn, c1, c2: stabilisation constants (report: 1, 4, 2). h_e: element length [m]
            or None = the background-cell rule.
        dt: fixed step [s] or None (adaptive: cfl h / |v|max and the body-force limit, no
            viscous limit). cfl: advective CFL number. force_factor: body-force limit
            dt <= force_factor sqrt(h/|g|). dt_max: largest adaptive step [s]. u_floor:
            velocity floor [m/s] of the CFL rule (from scheme.u_floor x the scene's velocity
            scale; keeps the first step of a flow starting from rest short).
        correction: Bonet-Lok corrected operator pair. no_slip: no-slip or free-slip walls.
        fs_method, fs_threshold: free-surface detection (torchsph.free_surface.detect).
        fs_offset: the free surface lies fs_offset dx beyond the marked particles: their
            Dirichlet value is p_s = rho max(0, -g . n_s) fs_offset dx_s (n_s = -grad S / |grad S|,
            S the kernel sum; 0 = the classic p = 0 on the particles, an O(dx) pressure shift).
        velocity_block: 'auto' | 'multigrid' | 'jacobi' (auto: multigrid when the implicit
            viscous weight (1-beta) nu dt sum|a| exceeds 1). cahouet_chabard: Schur mass term.
        correction_cond_max: Bonet-Lok rows above this condition number use the plain kernel
            gradient (``operators.correction_matrix``); None/0: determinant test only.
        time_integration: 'euler' (system at x^n, the report) | 'midpoint' (at x^n + dt/2 u^n).
        walls: 'mirror' (pair-wise p_w - p_i = rho (g - a_w) . (x_w - x_i)) | 'adami' (Shepard
            extrapolation) | None (mirror, or adami with pairing adjoint / operators
            second_order). surface_extrapolation: grad p* of the surface value and air
            ghosts, 'gravity' (rho g) | 'lagged' (previous G p). anchor_radius: pairs inside
            this fraction of the support count as connections when pinning droplets and
            nearly detached clusters (p = 0 at one particle).
        solver: the validated solver group (method cg is run as gmres; preconditioner
            multigrid | jacobi | none chooses the Schur block; rtol, atol, maxiter, restart,
            divergence_factor, raise_on_fail and the multigrid options are used).
    """

    name = "vms"

    def __init__(
        self,
        *,
        neighbours: Neighbourhood,
        rho0: float,
        nu: float,
        gravity,
        free_surface: bool,
        tau_dyn: float = 1.0,
        c1: float = 4.0,
        c2: float = 2.0,
        h_e: float | None = None,
        dt: float | None = None,
        cfl: float = 0.25,
        force_factor: float = 0.1,
        dt_max: float | None = None,
        u_floor: float = 0.0,
        correction: bool = True,
        no_slip: bool = True,
        fs_method: str = "divergence",
        fs_threshold: float | None = None,
        fs_offset: float = 0.5,
        pairing: str = "consistent",
        dry_walls: bool = False,
        alpha: float = 0.0,
        air_ghosts: bool = True,
        oss: bool = False,
        wall_guard: float = 0.8,
        shifting_walls: str = "free",
        shifting: float = 0.0,
        correction_cond_max: float | None = 10.0,
        time_integration: str = "euler",
        operators: str = "standard",
        u_ref: float = 1.0,
        velocity_block: str = "auto",
        cahouet_chabard: bool = True,
        walls: str | None = None,
        surface_extrapolation: str = "gravity",
        anchor_radius: float = 0.9,
        solver: dict | None = None,
    ):
        super().__init__()
        self.neighbours = neighbours
        self.rho0, self.nu = float(rho0), float(nu)
        self.register_buffer("gravity", torch.as_tensor(gravity, dtype=torch.float64))
        self.free_surface = bool(free_surface)
        self.tau_dyn, self.c1, self.c2 = float(tau_dyn), float(c1), float(c2)
        self.h_e_fixed = h_e
        self.dt_fixed, self.cfl, self.dt_max = dt, float(cfl), dt_max
        self.force_factor = float(force_factor)
        self.u_floor = float(u_floor)
        self.correction, self.no_slip = bool(correction), bool(no_slip)
        self.fs_method, self.fs_threshold = fs_method, fs_threshold
        self.fs_offset = float(fs_offset)
        self.pairing, self.dry_walls = pairing, bool(dry_walls)
        self.alpha = float(alpha)
        self.air_ghosts = bool(air_ghosts)
        self.oss = bool(oss)
        self.wall_guard = float(wall_guard)
        if shifting_walls not in ("tangential", "free"):
            raise ValueError(
                f"scheme.shifting_walls = {shifting_walls!r}: allowed 'tangential', 'free'"
            )
        self.shifting_walls = shifting_walls
        self.cond_max = float(correction_cond_max) if correction_cond_max else None
        if time_integration not in ("euler", "midpoint"):
            raise ValueError(
                f"scheme.time_integration = {time_integration!r}: allowed 'euler', 'midpoint'"
            )
        self.time_integration = time_integration
        if operators not in OPERATOR_SETS:
            raise ValueError(f"scheme.operators = {operators!r}: allowed {list(OPERATOR_SETS)}")
        if operators != "standard" and not no_slip:
            raise ValueError(
                f"scheme.operators = {operators}: needs scheme.no_slip = true (the consistent "
                "viscous Laplacian reads the walls' ghost velocities)"
            )
        self.operators = operators
        self.walls = resolve_walls(walls, pairing, operators)
        if surface_extrapolation not in ("gravity", "lagged"):
            raise ValueError(
                f"scheme.surface_extrapolation = {surface_extrapolation!r}: allowed 'gravity', "
                "'lagged'"
            )
        self.surface_extrapolation = surface_extrapolation
        if not 0.5 <= anchor_radius <= 1.0:
            raise ValueError(
                f"scheme.anchor_radius = {anchor_radius}: allowed [0.5, 1] (fraction of the "
                "support; below ~0.4 even lattice neighbours would not count as connections)"
            )
        self.anchor_radius = float(anchor_radius)
        self.shifting, self.u_ref = float(shifting), float(u_ref)
        self._a_shift = 0.0
        self._S_ref = None
        if velocity_block not in ("auto", "multigrid", "jacobi"):
            raise ValueError(f"scheme.velocity_block = {velocity_block!r}")
        self.velocity_block = velocity_block
        self.cahouet_chabard = bool(cahouet_chabard)
        from ..linalg.poisson import DEFAULTS, MULTIGRID_KEYS, validate_config

        sol = validate_config(dict(solver or {k: v for k, v in DEFAULTS.items() if k != "name"}))
        self.solver_cfg = sol
        self.method = "bicgstab" if sol["method"] == "bicgstab" else "gmres"
        self.mg_options = {k: sol[k] for k in MULTIGRID_KEYS}
        self.last_stats: dict = {}

    @property
    def h(self) -> float:
        return self.neighbours.kernel.h

    domain = None
    # distributed runs: the step refreshes ghost values of its intermediate fields and of every
    # Krylov vector, so the halo needs only the dependent passes between two refreshes
    contract = Contract(name="vms", halo_depth=3, distributed="collective", implicit=True)

    def bind_domain(self, domain) -> None:
        """Exchange halos and reduce over ``domain`` inside the step's solves."""
        self.domain = domain

    @property
    def last_solve(self) -> SolveRecord:
        return SolveRecord(dict(self.last_stats))

    def _allreduce(self, t: torch.Tensor, op: str = "sum") -> torch.Tensor:
        return t if self.domain is None else self.domain.allreduce(t, op)

    def _count(self, mask: torch.Tensor) -> float:
        """Particles in ``mask`` (N,) over the owned rows of all ranks."""
        return float(owned_sum(self.domain, mask.to(torch.float64)))

    def _fluid_mean(self, f: torch.Tensor, fluid: torch.Tensor) -> torch.Tensor:
        """Mean of f over the (owned) fluid particles of all ranks."""
        w = fluid.to(f.dtype)
        s = owned_sum(self.domain, torch.stack([w * f, w], dim=1))
        return s[0] / s[1].clamp(min=1)

    def element_length(self) -> float:
        if self.h_e_fixed is not None:
            return float(self.h_e_fixed)
        nl = self.neighbours.nl
        if nl is not None:
            return element_length(nl.grid.cell_size.tolist(), nl.grid.dim)
        s = self.neighbours.search
        return element_length(s.cell_size, s.dim)

    def beta(self, dt: float) -> float:
        return stabilisation_beta(
            dt=dt,
            nu=self.nu,
            h_e=self.element_length(),
            tau_dyn=self.tau_dyn,
            c1=self.c1,
            c2=self.c2,
            a=self._a_shift,
        )

    # ------------------------------------------------------------------ time step
    def stable_dt(self, state: ParticleState) -> float:
        """dt = min(cfl h / max(|v|max, u_floor), force_factor sqrt(h / |g|), dt_max): no
        viscous limit [s].

        The body-force limit: at beta ~ 1 the pressure answers the divergence of u^n only, and
        a resting tank (dx = 0.02 m) was unstable at 0.25 sqrt(h/g), stable at 0.1.
        """
        if self.dt_fixed is not None:
            return float(self.dt_fixed)
        h = self.h
        vmax = float(state.v.abs().amax()) * math.sqrt(state.dim) if state.n else 0.0
        vmax = max(vmax, self.u_floor)
        dt = math.inf if vmax == 0 else self.cfl * h / vmax
        g = float(torch.linalg.vector_norm(self.gravity))
        if g > 0:
            dt = min(dt, self.force_factor * math.sqrt(h / g))
        if self.dt_max is not None:
            dt = min(dt, float(self.dt_max))
        if not math.isfinite(dt):
            dt = 0.1 * h * h / max(self.nu, 1e-300) if self.nu > 0 else 1e-3
        return dt

    # ------------------------------------------------------------------ pieces
    def _wall_pairs(self, state, pairs):
        return self.neighbours.wall_pairs(state.kind, pairs)

    def dirichlet_mask(self, state: ParticleState, pairs: Pairs) -> torch.Tensor:
        """Free-surface particles (p = 0), or the gauge particle without a free surface."""
        V = state.m / state.rho
        fluid = state.kind == FLUID
        if self.free_surface:
            w0 = float(self.neighbours.kernel.w0())
            return detect(
                V, state.kind, pairs, method=self.fs_method, threshold=self.fs_threshold, w0=w0
            )
        ids = torch.where(fluid, state.id, torch.full_like(state.id, 2**62))
        if self.domain is not None:  # the smallest fluid id of all ranks, wherever it is local
            gmin = self.domain.allreduce(ids.amin().reshape(1), "min")
            return ids == gmin
        out = torch.zeros_like(fluid)
        out[torch.argmin(ids)] = True
        return out

    def compression(self, state: ParticleState, pairs: Pairs) -> torch.Tensor | None:
        """alpha max(S_i / S_ref - 1, 0) (N,): the compression of the particle arrangement,
        S_i = V_i W(0) + sum_j V_j W_ij (walls included), S_ref the median over the fluid of
        the first call (the lattice value). None when alpha = 0."""
        if self.alpha <= 0:
            return None
        V = state.m / state.rho
        S = V * float(self.neighbours.kernel.w0()) + pairs.sum_i(V[pairs.j] * pairs.w_ij)
        if self._S_ref is None:
            self._S_ref = self._median(S[self._owned_fluid(state)])
        return self.alpha * (S / self._S_ref - 1.0).clamp(min=0.0)

    def _owned_fluid(self, state) -> torch.Tensor:
        fluid = state.kind == FLUID
        return fluid if self.domain is None else fluid & self.domain.owned_mask()

    def _median(self, f: torch.Tensor) -> float:
        """Median of the values of all ranks (one gather, first step only)."""
        if self.domain is None:
            return float(f.median())
        import torch.distributed as dist

        parts = [None] * self.domain.world
        dist.all_gather_object(parts, f.cpu(), group=self.domain.group)
        return float(torch.cat(parts).median())

    def grad_p_star(self, state: ParticleState) -> torch.Tensor:
        """Pressure-gradient estimate grad p* (N, d) at x^n for the free-surface value and
        the air ghosts: ``lagged``, the previous step's G p (``state.extra['grad_p']``), rho g
        on the first step; ``gravity``, rho g (the hydrostatic datum: the lagged gradient of a
        wall impact is not fed back into the next step's surface values)."""
        gp = state.extra.get("grad_p") if self.surface_extrapolation == "lagged" else None
        if gp is None:
            return (self.rho0 * self.gravity.to(state.dtype)).expand_as(state.v)
        return gp

    def surface_pressure(self, state: ParticleState, gp: torch.Tensor, n: torch.Tensor):
        """Dirichlet value on free-surface particles (N,): p_s = fs_offset dx |grad p*|,
        ramped to 0 where grad p* is not inward (cos < 0.5 to the inward normal): the
        pressure half a spacing below the surface (n the outward normal from the kernel-sum
        gradient, dx = V^(1/d)); the ISPH scheme's rule."""
        V = state.m / state.rho
        if self.fs_offset == 0 or not self.free_surface:
            return torch.zeros_like(V)
        gmag = torch.linalg.vector_norm(gp, dim=-1)
        cos = -dot(n, gp) / gmag.clamp(min=1e-300)
        dxs = V ** (1.0 / state.dim)
        return (self.fs_offset * dxs * gmag * (2.0 * cos).clamp(0.0, 1.0)).clamp(min=0.0)

    def system(self, state: ParticleState, pairs: Pairs, dt: float) -> BlockSystem:
        """The step's :class:`BlockSystem` at the state (positions x^n)."""
        V = state.m / state.rho
        gp = self.grad_p_star(state) if self.free_surface else None
        normal = outward_normal(V, pairs) if self.free_surface else None
        dirichlet = self.dirichlet_mask(state, pairs)
        p_dir = self.surface_pressure(state, gp, normal) if gp is not None else None
        pin = None
        if self.free_surface:  # droplets and nearly detached clusters: p = 0 at one particle
            fluid = state.kind == FLUID
            if self.domain is not None:  # the owners' surface marks on the ghosts
                h = self.domain.halo_update(torch.stack([dirichlet.to(V.dtype), p_dir], dim=1))
                dirichlet, p_dir = h[:, 0] > 0.5, h[:, 1]
            # the pairs inside anchor_radius x support count as connections (the list holds
            # pairs out to support + skin: at 1 those beyond the support are left out too)
            anchor = pairs.r_ij < self.anchor_radius * self.neighbours.kernel.support
            pin = unanchored_roots(
                pairs.i,
                pairs.j,
                fluid & ~dirichlet,
                fluid & dirichlet,
                state.id,
                anchor=anchor,
                domain=self.domain,
            )
            dirichlet = dirichlet | pin
            p_dir = torch.where(pin, torch.zeros_like(p_dir), p_dir)
        sysm = BlockSystem(
            pairs,
            V,
            state.kind,
            dirichlet,
            p_dirichlet=p_dir,
            grad_p_air=gp if (gp is not None and self.air_ghosts) else None,
            p_prev=state.p if self.free_surface else None,
            pairing=self.pairing,
            dry_walls=self.dry_walls,
            rho=self.rho0,
            nu=self.nu,
            dt=dt,
            beta=self.beta(dt),
            gravity=self.gravity,
            h=self.h,
            support=self.neighbours.kernel.support,
            correction=self.correction,
            no_slip=self.no_slip,
            v_wall=state.extra.get("v_wall"),
            wall_pairs=self._wall_pairs(state, pairs),
            gauge=not self.free_surface,
            cond_max=self.cond_max,
            domain=self.domain,
            operators=self.operators,
            walls=self.walls,
            a_wall=state.extra.get("a_wall"),
        )
        sysm.normal = normal  # outward free-surface normals (N, d) or None (shifting)
        sysm.pinned = pin  # (N,) bool: droplets / detached clusters made Dirichlet, or None
        return sysm

    def preconditioner(self, sysm: BlockSystem, pairs: Pairs, state: ParticleState):
        pc = self.solver_cfg["preconditioner"]
        vel = self.velocity_block
        if vel == "auto":
            big = sysm.cv * sysm.diag_Lv.max() if sysm.nf else sysm.V.new_zeros(())
            big = float(self._allreduce(big.reshape(1), "max")[0])
            vel = "multigrid" if (pc == "multigrid" and big > 1.0) else "jacobi"
        return BlockPreconditioner(
            sysm,
            pairs,
            self.neighbours.nl.grid,
            state.x,
            schur=pc,
            velocity=vel,
            cahouet_chabard=self.cahouet_chabard,
            mg_options=self.mg_options,
        )

    def solve(self, state: ParticleState, pairs: Pairs, dt: float):
        """Assemble (matrix-free) and solve the step's block system; returns (system, X)."""
        t0 = time.perf_counter()
        sysm = self.system(state, pairs, dt)
        M = self.preconditioner(sysm, pairs, state)
        comp = self.compression(state, pairs)
        div_pi = None
        if self.oss:
            pi = state.extra.get("grad_p")
            g_rho = (self.rho0 * self.gravity.to(state.dtype)).expand_as(state.v)
            if pi is None:
                pi = g_rho
            elif sysm.has_walls:  # walls: Shepard extrapolation of the fluid's pi
                pi = torch.where(sysm.fluid[:, None], pi, sysm._extrap(pi))
            div_pi = difference_divergence(pi, sysm.V, pairs, sysm.L)[sysm.fidx]
        b = sysm.rhs(state.v, None if comp is None else comp[sysm.fidx], div_pi)
        x0 = sysm.pack(state.v, state.p)
        c = self.solver_cfg
        # round-off floor of the relative residual (float32: ~6e-6)
        rtol = max(c["rtol"], 50.0 * torch.finfo(b.dtype).eps)
        kw = dict(
            x0=x0,
            M=M,
            rtol=rtol,
            atol=c["atol"],
            maxiter=c["maxiter"],
            divergence_factor=c["divergence_factor"],
            raise_on_fail=c["raise_on_fail"],
        )
        op = sysm
        if self.domain is not None:
            from ..distributed.solve import HaloOperator, RestrictedSchwarz, overlap_mask

            op = HaloOperator(sysm, self.domain, sysm.fidx)
            own = sysm.owned_f
            layers = self.solver_cfg["distributed_overlap"]
            S = overlap_mask(self.domain.owned_mask(), sysm.i, sysm.j, layers)[sysm.fidx]
            kw["M"] = RestrictedSchwarz(M, sysm.fidx, S, own, self.domain)
            kw["reducer"] = self.domain.reducer(own)
        if torch.is_grad_enabled() and b.requires_grad:
            if self.domain is not None:
                raise NotImplementedError("VMS: differentiable solves run on one process")
            res = self._solve_differentiable(sysm, b, kw)
        elif self.method == "gmres":
            res = gmres(op, b, restart=c["restart"], **kw)
        else:
            res = bicgstab(op, b, **kw)
        if self.domain is not None:  # the owners' values on the ghost rows
            res.x = self.domain.halo_update(res.x, sysm.fidx)
        self.last_stats = {
            "iterations": res.iterations,
            "residual": res.relative_residual,
            "converged": int(res.converged),
            "seconds": time.perf_counter() - t0,
            "solve_seconds": res.seconds,
            "setup_seconds": M.setup_seconds,
            "beta": sysm.beta,
            "velocity_multigrid": int(M.velocity == "multigrid"),
            "n_dirichlet": int(self._count(sysm.dirichlet)),
            "n_pinned": 0 if sysm.pinned is None else int(self._count(sysm.pinned)),
            "operator_fallback": 0 if sysm.ops is None else sysm.ops.n_fallback,
        }
        finite = torch.isfinite(res.x).all().to(b.dtype).reshape(1)
        if not res.converged and float(self._allreduce(finite, "min")[0]) == 0.0:
            raise SolverError(f"vms: block solve failed ({res.reason})", res)
        return sysm, res.x

    def _solve_differentiable(self, sysm, b: torch.Tensor, kw: dict):
        """The block solve as :func:`torchsph.linalg.adjoint.linear_solve`: gradients reach
        the right-hand side (velocities, body force) by one adjoint solve A^T lambda = dl/dX
        with the same Krylov method and block preconditioner (A^T v by autograd of the
        matrix-free operator). The operator's geometry is held fixed (no gradient into the
        pair weights)."""
        c = self.solver_cfg

        def solve(op, rhs, first):
            kw1 = dict(kw, x0=kw["x0"].detach() if first else None, raise_on_fail=False)
            if self.method == "gmres":
                return gmres(op, rhs, restart=c["restart"], **kw1)
            return bicgstab(op, rhs, **kw1)

        return solve_with_adjoint(sysm.apply, b, solve, symmetric=False, name="vms block solve")

    # ------------------------------------------------------------------ restart
    def checkpoint_state(self) -> dict:
        """Scalars carried from step to step: the shifting speed in tau and the reference
        strain rate of the VMS-LES (set on the first step)."""
        return {"a_shift": self._a_shift, "S_ref": self._S_ref}

    def restored(self, saved: dict) -> None:
        self._a_shift = float(saved.get("a_shift", 0.0))
        S = saved.get("S_ref")
        self._S_ref = None if S is None else float(S)

    # ------------------------------------------------------------------ step
    def initialise(self, state: ParticleState) -> ParticleState:
        """Build the neighbour list (state in its order); the scene's pressure is the guess."""
        state, _ = self.neighbours.update(state)
        return state

    def step(self, state: ParticleState, dt: float) -> ParticleState:
        """One implicit step: solve the block system at x^n, then x^{n+1} = x^n + dt u^{n+1}
        (``euler``); ``midpoint``: at x^{n+1/2} = x^n + dt/2 u^n, then x^{n+1} = x^{n+1/2} +
        dt/2 u^{n+1} (Lind et al. 2012, the ISPH default)."""
        half = self.time_integration == "midpoint"
        if half:
            fl0 = (state.kind == FLUID)[:, None]
            state = state.replace(x=state.x + 0.5 * dt * torch.where(fl0, state.v, 0.0 * state.v))
        state, pairs = self.neighbours.update(state)
        sysm, X = self.solve(state, pairs, dt)
        d = state.dim
        fluid = state.kind == FLUID
        v_new = state.v.clone()
        v_new[sysm.fidx] = X[:, :d]
        vw = state.extra.get("v_wall")
        v_new = torch.where(fluid[:, None], v_new, vw if vw is not None else 0 * v_new)
        if self.wall_guard > 0 and sysm.has_walls:
            v_new = self.guard(state, pairs, v_new)
        p_new = sysm.pressure(X[:, d])
        step_x = torch.where(fluid[:, None], 0.5 * dt, dt) if half else dt  # walls: full step
        x_new = state.x + step_x * v_new
        if self.shifting > 0:
            dr = self.shift(state, pairs, sysm, dt)
            x_new = x_new + dr
            speed = torch.linalg.vector_norm(dr, dim=-1)
            self._a_shift = float(self._fluid_mean(speed, state.kind == FLUID)) / dt
        out = state.replace(x=x_new, v=v_new, p=p_new, t=state.t + dt)
        if (self.free_surface and self.surface_extrapolation == "lagged") or self.oss:
            zu = X.new_zeros((sysm.nf, d))
            gp = sysm.terms(zu, sysm.p_scale * X[:, d], const=True)[1]
            gp_full = torch.zeros_like(state.v).index_copy_(0, sysm.fidx, gp)
            out = out.with_extra(grad_p=gp_full)
        return out

    def shift(self, state: ParticleState, pairs: Pairs, sysm: BlockSystem, dt: float):
        """Particle shifting (torchsph.shifting), (N, d) [m], tangential only on free-surface
        particles; its mean speed |dr| / dt is the convective velocity |a| in tau for the
        next step."""
        V = state.m / state.rho
        fluid = state.kind == FLUID
        dx = float(self._fluid_mean(V, fluid)) ** (1.0 / state.dim)
        surf = sysm.dirichlet if self.free_surface else None
        return shift_displacement(
            A=self.shifting,
            state=state,
            pairs=pairs,
            V=V,
            kernel=self.neighbours.kernel,
            dx=dx,
            dt=dt,
            surface=surf,
            normal=sysm.normal,
            wall_pairs=sysm.wp if self.shifting_walls == "tangential" else None,
            u_max=fluid_speed_max(state, self.domain),
        )

    def guard(self, state: ParticleState, pairs: Pairs, v: torch.Tensor) -> torch.Tensor:
        """Kinematic no-penetration guard (as the ISPH scheme's): a fluid particle closer than
        ``wall_guard`` dx to a wall particle loses the part of its velocity (relative to the
        wall) that points into the wall, u <- u - min(0, (u - u_w) . n) n, n = -sum_w V_w
        gradW_iw / |.|. Free-surface (Dirichlet) particles have no continuity row, so the
        sliding surge front is otherwise held off the floor only by the wall pressure."""
        n = state.n
        V = state.m / state.rho
        fw = (state.kind == WALL)[pairs.j] & (state.kind == FLUID)[pairs.i]
        sel = torch.nonzero(fw).flatten()
        i, j = pairs.i[sel], pairs.j[sel]
        gw = scatter_sum(V[j][:, None] * pairs.gradW_ij[sel], i, n)
        nrm = -gw / torch.linalg.vector_norm(gw, dim=-1, keepdim=True).clamp(min=1e-300)
        big = torch.full((n,), float("inf"), dtype=v.dtype, device=v.device)
        dmin = big.scatter_reduce(0, i, pairs.r_ij[sel], reduce="amin")
        vw = state.extra.get("v_wall")
        if vw is not None:
            w = pairs.w_ij[sel]
            uw = (
                scatter_sum(vw[j] * w[:, None], i, n)
                / scatter_sum(w, i, n).clamp(min=1e-300)[:, None]
            )
        else:
            uw = torch.zeros_like(v)
        un = dot(v - uw, nrm)
        dx = V ** (1.0 / state.dim)
        close = (dmin < self.wall_guard * dx) & (state.kind == FLUID) & (un < 0)
        return torch.where(close[:, None], v - un[:, None] * nrm, v)


# ---------------------------------------------------------------- configuration
CONFIG_KEYS = {
    "name": string({"vms"}),
    "tau_dyn": number(*POS),
    "c1": number(*NONNEG),
    "c2": number(*NONNEG),
    "h_e": number(*POS, nullable=True),
    "dt": number(*POS, nullable=True),
    "cfl": number(lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "force_factor": number(*POS),
    "dt_max": number(*POS, nullable=True),
    "u_floor": number(*NONNEG),
    "correction": boolean(),
    "no_slip": boolean(),
    "fs_method": string({"divergence", "number_density"}),
    "fs_threshold": number(*POS, nullable=True),
    "fs_offset": number(lambda v: 0 <= v <= 1, "a number in [0, 1] (fraction of dx)"),
    "pairing": string({"adjoint", "consistent"}),
    "dry_walls": boolean(),
    "alpha": number(lambda v: 0 <= v <= 1, "a number in [0, 1]"),
    "air_ghosts": boolean(),
    "oss": boolean(),
    "wall_guard": number(*NONNEG),
    "shifting_walls": string({"tangential", "free"}, nullable=True),
    "correction_cond_max": number(
        lambda v: v == 0 or v >= 1, "0 (off), a number >= 1, or null", nullable=True
    ),
    "time_integration": string({"euler", "midpoint"}),
    "operators": string(set(OPERATOR_SETS)),
    "shifting": number(
        lambda v: 0 <= v <= 5, "a number in [0, 5] or null (scene default)", nullable=True
    ),
    "velocity_block": string({"auto", "multigrid", "jacobi"}),
    "cahouet_chabard": boolean(),
    "walls": string({"adami", "mirror"}, nullable=True),
    "surface_extrapolation": string({"gravity", "lagged"}),
    "anchor_radius": number(
        lambda v: 0.5 <= v <= 1, "a number in [0.5, 1] (fraction of the support)"
    ),
}


def cross_check(cfg: dict) -> None:
    """Combinations the scheme cannot run (raises ConfigError)."""
    sol = cfg.get("solver") or {}
    if sol.get("method") not in (None, "cg", "gmres", "bicgstab"):
        raise ConfigError(f"solver.method = {sol.get('method')!r}: vms runs gmres or bicgstab")
    if cfg["scheme"]["velocity_block"] == "multigrid" and sol.get("preconditioner") == "none":
        raise ConfigError(
            "scheme.velocity_block = multigrid needs solver.preconditioner = multigrid or jacobi"
        )
    ops = cfg["scheme"].get("operators", "standard")
    if ops != "standard" and not cfg["scheme"].get("no_slip", True):
        raise ConfigError(
            f"scheme.operators = {ops} with scheme.no_slip = false: the consistent viscous "
            "Laplacian needs the no-slip ghost velocities; use operators=standard"
        )
    sch = cfg["scheme"]
    try:
        resolve_walls(sch.get("walls"), sch.get("pairing", "consistent"), ops)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    _ = has_free_surface(cfg["scene"])


def from_config(cfg: dict, *, neighbours, scene, solver=None) -> VMS:
    """VMS from the validated scheme group (without ``name``) and the solver group."""
    kw = dict(cfg)
    kw["u_floor"] = kw.pop("u_floor") * scene.u_ref
    kw["u_ref"] = scene.u_ref
    scene_defaults(kw, scene)
    if kw.get("shifting_walls") is None:
        kw["shifting_walls"] = "tangential" if scene.disordering else "free"
    return VMS(
        neighbours=neighbours,
        rho0=scene.rho0,
        nu=scene.nu,
        gravity=scene.gravity,
        free_surface=scene.free_surface,
        solver=solver,
        **kw,
    )
