"""Solid walls as dummy particles (Adami, Hu & Adams 2012, J. Comput. Phys. 231:7057).

One home for the wall rules every scheme uses (the (wall, fluid) pairs themselves are
:class:`torchsph.pairs.WallPairs`, built once per list by the neighbourhood): the Shepard kernel average of fluid values onto the walls
(:func:`wall_sum`, :func:`shepard_to_walls`), the Adami closure (:func:`extrapolate_wall`,
:func:`adami_values`), the mirrored closure's pair-wise pressure difference
(:func:`mirrored_pressure_difference`) and the kinematic no-penetration guard
(:func:`no_penetration_guard`).

Wall particles fill the kernel support outside the fluid. Each step their pressure and
velocity are extrapolated from the fluid:

    p_w = [sum_f p_f W_wf + (g - a_w) . sum_f rho_f x_wf W_wf] / sum_f W_wf
    v~_w = sum_f v_f W_wf / sum_f W_wf,   no-slip: v_w = 2 v_wall - v~_w

(x_wf = x_w - x_f; a_w the wall acceleration). Free slip drops the walls from the viscous
sum. The wall density follows from the equation of state, rho_w = EOS^-1(p_w).
"""

from __future__ import annotations

import torch

from ..pairs import Pairs, WallPairs, dot, scatter_sum
from ..state import FLUID, WALL


def extrapolate_wall(
    *,
    p: torch.Tensor,
    rho: torch.Tensor,
    v: torch.Tensor,
    pairs: Pairs,
    wp: WallPairs,
    wall: torch.Tensor,
    gravity: torch.Tensor,
    v_wall: torch.Tensor | None = None,
    a_wall: torch.Tensor | None = None,
    no_slip: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Wall pressure and viscous velocity by Adami extrapolation.

    Args:
        p, rho: (N,) fluid pressure [Pa] and density [kg/m^3]; v: (N, d) velocity [m/s].
        wp: the wall-fluid pairs; wall: (N,) bool; gravity: (d,) [m/s^2].
        v_wall, a_wall: (N, d) prescribed wall velocity / acceleration (default 0).
    Returns:
        p_new (N,): p with wall rows replaced; v_visc (N, d): v with wall rows replaced by the
        no-slip ghost velocity 2 v_wall - v~ (or v_wall for free slip, unused then).
    """
    n = p.shape[0]
    w = pairs.w_ij[wp.index]
    x_wf = pairs.x_ij[wp.index]
    S = scatter_sum(w, wp.i, n)
    psum = wall_sum(p, w, wp, n)
    g_rel = gravity if a_wall is None else gravity - a_wall
    rx = scatter_sum((rho[wp.j] * w)[:, None] * x_wf, wp.i, n)
    if g_rel.dim() == 1:
        hydro = rx @ g_rel
    else:
        hydro = (rx * g_rel).sum(-1)
    vw = torch.zeros_like(v) if v_wall is None else v_wall
    U = wall_sum(v, w, wp, n) if no_slip else None
    p_w, ghost = adami_values(S, psum + hydro, U, vw, no_slip=no_slip)
    p_new = torch.where(wall, p_w, p)
    v_visc = torch.where(wall[:, None], ghost, v)
    return p_new, v_visc


def adami_values(S, P, U, v_wall, *, no_slip: bool = True):
    """Wall pressure p_w = P / S and velocity (no slip: 2 v_wall - U / S; free slip: v_wall)
    from the per-wall sums S = sum_f W_wf, P = sum_f p_f W_wf + g . sum_f rho_f x_wf W_wf,
    U = sum_f v_f W_wf (rows without fluid neighbours: p_w = 0, v_wall). Shared by
    :func:`extrapolate_wall` and the fused kernels (``torchsph.fused.wall_sums``)."""
    has = S > 0
    Ss = torch.where(has, S, torch.ones_like(S))
    p_w = torch.where(has, P / Ss, torch.zeros_like(S))
    if not no_slip:
        return p_w, v_wall
    return p_w, torch.where(has[:, None], 2.0 * v_wall - U / Ss[:, None], v_wall)


def wall_sum(f: torch.Tensor, w: torch.Tensor, wp: WallPairs, n: int) -> torch.Tensor:
    """sum_f f_f W_wf onto the wall rows, (N,) or (N, d) like ``f``; w (Q,) the kernel values
    W_wf of the wall pairs (``pairs.w_ij[wp.index]``), n the number of particles N."""
    return scatter_sum(f[wp.j] * (w if f.dim() == 1 else w[:, None]), wp.i, n)


def shepard_to_walls(
    f: torch.Tensor, pairs: Pairs, wp: WallPairs, n: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Shepard average of the fluid field f (N,) or (N, d) onto the walls,
    f_w = sum_f f_f W_wf / sum_f W_wf (Adami et al. 2012), and the mask (N,) of the wall
    rows with a fluid neighbour (rows without one: 0). Exact for a constant field."""
    w = pairs.w_ij[wp.index]
    S = scatter_sum(w, wp.i, n)
    fs = wall_sum(f, w, wp, n)
    Ss = torch.where(S > 0, S, torch.ones_like(S))
    return fs / (Ss if f.dim() == 1 else Ss[:, None]), S > 0


def mirrored_pressure_difference(f: torch.Tensor, pairs: Pairs, rho0: float) -> torch.Tensor:
    """Mirrored closure, pair-wise: p_j - p_i = rho0 f_j . (x_j - x_i) (P,) [Pa] for the
    acceleration f (N, d) [m/s^2] of the wall particle j (consistent Neumann condition
    n . grad p = rho0 n . f, NUMERICS §5.4); only the (fluid, wall) pairs use it."""
    return rho0 * dot(f[pairs.j], -pairs.x_ij)


def no_penetration_guard(
    u: torch.Tensor,
    kind: torch.Tensor,
    pairs: Pairs,
    V: torch.Tensor,
    d_min,
    *,
    v_wall: torch.Tensor | None = None,
    eps: float = 1e-30,
) -> torch.Tensor:
    """Kinematic no-penetration guard: a fluid particle closer than ``d_min`` [m] (a number
    or (N,)) to a wall particle loses the part of its velocity relative to the wall that
    points into the wall, u <- u - min(0, (u - u_w) . n) n, with the wall normal into the
    fluid n = -sum_w V_w gradW_iw / |.| and u_w = sum_w v_w W_iw / sum_w W_iw (v_wall None:
    resting walls). u (N, d) [m/s], V (N,) [m^d]; eps guards the two divisions."""
    n = u.shape[0]
    sel = torch.nonzero((kind == WALL)[pairs.j] & (kind[pairs.i] == FLUID)).flatten()
    i, j = pairs.i[sel], pairs.j[sel]
    gw = scatter_sum(V[j][:, None] * pairs.gradW_ij[sel], i, n)
    nrm = -gw / torch.linalg.vector_norm(gw, dim=-1, keepdim=True).clamp(min=eps)
    big = torch.full((n,), float("inf"), dtype=u.dtype, device=u.device)
    dmin = big.scatter_reduce(0, i, pairs.r_ij[sel], reduce="amin")
    if v_wall is not None:
        w = pairs.w_ij[sel]
        uw = (
            scatter_sum(v_wall[j] * w[:, None], i, n) / scatter_sum(w, i, n).clamp(min=eps)[:, None]
        )
    else:
        uw = torch.zeros_like(u)
    un = dot(u - uw, nrm)
    close = (dmin < d_min) & (kind == FLUID) & (un < 0)
    return torch.where(close[:, None], u - un[:, None] * nrm, u)
