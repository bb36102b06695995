"""Velocity-pressure monolithic implicit SPH with VMS stabilisation (the report's scheme).

One step at frozen positions x^n (implicit Euler; report eq. (6), NUMERICS §5.3), fluid rows:

    [ I - (1-beta) dt nu L_v ] u + (dt/rho) G p       = u^n + beta dt nu L_v u^n + dt g
    (1-beta) rho D u         - beta dt L_p p          = -beta rho D u^n

then x^{n+1} = x^n + dt u^{n+1} (``time_integration = midpoint``: the system at x^n + dt/2 u^n).
beta = tau rho / dt with tau = [tau_dyn rho/dt + c1 mu/h_e^2 + c2 rho |a|/h_e]^-1, so
beta = 1 / (tau_dyn + c1 nu dt / h_e^2 + c2 |a| dt / h_e), one number per step (|a| = mean
shifting speed |dr|/dt, else 0); h_e [m] = diameter of the circle (2D) / sphere (3D) with one
background cell's area (volume). beta -> 1: row 2 is the ISPH pressure Poisson equation;
beta -> 0 (very viscous): fully implicit viscosity with a PSPG-scaled stabilisation (Stokes).

Operators on the pair list (fluid rows i; j fluid or wall; L_i Bonet-Lok, identity if off):

    (G p)_i = sum_j V_j (p_j - p_i) L_i gradW_ij         pairing = consistent (exact, linear p)
    (G p)_i = sum_j V_j (p_i L_i + p_j L_j) gradW_ij     pairing = adjoint (D = -G^T, <.,.>_V)
    (D u)_i = sum_j V_j (u_j - u_i) . L_i gradW_ij       (torchsph.operators.divergence)
    (L f)_i = sum_j a_ij (f_i - f_j), a_ij = 2 V_j (x_ij . gradW_ij) / (r_ij^2 + eta^2)  (Morris)

Walls: Adami et al. (2012) Shepard closure p_w = <p>_w + rho g . <x_wf>_w (``adami``) or the
pair-wise mirror p_w - p_i = rho (g - a_w) . (x_w - x_i) (``mirror``); no-slip ghost u_w =
2 v_wall - <u>_w. Free surface: Dirichlet p_s = surface_offset dx |grad p*| with air ghosts
p_i + grad p* . x_gi in L_p; without one a gauge p = 0 at one particle, continuity rows
projected onto zero V-weighted mean. Shapes: N particles, n_f fluid rows, d dimensions.

Block system (:mod:`.system`), X (n_f, d + 1) = [u, q = p dt / (rho h)] [m/s], row 2 x h/rho:
[[A11, h G], [(1-beta) h D, -beta h^2 L_p]]; FGMRES or BiCGStab right-preconditioned by
(:mod:`.preconditioner`) P = [[A11^, A12], [0, S^]], S^-1 ~ (h^2 (-L_p))^-1 + (1-beta) c / h^2
(I + beta c (-L_p))^-1, c = (1-beta) nu dt [m^2], one multigrid V-cycle each (or Jacobi).

Report: shared/seed/report-en.md §3; NUMERICS.md §5. Codina (2001) CMAME 190:2681 (ASGS tau);
Cahouet & Chabard (1988) IJNMF 8:869; Adami, Hu & Adams (2012) JCP 231:7057; Asai et al.
(2012) (density relaxation). Measured history: docs/history/vms.md.
"""

from __future__ import annotations

from ...operators import divergence as difference_divergence
from .config import CONFIG_KEYS, RENAMED_KEYS, cross_check, from_config
from .preconditioner import BlockPreconditioner, ShiftedLaplacian
from .scheme import VMS
from .settings import (
    Discretisation,
    FreeSurfaceSettings,
    ShiftingSettings,
    SolverSettings,
    Stabilisation,
    TimeStepSettings,
    WallModel,
    resolve_walls,
    settings_from_keywords,
)
from .system import (
    BlockSystem,
    Conditions,
    StepConstants,
    element_length,
    stabilisation_beta,
    sum_gradient,
)

__all__ = [
    "BlockPreconditioner",
    "BlockSystem",
    "CONFIG_KEYS",
    "Conditions",
    "Discretisation",
    "FreeSurfaceSettings",
    "RENAMED_KEYS",
    "ShiftedLaplacian",
    "ShiftingSettings",
    "SolverSettings",
    "Stabilisation",
    "StepConstants",
    "TimeStepSettings",
    "VMS",
    "WallModel",
    "cross_check",
    "difference_divergence",
    "element_length",
    "from_config",
    "resolve_walls",
    "settings_from_keywords",
    "stabilisation_beta",
    "sum_gradient",
]
