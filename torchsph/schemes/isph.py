"""Projection (velocity-pressure split) incompressible SPH, the ISPH baseline (NUMERICS §4).

Cummins & Rudman 1999 (J. Comput. Phys. 152:584), Shao & Lo 2003 (Adv. Water Resour.
26:787), with the relaxed density-invariance source of Asai, Aly, Sonoda & Sakai 2012
(J. Appl. Math. 2012:139583). One step of length dt, positions frozen during the step:

    1. f_i  = g + nu <lap u>_i                       body + viscous acceleration (explicit)
       u*_i = u^n_i + dt f_i                         (or implicit: (I - dt nu L_v) u* = u^n + dt g)
    2. <lap p>_i = (rho0/dt) <div u*>_i + alpha (rho0 - rho_i)/dt^2
       p = p_s on free-surface particles (Dirichlet), consistent Neumann at walls (below)
    3. u^{n+1}_i = u*_i - (dt/rho0) <grad p>_i,      x^{n+1}_i = x^n_i + dt u^{n+1}_i
       rho^{n+1}_i = rho^n_i - dt rho^n_i <div u^{n+1}>_i   (continuity; or summation)
    4. particle shifting (torchsph.shifting; Lind et al. 2012, Sun et al. 2017 form), on by
       default (A = 1) in scenes whose flow disorders the particles (dam break,
       Taylor-Green): without it the projection step lets particles cluster and the dx = 2 cm
       dam break blows up at t = 0.12-0.34 s; with it the dx = 1 cm run goes through the
       impact and the splash (tests/test_isph.py, benchmarks/isph_dambreak_iterations.py).

Operators (NUMERICS §3): the Poisson matrix is the V-weighted Morris Laplacian over the
fluid (:class:`~torchsph.linalg.ParticleLaplacian`, SPD with Dirichlet rows), solved by the
configured :class:`~torchsph.linalg.PoissonSolver` (default multigrid-PCG on the
neighbour-search cells), warm-started from the previous pressure. Divergence and gradient
are the difference forms <div u>_i = sum_j V_j (u_j - u_i) . L_i gradW_ij and
<grad p>_i = L_i sum_j V_j (p_j - p_i) gradW_ij, with the Bonet-Lok correction L_i when
``kernel_correction`` (exact for linear fields: a hydrostatic pressure gives exactly rho0 g).
Volumes are V = m / rho0 (incompressible).

Time integration (``time_integration``): ``midpoint`` (default; Lind et al. 2012, J.
Comput. Phys. 231:1499) drifts to x^{n+1/2} = x^n + dt/2 u^n, does steps 1-3 there and ends
with x^{n+1} = x^{n+1/2} + dt/2 u^{n+1}; ``euler`` does them at x^n with x^{n+1} = x^n +
dt u^{n+1} (the pressure then lags the advection by one step).

Walls, ``walls = active`` (Shao & Lo 2003; the default with the consistent operator sets):
wall particles with a fluid neighbour
are PPE unknowns with the source (rho0/dt) <div u*>_w, u*_w = u_wall + dt f_w; the part of
their support beyond the outer wall layer (and the air part of near-surface fluid rows) is
filled with ghosts p_g = p_i + grad p* . (x_g - x_i), grad p* = rho0 f (the Neumann datum
below; ``surface_extrapolation`` picks the fluid-row estimate), which adds
-grad p* . sum_{j active} a_ij x_ij to the right-hand side: a resting tank is then an
exact discrete equilibrium (round-off level, test_isph.py). ``walls = mirror`` (the default
with the standard operators; measured on the Lobovsky dam break at dx = 5 mm: the active wall
rows ahead of a surge front see its arrival as compression and lift the front off the bed,
and the sensors then get a quarter of the measured impact impulse, the mirrored walls
0.9-1.26x of it and the first impact 0.02 t* from the experiment's instead of 0.14): walls
(dummy particles, Adami et al. 2012 geometry) carry the **consistent Neumann
condition** of NUMERICS §5.4 pair-wise: at a wall n . grad p = rho0 n . (g + nu lap u - a_wall). Each
wall particle w gets the extrapolated acceleration f_w = sum_f f_f W_wf / sum_f W_wf - a_w
and, seen from fluid particle i, the mirrored pressure and predicted velocity

    p_w - p_i = rho0 f_w . (x_w - x_i),        u*_w = u_wall + dt f_w

(the pair-wise form of Adami's extrapolation with g -> f_w; "fixed wall ghost particles"
with mirrored pressure). The wall-pair part of the Laplacian then is a known flux
q_i = sum_w a_iw rho0 f_w . x_iw that moves to the right-hand side: the matrix stays the
symmetric fluid-only operator. With these, a resting tank (f = g, u* = dt g everywhere) is
an exact discrete equilibrium: <div u*> = 0 and the linear hydrostatic pressure solves the
system; the plain dp/dn = 0 (walls at u* = 0) instead gives a spurious source
-rho0 g . sum_w V_w gradW_iw in the first wall layers.

Free surface: :func:`torchsph.free_surface.detect` marks particles (``surface_method``,
``surface_threshold``); they are Dirichlet with p_s = rho0 delta max(0, -g . n_i), the
hydrostatic pressure at delta = ``surface_offset`` dx below the surface (the particle sits
half a spacing inside the fluid it represents; n_i the outward normal -grad(sum_j V_j W_ij)
normalised). ``surface_offset = 0`` is the classic p = 0. Without a free surface (periodic
boxes, closed channels) the pressure is fixed up to a constant: the source is made
compatible (zero V-weighted mean) and one particle per component is pinned to 0.

Per-step solver statistics are on ``scheme.last_stats`` (iterations, residual, seconds,
setup_seconds, converged, fallback, unknowns, dirichlet, preconditioner); the run loop may
copy them into the HDF5 series and the progress bar.
"""

from __future__ import annotations

import math

import torch

from .. import free_surface
from ..boundary import WallPairs, extrapolate_wall
from ..config.keys import NONNEG, POS, ConfigError, boolean, has_free_surface, number, string
from ..consistent import OPERATOR_SETS, Operators
from ..distributed.solve import HaloOperator, owned_sum
from ..linalg import (
    JacobiPreconditioner,
    ParticleLaplacian,
    SolverError,
    SolveResult,
    cg,
    make_solver,
)
from ..linalg.adjoint import solve_with_adjoint
from ..operators import (
    Neighbourhood,
    Pairs,
    correction_matrix,
    density_summation,
    dot,
    gradient_sum,
    morris_weights,
    scatter_sum,
    viscous_morris,
)
from ..operators import gradient as operators_gradient
from ..shifting import fluid_speed_max, shift_displacement
from ..state import FLUID, WALL, ParticleState
from . import scene_defaults
from .base import Contract, Scheme, SolveRecord


class ISPH(Scheme):
    """Projection ISPH. Holds constants only; ``step(state, dt)`` returns a new state.

    Args:
        neighbours: the :class:`Neighbourhood` (search + kernel + list life cycle).
        solver: a :class:`~torchsph.linalg.PoissonSolver` (``make_solver(cfg)``).
        rho0 [kg/m^3]; gravity (d,) [m/s^2]; nu [m^2/s]; dx particle spacing [m].
        free_surface: whether to detect a free surface (Dirichlet rows).
        alpha: density-invariance relaxation (Asai et al. 2012), fraction of the density
            error removed per step, in [0, 1] (0 = divergence-free source only).
        density: 'continuity' (rho^{n+1} = rho^n - dt rho^n <div u^{n+1}>, the accumulated
            discrete compression; no free-surface deficiency) | 'summation'
            (rho_i = sum_j m_j W_ij over fluid and walls, Asai's number-density form).
        kernel_correction: Bonet-Lok corrected gradient and divergence.
        viscosity: 'explicit' (dt limited by 0.125 h^2 / nu) | 'implicit' (backward Euler,
            walls at their velocity, Jacobi-PCG; no viscous dt limit).
        no_slip: no-slip (True) or free-slip walls (viscous sum over fluid pairs only).
        cfl: advective CFL number, dt <= cfl h / |u|max; force limit 0.25 sqrt(h / |g|).
        dt: fixed step [s] or None (adaptive).
        u_floor: velocity floor [m/s] of the CFL rule (the scene's velocity scale times a
            factor; keeps the first steps of a flow starting from rest short).
        surface_method, surface_threshold: free-surface detection (None = default).
        surface_offset: delta / dx of the surface Dirichlet value (see module docstring).
        shifting: shifting coefficient A (0 = off): dr_i = -A h |u|max dt grad C_i with
            grad C_i = sum_j V_j [1 + 0.2 (W_ij / W(dx))^4] gradW_ij, |dr_i| <= 0.1 dx; at
            free-surface particles only the tangential part is kept (Lind et al. 2012;
            |u|max, the current largest fluid speed, as in Sun et al. 2017).
        shifting_correction: carry a shifted particle's velocity to its new position,
            u += (grad u) . dr (Lind et al. 2012).
        operators: 'standard' | 'corrected' | 'second_order' (torchsph.consistent): the
            viscous Laplacian, div u*, grad p and the shifting correction; the Poisson matrix
            stays the SPD Morris Laplacian.
        correction_cond_max: Bonet-Lok rows above this condition number use the plain kernel
            gradient (``operators.correction_matrix``); None/0: determinant test only.
        u_ref: velocity scale [m/s] (zero-source test of the Poisson equation).
    """

    name = "isph"
    domain = None
    # distributed runs (torchsph.distributed): the step refreshes ghost values of its
    # intermediate fields (u*, surface data, u^{n+1}) and of every Krylov vector, so the halo
    # needs only the dependent passes between two refreshes (3 supports)
    contract = Contract(name="isph", halo_depth=3, distributed="collective", implicit=True)

    def bind_domain(self, domain) -> None:
        """Exchange halos and reduce over ``domain`` inside the step's solves."""
        self.domain = domain

    @property
    def last_solve(self) -> SolveRecord:
        return SolveRecord(dict(self.last_stats))

    _warned_dt = False

    def __init__(
        self,
        *,
        neighbours: Neighbourhood,
        solver,
        rho0: float,
        gravity,
        dx: float,
        nu: float = 0.0,
        free_surface: bool = True,
        alpha: float = 0.0,
        density: str = "continuity",
        kernel_correction: bool = True,
        viscosity: str = "explicit",
        no_slip: bool = True,
        cfl: float = 0.25,
        dt: float | None = None,
        u_floor: float = 0.0,
        surface_method: str = "divergence",
        surface_threshold: float | None = None,
        surface_offset: float = 0.5,
        surface_extrapolation: str = "gravity",
        walls: str = "active",
        time_integration: str = "midpoint",
        pressure_gradient: str = "difference",
        wall_guard: float = 0.8,
        anchor_radius: float = 0.9,
        shifting: float = 0.0,
        shifting_correction: bool = False,
        operators: str = "standard",
        correction_cond_max: float | None = 10.0,
        u_ref: float = 1.0,
    ):
        super().__init__()
        if operators not in OPERATOR_SETS:
            raise ValueError(f"scheme.operators = {operators!r}: allowed {list(OPERATOR_SETS)}")
        if operators != "standard" and walls == "mirror":
            raise ValueError(
                f"scheme.operators = {operators!r} needs scheme.walls = 'active' (the mirrored "
                "wall pressure is per pair, not a field the consistent operators can take)"
            )
        self.operators = operators
        self.cond_max = float(correction_cond_max) if correction_cond_max else None
        if density not in ("continuity", "summation"):
            raise ValueError(f"scheme.density = {density!r}: allowed 'continuity', 'summation'")
        if viscosity not in ("explicit", "implicit"):
            raise ValueError(f"scheme.viscosity = {viscosity!r}: allowed 'explicit', 'implicit'")
        self.neighbours = neighbours
        self.solver = solver
        self.rho0, self.nu, self.dx = float(rho0), float(nu), float(dx)
        self.register_buffer("gravity", torch.as_tensor(gravity, dtype=torch.float64))
        self.free_surface = bool(free_surface)
        self.alpha, self.density = float(alpha), density
        self.kernel_correction = bool(kernel_correction)
        self.viscosity, self.no_slip = viscosity, bool(no_slip)
        self.cfl, self.dt_fixed, self.u_floor = float(cfl), dt, float(u_floor)
        self.surface_method, self.surface_threshold = surface_method, surface_threshold
        self.surface_offset = float(surface_offset)
        if surface_extrapolation not in ("none", "gravity", "lagged"):
            raise ValueError(
                f"scheme.surface_extrapolation = {surface_extrapolation!r}: allowed 'none', "
                "'gravity', 'lagged'"
            )
        self.surface_extrapolation = surface_extrapolation
        self.wall_guard = float(wall_guard)
        if not 0.5 <= anchor_radius <= 1.0:
            raise ValueError(f"scheme.anchor_radius = {anchor_radius}: allowed [0.5, 1]")
        self.anchor_radius = float(anchor_radius)
        if walls not in ("active", "mirror"):
            raise ValueError(f"scheme.walls = {walls!r}: allowed 'active', 'mirror'")
        self.walls = walls
        if time_integration not in ("midpoint", "euler"):
            raise ValueError(
                f"scheme.time_integration = {time_integration!r}: allowed 'midpoint', 'euler'"
            )
        self.time_integration = time_integration
        if pressure_gradient not in ("sum", "difference"):
            raise ValueError(
                f"scheme.pressure_gradient = {pressure_gradient!r}: allowed 'sum', 'difference'"
            )
        self.pressure_gradient = pressure_gradient
        self.shifting, self.u_ref = float(shifting), float(u_ref)
        self.shifting_correction = bool(shifting_correction)
        self.last_stats: dict = {}
        self._initialised = False

    @property
    def h(self) -> float:
        return self.neighbours.kernel.h

    # ------------------------------------------------------------------ time step
    def stable_dt(self, state: ParticleState) -> float:
        """dt = min(cfl h / max(|u|max, u_floor), 0.125 h^2 / nu [explicit], 0.25 sqrt(h/|g|))."""
        h = self.h
        if self.dt_fixed is not None:
            lim = 0.125 * h * h / self.nu if self.nu > 0 else math.inf
            if self.viscosity == "explicit" and self.dt_fixed > lim and not self._warned_dt:
                import warnings

                self._warned_dt = True
                warnings.warn(
                    f"scheme.dt = {self.dt_fixed:g} s exceeds the explicit viscous limit "
                    f"0.125 h^2 / nu = {lim:.3g} s: the step is unstable; lower scheme.dt or "
                    "set scheme.viscosity=implicit",
                    stacklevel=2,
                )
            return float(self.dt_fixed)
        fluid = state.kind == FLUID
        vmax = float(torch.where(fluid[:, None], state.v, 0.0).abs().amax()) * math.sqrt(state.dim)
        dt = self.cfl * h / max(vmax, self.u_floor, 1e-12)
        if self.nu > 0 and self.viscosity == "explicit":
            dt = min(dt, 0.125 * h * h / self.nu)
        g = float(torch.linalg.vector_norm(self.gravity))
        if g > 0:
            dt = min(dt, 0.25 * math.sqrt(h / g))
        return dt

    # ------------------------------------------------------------------ pieces
    # ------------------------------------------------------------------ distributed helpers
    def _sync(self, *fields: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Ghost rows of per-particle fields (N, ...) replaced by the owners' values (one
        message for all; bool fields travel as 0/1). Identity on one process."""
        if self.domain is None:
            return fields
        ref = next(f for f in fields if f.is_floating_point())
        cols = [f.reshape(f.shape[0], -1).to(ref.dtype) for f in fields]
        out = self.domain.halo_update(torch.cat(cols, dim=1))
        res, k = [], 0
        for f, c in zip(fields, cols, strict=True):
            v = out[:, k : k + c.shape[1]].reshape(f.shape)
            res.append(v > 0.5 if f.dtype == torch.bool else v.to(f.dtype))
            k += c.shape[1]
        return tuple(res)

    def _owned(self, rows: torch.Tensor | None = None) -> torch.Tensor | None:
        if self.domain is None:
            return None
        m = self.domain.owned_mask()
        return m if rows is None else m[rows]

    def _gsum(self, t: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """Sum over owned entries of all ranks (the local sum on one process), along dim 0."""
        return owned_sum(self.domain, t, rows)

    def _counts(self, A) -> dict:
        """Unknowns, Dirichlet and pinned particles of the pressure matrix (all ranks' owned)."""
        c = torch.stack([A.unknown, A.dirichlet, A.pinned]).to(torch.float64)
        n = self._gsum(c.T).tolist()
        return {"unknowns": int(n[0]), "dirichlet": int(n[1]), "isolated": int(n[2])}

    def _krylov(self, A, rows):
        """(operator, reducer, owned mask) of a distributed solve over the unknowns ``rows``
        of A (halo refresh before every product, owned-row reductions)."""
        own = self._owned(rows)
        return HaloOperator(A, self.domain, rows), self.domain.reducer(own), own

    def _laplacian(self, state, pairs, a, V, **kw) -> ParticleLaplacian:
        """ParticleLaplacian on this rank's pairs; a component without Dirichlet particle (a
        droplet, a closed box) is pinned at its smallest global id, found across ranks."""
        if kw.get("isolated", "pin") != "ignore":  # pin by global id (any rank count)
            from ..distributed.solve import floating_roots

            kw["isolated_roots"] = lambda lab, touch, rows: floating_roots(
                self.domain, lab, touch, rows, state.id
            )
        return ParticleLaplacian(pairs.i, pairs.j, a, V, **kw)

    def _wall_pairs(self, state, pairs):
        return self.neighbours.wall_pairs(state.kind, pairs)

    def _shepard_to_walls(self, f: torch.Tensor, pairs: Pairs, wp: WallPairs, n: int):
        """Kernel average of the fluid field f (N, d) onto the wall particles (N, d)."""
        w = pairs.w_ij[wp.index]
        S = scatter_sum(w, wp.i, n)
        fs = scatter_sum(f[wp.j] * w[:, None], wp.i, n)
        return fs / torch.where(S > 0, S, torch.ones_like(S))[:, None], S > 0

    def viscous(
        self, state: ParticleState, pairs: Pairs, wp, v: torch.Tensor, ops=None
    ) -> torch.Tensor:
        """nu <lap u>_i (N, d) [m/s^2]: Morris et al. (1997), or the operator set's Laplacian of
        each component (``ops``); walls by Adami's no-slip ghost velocities."""
        fluid = state.kind == FLUID
        rho = torch.full_like(state.m, self.rho0)
        mu = self.nu * self.rho0
        g = self.gravity.to(state.dtype)

        def consistent(vv):
            return self.nu * torch.stack([ops.laplacian(vv[:, a]) for a in range(state.dim)], -1)

        if wp is None:
            return viscous_morris(v, state.m, rho, mu, pairs) if ops is None else consistent(v)
        _, v_visc = extrapolate_wall(
            p=torch.zeros_like(state.m),
            rho=rho,
            v=v,
            pairs=pairs,
            wp=wp,
            wall=state.kind == WALL,
            gravity=g,
            v_wall=state.extra.get("v_wall"),
            no_slip=self.no_slip,
        )
        if ops is not None:
            return consistent(v_visc)
        mask = None
        if not self.no_slip:
            mask = (fluid[pairs.i] & fluid[pairs.j]).to(v.dtype)
        return viscous_morris(v_visc, state.m, rho, mu, pairs, pair_mask=mask)

    def implicit_viscous(self, state, pairs, V, u_rhs, v_wall):
        """u* from (I - dt nu L_v) u* = u_rhs, walls Dirichlet at their velocity (Jacobi-PCG).

        Matrix V_i u_i + dt nu V_i sum_j |a_ij| (u_i - u_j) (Morris weights, SPD), one solve
        per component.
        """
        fluid = state.kind == FLUID
        wall = state.kind == WALL
        A = ParticleLaplacian.from_pairs(
            pairs, V, dirichlet=wall, active=fluid | wall, isolated="ignore"
        )
        c = self._dt * self.nu
        Vu = A.volume
        domain, rows = self.domain, A.index
        op = HaloOperator(A, domain, rows, volume=Vu, c=c)  # ghost values from their owners
        M = JacobiPreconditioner(op.diagonal())
        red = None if domain is None else domain.reducer(self._owned(rows))
        out = u_rhs.clone()
        its = 0
        for k in range(state.dim):
            b = Vu * A.gather(u_rhs[:, k]) + c * A.lift(v_wall[:, k])
            res = cg(op, b, x0=A.gather(u_rhs[:, k]), M=M, rtol=1e-10, reducer=red)
            its += res.iterations
            xk = res.x if domain is None else domain.halo_update(res.x, rows)
            out[:, k] = A.scatter(xk, g=v_wall[:, k])
        self.last_stats["viscous_iterations"] = its
        return torch.where(fluid[:, None], out, u_rhs)

    def _surface_gradient(self, state: ParticleState, f: torch.Tensor):
        """Pressure-gradient estimate grad p* (N, d) for the air ghosts and p_s, or None."""
        if self.surface_extrapolation == "gravity":
            return self.rho0 * f
        if self.surface_extrapolation == "lagged":
            gp = state.extra.get("grad_p")
            return self.rho0 * f if gp is None else gp
        return None

    def _guard(self, state, pairs, wp, V, u, v_wall):
        """Kinematic no-penetration guard: a fluid particle closer than ``wall_guard`` dx to a
        wall particle loses the part of its velocity (relative to the wall) that points into
        the wall, u <- u - min(0, (u - u_w) . n) n, n = -sum_w V_w gradW_iw / |.| (the wall
        normal into the fluid). The projection's Neumann condition acts on the divergence of
        unknown rows only; free-surface (Dirichlet) particles sliding along a wall, e.g. the
        surge front, are otherwise held off only by the mirrored pressure."""
        n = state.n
        fw = (state.kind == WALL)[pairs.j]
        sel = torch.nonzero(fw & (state.kind[pairs.i] == FLUID)).flatten()
        gw = scatter_sum(V[pairs.j[sel]][:, None] * pairs.gradW_ij[sel], pairs.i[sel], n)
        nrm = -gw / torch.linalg.vector_norm(gw, dim=-1, keepdim=True).clamp(min=1e-30)
        big = torch.full((n,), float("inf"), dtype=u.dtype, device=u.device)
        dmin = big.scatter_reduce(0, pairs.i[sel], pairs.r_ij[sel], reduce="amin")
        uw = (
            scatter_sum(v_wall[pairs.j[sel]] * pairs.w_ij[sel][:, None], pairs.i[sel], n)
            / scatter_sum(pairs.w_ij[sel], pairs.i[sel], n).clamp(min=1e-30)[:, None]
        )
        un = dot(u - uw, nrm)
        close = (dmin < self.wall_guard * self.dx) & (state.kind == FLUID) & (un < 0)
        return torch.where(close[:, None], u - un[:, None] * nrm, u)

    def _grad_diff(self, dq: torch.Tensor, V: torch.Tensor, pairs: Pairs, L) -> torch.Tensor:
        """L_i sum_j V_j dq_ij gradW_ij for per-pair differences dq_ij (P,) -> (N, d)."""
        g = pairs.sum_i((V[pairs.j] * dq)[:, None] * pairs.gradW_ij)
        return g if L is None else torch.einsum("nab,nb->na", L, g)

    def _div(self, u: torch.Tensor, V: torch.Tensor, pairs: Pairs, L, ops=None) -> torch.Tensor:
        """<div u>_i = sum_j V_j (u_j - u_i) . (L_i gradW_ij) over all neighbours (N,); with the
        second-order set the trace of the FI gradients of the components."""
        if ops is not None and ops.name == "second_order":
            return sum(ops.gradient(u[:, a])[:, a] for a in range(u.shape[1]))
        g = pairs.grad_tensor(u, V)  # (N, d, d): sum_j V_j (u_j - u_i)_a (gradW_ij)_b
        if L is None:
            return torch.diagonal(g, dim1=1, dim2=2).sum(-1)
        return torch.einsum("nab,nab->n", L, g)

    def shift(self, state, pairs, V, dt, surface, normal) -> torch.Tensor:
        """Particle shifting displacement (N, d) [m] (torchsph.shifting)."""
        return shift_displacement(
            A=self.shifting,
            state=state,
            pairs=pairs,
            V=V,
            kernel=self.neighbours.kernel,
            dx=self.dx,
            dt=dt,
            surface=surface,
            normal=normal,
            u_max=fluid_speed_max(state, self.domain),
        )

    def _shift_velocity(self, u, dr, V, pairs, L, ops) -> torch.Tensor:
        """(grad u)_i . dr_i (N, d): the velocity change of a particle shifted by dr."""
        if ops is not None and ops.name == "second_order":
            return torch.stack([dot(ops.gradient(u[:, a]), dr) for a in range(u.shape[1])], -1)
        Lc = L if L is not None else correction_matrix(V, pairs, cond_max=self.cond_max)[0]
        return torch.einsum("nka,na->nk", operators_gradient(u, V, pairs, Lc), dr)

    def _solve_distributed(self, A, b, state, b_norm: float, sub=None, graph=None) -> SolveResult:
        """The pressure solve across ranks: halo-refreshed products, owned-row reductions and
        the configured preconditioner over ranks (multigrid: additive Schwarz of the local
        V-cycles with ``distributed_overlap`` layers, plus the replicated global coarse
        correction when ``distributed_coarse`` > 0; Jacobi: the serial iterates up to
        round-off). ``sub(keep)``: the Poisson matrix on the unknowns in ``keep`` (N,);
        ``graph``: its pairs (i, j) inside the support (the overlap layers follow them)."""
        from ..distributed.solve import (
            HybridPreconditioner,
            OwnedPreconditioner,
            ReplicatedCoarse,
            SchwarzPreconditioner,
            overlap_mask,
        )

        op, red, own = self._krylov(A, A.index)
        cfg = self.solver.cfg
        grid = self.neighbours.nl.grid
        if cfg["preconditioner"] == "multigrid":
            keep = overlap_mask(self.domain.owned_mask(), *graph, cfg["distributed_overlap"])
            As = sub(keep)
            M = SchwarzPreconditioner(
                self.solver.preconditioner(As, grid=grid, x=state.x), As.index, A.index, self.domain
            )
            if cfg["distributed_coarse"] > 0:
                coarse = ReplicatedCoarse(
                    A, self.domain, A.index, state.x, target=cfg["distributed_coarse"]
                )
                M = HybridPreconditioner(M, coarse, op)
        else:
            M = OwnedPreconditioner(self.solver.preconditioner(A, grid=grid, x=state.x), own)
        solver = self.solver
        old, solver.reducer = solver.reducer, red
        try:
            res = solver.solve(op, b, x0=A.gather(state.p), M=M)
        except SolverError as exc:
            if exc.result is not None:
                raise
            res = cg(
                op,
                b,
                M=JacobiPreconditioner(A.diagonal()),
                rtol=solver.cfg["rtol"],
                atol=1e-10 * b_norm,
                maxiter=solver.cfg["fallback_maxiter"],
                reducer=red,
            )
            res.info["fallback"] = True
            res.info["preconditioner"] = "jacobi"
        finally:
            solver.reducer = old
        return res

    def _solve_differentiable(self, A: ParticleLaplacian, b: torch.Tensor, state) -> SolveResult:
        """The pressure solve as :func:`torchsph.linalg.adjoint.linear_solve`: gradients reach
        the right-hand side (u*, hence velocities, body force, viscosity) through one adjoint
        solve with the same multigrid-PCG (A is symmetric: A^T = A). The matrix is geometry
        and is held fixed: no gradient flows into the pair weights (positions)."""
        x0 = A.gather(state.p).detach()
        M = self.solver.preconditioner(A, grid=self.neighbours.nl.grid, x=state.x.detach())
        return solve_with_adjoint(
            A.apply,
            b,
            lambda op, rhs, first: self.solver.solve(A, rhs, x0=x0 if first else None, M=M),
            symmetric=True,
            name="isph pressure solve",
        )

    # ------------------------------------------------------------------ step
    def initialise(self, state: ParticleState) -> ParticleState:
        """Density rho0 on the fluid (incompressible), wall pressure extrapolated."""
        fluid = state.kind == FLUID
        rho = torch.where(fluid, torch.full_like(state.rho, self.rho0), state.rho)
        state = state.replace(rho=rho, m=state.m * rho / state.rho)
        self._initialised = True
        return state

    def restored(self, saved: dict) -> None:
        """A checkpointed state continues: its masses and densities are the run's own (the
        start-up rescaling m rho0 / rho would change the masses by the accumulated density
        drift)."""
        self._initialised = True

    def step(self, state: ParticleState, dt: float) -> ParticleState:
        """One projection step of length dt [s] (module docstring, steps 1-4)."""
        if not self._initialised:
            state = self.initialise(state)
        self._dt = dt
        if self.time_integration == "midpoint":  # Lind et al. 2012: PPE at x^{n+1/2}
            fl0 = (state.kind == FLUID)[:, None]
            state = state.replace(x=state.x + 0.5 * dt * torch.where(fl0, state.v, 0.0 * state.v))
        state, pairs = self.neighbours.update(state)
        n, dtype = state.n, state.dtype
        fluid = state.kind == FLUID
        wall = state.kind == WALL
        fl = fluid[:, None]
        rho0 = self.rho0
        g = self.gravity.to(dtype)
        V = state.m / rho0
        wp = self._wall_pairs(state, pairs)
        v_wall = state.extra.get("v_wall")
        if v_wall is None:
            v_wall = torch.zeros_like(state.v)
        self.last_stats = {}
        ops = None
        if self.operators != "standard":  # consistent set, geometry built once per step
            ops = Operators(self.operators, V, pairs, cond_max=self.cond_max)
            self.last_stats["operator_fallback"] = ops.n_fallback

        # 1. predictor
        if self.nu > 0 and self.viscosity == "explicit":
            f = g + self.viscous(state, pairs, wp, state.v, ops)
            u_star = state.v + dt * f
        elif self.nu > 0:
            u_star = self.implicit_viscous(state, pairs, V, state.v + dt * g, v_wall)
            f = (u_star - state.v) / dt
        else:
            f = g.expand_as(state.v)
            u_star = state.v + dt * f
        f = torch.where(fl, f, g.expand_as(f))
        u_star = torch.where(fl, u_star, v_wall)
        has = None
        if wp is not None:  # wall acceleration (consistent Neumann) and mirrored u*
            a_wall = state.extra.get("a_wall")
            fw, has = self._shepard_to_walls(f, pairs, wp, n)
            fw = torch.where(has[:, None], fw, g.expand_as(fw))
            if a_wall is not None:
                fw = fw - a_wall
            f = torch.where(wall[:, None], fw, f)
            u_star = torch.where(wall[:, None], v_wall + dt * fw, u_star)
        if self.domain is not None:  # owners' u*, f (and wall contact) on the ghosts
            if has is None:
                f, u_star = self._sync(f, u_star)
            else:
                f, u_star, has = self._sync(f, u_star, has)

        # 2. pressure Poisson equation
        if ops is not None:
            L = ops.L
        else:
            L = (
                correction_matrix(V, pairs, cond_max=self.cond_max)[0]
                if self.kernel_correction
                else None
            )
        s = (rho0 / dt) * self._div(u_star, V, pairs, L, ops)
        if self.alpha > 0:
            rho = state.rho
            if self.density == "summation":
                rho = density_summation(state.m, pairs)
            s = s + self.alpha * (rho0 - rho) / (dt * dt)
        a = morris_weights(V, pairs)
        wj = wall[pairs.j]
        mirror = wp is not None and self.walls == "mirror"
        if wp is not None and not mirror:  # walls with a fluid neighbour are unknowns
            active = fluid | (wall & has)
        else:
            active = fluid
        if mirror:  # wall pairs: p_w - p_i = rho0 f_w . (x_w - x_i), a known flux
            dp_wall = rho0 * dot(f[pairs.j], -pairs.x_ij)
            q = pairs.sum_i(torch.where(wj, -a * dp_wall, torch.zeros_like(a)))
            rhs_f = q - s  # -lap_fluid p = q - s
        else:
            rhs_f = -s
        # first moment of the Laplacian weights over the particles that take part in the
        # matrix (minus that of the missing part of the support: a full lattice sums to 0)
        # (mirror: the wall pairs are present through the known flux q, not missing)
        present = active | wall if mirror else active
        aA = torch.where(present[pairs.j], a, torch.zeros_like(a))
        mA = pairs.sum_i(aA[:, None] * pairs.x_ij)
        surface = normal = None
        gp_star = rho0 * f  # Neumann datum at walls: grad p = rho0 (g + nu lap u - a_w)
        if self.free_surface:
            surface = free_surface.detect(
                V,
                state.kind,
                pairs,
                method=self.surface_method,
                threshold=self.surface_threshold,
                w0=float(pairs.w0),
            )
            normal = free_surface.outward_normal(V, pairs)
            gs = self._surface_gradient(state, f)
            if gs is not None:
                gp_star = torch.where(fl, gs, gp_star)
                # p = 0 on the surface -> grad p is normal to it: p_s = delta |grad p*|,
                # ramped to 0 where grad p* is not inward (cos < 0.5 to the inward normal)
                gmag = torch.linalg.vector_norm(gs, dim=-1)
                cos = -dot(normal, gs) / gmag.clamp(min=1e-30)
                p_s = self.surface_offset * self.dx * gmag * (2.0 * cos).clamp(0.0, 1.0)
            else:
                p_s = rho0 * self.surface_offset * self.dx * (-(normal @ g))
            p_s = torch.where(surface, p_s.clamp(min=0.0), torch.zeros_like(p_s))
            if self.domain is not None:  # owners' surface data on the ghosts
                surface, normal, p_s = self._sync(surface, normal, p_s)
        else:
            p_s = None
        # missing part of the support (air, beyond the outer wall layer) as ghosts
        # p_g = p_i + grad p* . (x_g - x_i):
        # sum_missing a_ig (p_i - p_g) = grad p* . sum_missing a_ig x_ig = -grad p* . mA_i
        ghost = dot(gp_star, mA)
        if self.free_surface and self.surface_extrapolation == "none":
            ghost = torch.where(fluid, torch.zeros_like(ghost), ghost)
        rhs_f = torch.where(active, rhs_f - ghost, torch.zeros_like(rhs_f))
        if not self.free_surface:  # pure Neumann: compatible source (zero V-weighted mean)
            Va = torch.where(active, V, torch.zeros_like(V))
            mean = self._gsum(torch.stack([Va * rhs_f, Va], dim=1))
            rhs_f = rhs_f - mean[0] / mean[1]
            rhs_f = torch.where(active, rhs_f, torch.zeros_like(rhs_f))
        anchor = None
        if self.free_surface and self.anchor_radius < 1.0:  # nearly detached clusters too
            anchor = pairs.r_ij < self.anchor_radius * self.neighbours.kernel.support
        A = self._laplacian(
            state, pairs, a, V, dirichlet=surface, active=active, isolated="pin", anchor=anchor
        )
        b = A.rhs(rhs_f, p_s)
        # a source at round-off level (e.g. an exactly divergence-free start) has nothing to
        # solve for: relative-residual Krylov methods would chase round-off and break down
        rows = A.index
        nrm = torch.sqrt(self._gsum(torch.stack([A.volume**2, b.detach() ** 2], dim=1), rows))
        b_ref, b_norm = (rho0 * self.u_ref / (dt * self.h)) * float(nrm[0]), float(nrm[1])
        if b_norm <= 1e-12 * b_ref:
            res = SolveResult(
                x=torch.zeros_like(b),
                iterations=0,
                residual_history=[0.0],
                converged=True,
                seconds=0.0,
                reason="zero right-hand side",
                method="none",
            )
            res.info["preconditioner"] = self.solver.cfg["preconditioner"]
        elif torch.is_grad_enabled() and b.requires_grad:
            if self.domain is not None:
                raise NotImplementedError("ISPH: differentiable solves run on one process")
            res = self._solve_differentiable(A, b, state)
        elif self.domain is not None:
            nz = torch.nonzero(a != 0).flatten()  # the matrix graph: pairs inside the support

            def sub(keep):  # the same matrix on the unknowns in keep, Dirichlet 0 elsewhere
                return ParticleLaplacian(
                    pairs.i,
                    pairs.j,
                    a,
                    V,
                    dirichlet=A.dirichlet | ~keep,
                    active=A.active,
                    isolated="ignore",
                )

            graph = (pairs.i[nz], pairs.j[nz])
            res = self._solve_distributed(A, b, state, b_norm, sub, graph)
        else:
            try:
                res = self.solver.solve(
                    A, b, x0=A.gather(state.p), grid=self.neighbours.nl.grid, x=state.x
                )
            except SolverError as exc:  # no result to fall back from (e.g. non-finite rhs)
                if exc.result is not None:
                    raise
                res = cg(
                    A,
                    b,
                    M=JacobiPreconditioner(A.diagonal()),
                    rtol=self.solver.cfg["rtol"],
                    atol=1e-10 * float(torch.linalg.vector_norm(b)),
                    maxiter=self.solver.cfg["fallback_maxiter"],
                )
                res.info["fallback"] = True
                res.info["preconditioner"] = "jacobi"
        p = A.scatter(res.x if self.domain is None else self.domain.halo_update(res.x, rows), g=p_s)
        self.last_stats.update(
            iterations=int(res.iterations),
            residual=float(res.relative_residual),
            seconds=float(res.seconds),
            setup_seconds=float(res.info.get("setup_seconds", 0.0)),
            converged=bool(res.converged),
            fallback=bool(res.info.get("fallback", False)),
            **self._counts(A),
            preconditioner=str(res.info.get("preconditioner", "")),
        )

        # 3. correction and update
        if self.pressure_gradient == "sum" and not mirror:
            # sum form sum_j V_j (p_i + p_j) gradW_ij = -D^T (V inner product): with the
            # difference divergence an energy-stable pair (NUMERICS §5.4)
            grad_p = gradient_sum(p, V, pairs)
        elif ops is not None and ops.name == "second_order":
            grad_p = ops.gradient(p)
        else:
            dp = p[pairs.j] - p[pairs.i]
            if mirror:
                dp = torch.where(wj, dp_wall, dp)
            grad_p = self._grad_diff(dp, V, pairs, L)
        grad_p = torch.where(fl, grad_p, torch.zeros_like(grad_p))
        u_new = torch.where(fl, u_star - (dt / rho0) * grad_p, v_wall)
        if wp is not None and self.wall_guard > 0:
            u_new = self._guard(state, pairs, wp, V, u_new, v_wall)
        if self.domain is not None and (self.shifting_correction or self.density == "continuity"):
            (u_new,) = self._sync(u_new)  # their neighbours' u^{n+1}
        x_new = state.x + (0.5 * dt if self.time_integration == "midpoint" else dt) * torch.where(
            fl, u_new, torch.zeros_like(u_new)
        )
        if self.density == "continuity":
            u_div = torch.where(fl, u_new, v_wall)
            rho_new = state.rho - dt * state.rho * self._div(u_div, V, pairs, L)
            rho_new = torch.where(fluid, rho_new, state.rho)
            if surface is not None:  # truncated supports: their divergence is not the flow's
                # (accumulated, it reached |rho| ~ 1e15 on splash particles); p is given there
                rho_new = torch.where(surface & fluid, torch.full_like(rho_new, rho0), rho_new)
        else:
            rho_new = torch.where(fluid, density_summation(state.m, pairs), state.rho)
        if self.shifting > 0:
            dr = self.shift(state, pairs, V, dt, surface, normal)
            x_new = x_new + dr
            if self.shifting_correction:  # u(x + dr) = u + (grad u) . dr (Lind et al. 2012)
                u_new = torch.where(
                    fl, u_new + self._shift_velocity(u_new, dr, V, pairs, L, ops), u_new
                )
        if mirror:  # wall pressure for output / probes: Adami average of the mirrors
            p, _ = extrapolate_wall(
                p=p,
                rho=torch.full_like(p, rho0),
                v=state.v,
                pairs=pairs,
                wp=wp,
                wall=wall,
                gravity=f,
                no_slip=False,
            )
        out = state.replace(x=x_new, v=u_new, p=p, rho=rho_new, t=state.t + dt)
        if self.surface_extrapolation == "lagged":
            out = out.with_extra(grad_p=grad_p)
        return out


# ---------------------------------------------------------------- configuration
CONFIG_KEYS = {
    "name": string({"isph"}),
    "alpha": number(lambda v: 0 <= v <= 1, "a number in [0, 1]"),
    "density": string({"continuity", "summation"}),
    "kernel_correction": boolean(),
    "viscosity": string({"explicit", "implicit"}),
    "no_slip": boolean(),
    "cfl": number(lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "dt": number(*POS, nullable=True),
    "u_floor": number(*NONNEG),
    "surface_method": string(set(free_surface.METHODS)),
    "surface_threshold": number(*POS, nullable=True),
    "surface_offset": number(lambda v: 0 <= v <= 1, "a number in [0, 1] (fraction of dx)"),
    "surface_extrapolation": string({"none", "gravity", "lagged"}),
    "walls": string({"active", "mirror"}, nullable=True),
    "time_integration": string({"midpoint", "euler"}),
    "pressure_gradient": string({"sum", "difference"}),
    "wall_guard": number(lambda v: 0 <= v <= 1, "a number in [0, 1] (fraction of dx; 0 = off)"),
    "anchor_radius": number(
        lambda v: 0.5 <= v <= 1, "a number in [0.5, 1] (fraction of the support)"
    ),
    "shifting": number(
        lambda v: 0 <= v <= 10, "a number in [0, 10] or null (scene default)", nullable=True
    ),
    "shifting_correction": boolean(),
    "operators": string(set(OPERATOR_SETS)),
    "correction_cond_max": number(
        lambda v: v == 0 or v >= 1, "0 (off), a number >= 1, or null", nullable=True
    ),
}


def cross_check(cfg: dict) -> None:
    """Combinations the scheme cannot run (raises ConfigError)."""
    if cfg.get("solver") is None:
        raise ConfigError("scheme = isph needs a solver group (e.g. solver=mgcg)")
    if cfg["solver"].get("method", "cg") == "cg" and cfg["solver"].get("preconditioner") not in (
        None,
        "none",
        "jacobi",
        "multigrid",
    ):  # pragma: no cover - validated by linalg
        raise ConfigError(f"solver.preconditioner = {cfg['solver']['preconditioner']!r}")
    sk = cfg["scheme"]
    if has_free_surface(cfg["scene"]) and sk["density"] == "summation" and sk["alpha"] > 0.05:
        raise ConfigError(
            f"scheme.alpha = {sk['alpha']} with density = summation and a free surface: the "
            "deficient kernel sum near the surface acts as a spurious source; use alpha <= 0.05 "
            "or density = continuity"
        )


def from_config(cfg: dict, *, neighbours, scene, solver=None) -> ISPH:
    """ISPH from the validated scheme group (without ``name``) and the solver group."""
    kw = dict(cfg)
    scene_defaults(kw, scene, cond_max_free_surface=10.0)
    if kw.get("walls") is None:  # the consistent sets need wall pressures as a field
        kw["walls"] = "mirror" if kw.get("operators", "standard") == "standard" else "active"
    return ISPH(
        neighbours=neighbours,
        solver=make_solver(solver),
        rho0=scene.rho0,
        gravity=scene.gravity,
        nu=scene.nu,
        dx=scene.dx,
        free_surface=scene.free_surface,
        u_ref=scene.u_ref,
        **{k: v for k, v in kw.items() if k != "u_floor"},
        u_floor=kw.get("u_floor", 0.0) * scene.u_ref,
    )
