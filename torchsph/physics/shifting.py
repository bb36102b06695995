"""Particle shifting for the incompressible schemes (Lind et al. 2012; Sun et al. 2017).

    dr_i = -A h |u|max dt grad C_i,   grad C_i = sum_j V_j [1 + 0.2 (W_ij / W(dx))^4] gradW_ij,

with |u|max the largest fluid speed now (so a fluid at rest is not shifted by the truncated
support at its surface), only the tangential part kept on free-surface particles (Lind et al.
2012), and |dr_i| <= cap dx: a truncated support (a surface corner next to a wall) can give
|grad C| >> 1/h and would otherwise shift a particle through the wall. Next to walls the
part of dr_i that points into the wall (along n_w = sum_walls V_w gradW_iw / |...|) is removed:
shifting only moves particles along or away from a wall (given ``wall_pairs``; VMS uses it
in disordering scenes, ``scheme.shifting_walls``; ISPH never: the measured runs behind that
choice are in docs/history/isph.md).
"""

from __future__ import annotations

import torch

from ..pairs import Pairs, WallPairs, dot, scatter_sum
from ..state import FLUID


def fluid_speed_max(state, domain=None) -> torch.Tensor:
    """|u|max over the fluid particles (0-d tensor), over all ranks when ``domain`` is given."""
    s = torch.where(state.kind == FLUID, torch.linalg.vector_norm(state.v, dim=-1), 0.0)
    m = s.amax() if s.numel() else s.new_zeros(())
    return m if domain is None else domain.allreduce(m.reshape(1), "max")[0]


def shift_displacement(
    *,
    A: float,
    state,
    pairs: Pairs,
    V: torch.Tensor,
    kernel,
    dx: float,
    dt: float,
    surface: torch.Tensor | None = None,
    normal: torch.Tensor | None = None,
    cap: float = 0.1,
    wall_pairs: WallPairs | None = None,
    u_max: torch.Tensor | None = None,
) -> torch.Tensor:
    """Shifting displacement (N, d) [m] of the fluid particles (zero on walls).

    Args: A shifting coefficient; state (x, v, kind); pairs; V (N,) volumes [m^3];
    kernel (``w``, ``h``); dx spacing [m]; dt [s]; surface (N,) bool and normal (N, d) outward
    unit normals (or None: no free surface); cap: largest |dr| per step in units of dx;
    wall_pairs: the (wall, fluid) pairs of the list: drop the part of dr that points into a
    wall (None: keep it); u_max: |u|max when it is known globally (None: over ``state``).
    """
    fluid = state.kind == FLUID
    w_dx = kernel.w(torch.as_tensor(dx, dtype=V.dtype, device=V.device))
    f = 1.0 + 0.2 * (pairs.w_ij / w_dx) ** 4
    gradC = pairs.sum_i((f * V[pairs.j])[:, None] * pairs.gradW_ij)
    if u_max is None:
        u_max = fluid_speed_max(state)
    dr = -A * kernel.h * u_max * dt * gradC
    if surface is not None:
        dr_t = dr - dot(dr, normal)[:, None] * normal
        dr = torch.where(surface[:, None], dr_t, dr)
    if wall_pairs is not None:  # g_w,f = sum_w V_w gradW_fw = -sum_w V_w gradW_wf
        wp = wall_pairs
        g_w = scatter_sum(-V[wp.i][:, None] * pairs.gradW_ij[wp.index], wp.j, state.n)
        n_w = g_w / torch.linalg.vector_norm(g_w, dim=-1, keepdim=True).clamp(min=1e-300)
        dr = dr - dot(dr, n_w).clamp(min=0.0)[:, None] * n_w
    lim = cap * dx
    mag = torch.linalg.vector_norm(dr, dim=-1, keepdim=True)
    dr = dr * (lim / mag.clamp(min=lim))
    return torch.where(fluid[:, None], dr, torch.zeros_like(dr))
