"""Solid walls as dummy particles (Adami, Hu & Adams 2012, J. Comput. Phys. 231:7057).

Wall particles fill the kernel support outside the fluid. Each step their pressure and
velocity are extrapolated from the fluid:

    p_w = [sum_f p_f W_wf + (g - a_w) . sum_f rho_f x_wf W_wf] / sum_f W_wf
    v~_w = sum_f v_f W_wf / sum_f W_wf,   no-slip: v_w = 2 v_wall - v~_w

(x_wf = x_w - x_f; a_w the wall acceleration). Free slip drops the walls from the viscous
sum. The wall density follows from the equation of state, rho_w = EOS^-1(p_w).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .pairs import Pairs, scatter_sum


@dataclass
class WallPairs:
    """Pairs (wall i, fluid j) of a pair list, extracted once per neighbour rebuild.

    Attributes: index (Q,) positions into the full pair arrays; i, j (Q,) wall / fluid ids.
    """

    index: torch.Tensor
    i: torch.Tensor
    j: torch.Tensor

    @staticmethod
    def from_pairs(pairs: Pairs, wall: torch.Tensor, fluid: torch.Tensor) -> WallPairs:
        sel = torch.nonzero(wall[pairs.i] & fluid[pairs.j]).flatten()
        return WallPairs(index=sel, i=pairs.i[sel], j=pairs.j[sel])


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
    psum = scatter_sum(p[wp.j] * w, wp.i, n)
    g_rel = gravity if a_wall is None else gravity - a_wall
    rx = scatter_sum((rho[wp.j] * w)[:, None] * x_wf, wp.i, n)
    if g_rel.dim() == 1:
        hydro = rx @ g_rel
    else:
        hydro = (rx * g_rel).sum(-1)
    vw = torch.zeros_like(v) if v_wall is None else v_wall
    U = scatter_sum(v[wp.j] * w[:, None], wp.i, n) if no_slip else None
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
