"""Upper block-triangular preconditioner of the Stokes system (the VMS structure,
:class:`torchsph.schemes.vms.BlockPreconditioner`, in its rho/dt -> 0 limit).

P = [[A11^, A12], [0, S^]]: z_q = S^^-1 r_q, then z_u = A11^^-1 (r_u - A12 z_q).

Schur complement: A11 ~ -eta lap, so -D A11^-1 G ~ eta^-1 I and S = p_scale^2 (eta^-1 I +
(-L_tau)); S^ = its diagonal p_scale^2 (1/eta_i + sum_j |tau_ij a_ij|): the viscosity-scaled
pressure mass matrix plus the stabilisation, robust to viscosity contrast (Grinevich &
Olshanskii 2009, SISC 31:1569; the VMS Cahouet-Chabard inverse for beta -> 0, nu dt ->
infinity). A11^-1: one background-cell multigrid V-cycle per velocity component on
V (-L_eta) (:class:`~torchsph.linalg.ParticleLaplacian` with the pair viscosities; ghosts
odd for the component are Dirichlet with the coupling doubled for the mirrored value as
the VMS velocity block, even ones dropped), or Jacobi.
"""

from __future__ import annotations

import time

import torch

from ...linalg.multigrid import BackgroundCellMultigrid
from ...linalg.poisson import ParticleLaplacian
from ...operators import morris_weights
from .system import StokesSystem, csr_from_entries

__all__ = ["StokesPreconditioner"]


class StokesPreconditioner:
    """(module doc) Args: system; pairs, grid, x: the multigrid hierarchies (the neighbour
    list's cells, sorted positions); velocity: 'multigrid' | 'jacobi'; mg_options:
    :class:`BackgroundCellMultigrid` keyword arguments."""

    def __init__(
        self, system: StokesSystem, pairs, grid, x: torch.Tensor, *,
        velocity: str = "multigrid", mg_options: dict | None = None,
    ):  # fmt: skip
        t0 = time.perf_counter()
        s = self.s = system
        self.d = s.d
        self.velocity = velocity
        self.s_dinv = 1.0 / (s.p_scale**2 * (1.0 / s.eta_f + s.diag_tau))
        self.G = self._gradient_matrix()
        if velocity == "multigrid":
            self._velocity_multigrid(pairs, grid, x, dict(mg_options or {}))
        else:
            self.u_dinv = 1.0 / s.diag_u
        self.setup_seconds = time.perf_counter() - t0

    def _gradient_matrix(self):
        """A12 = G p_scale as CSR (n_f d x n_f), rows interleaved as X[:, :d]."""
        s, d = self.s, self.d
        R, C, W = [], [], []
        for a in range(d):
            r, c, v = s.ops.difference_entries(s.Vj_g[:, a], s.S_e)
            R.append(r * d + a)
            C.append(c)
            W.append(s.p_scale * v)
        return csr_from_entries(torch.cat(R), torch.cat(C), torch.cat(W), s.nf * d, s.nf)

    def _velocity_multigrid(self, pairs, grid, x, mg: dict) -> None:
        s, mm = self.s, self.s.mm
        fluid = mm.fluid
        V = s.V
        eta_pair = 2.0 * s.eta[pairs.i] * s.eta[pairs.j] / (s.eta[pairs.i] + s.eta[pairs.j])
        a = morris_weights(V, pairs) * s.ops.c_row.mean() * eta_pair
        self.Mu, self.u_index = [], []
        for k in range(self.d):
            odd = mm.flip[:, k] & ~fluid
            ak = torch.where(odd[pairs.j], 2.0 * a, a)
            lap = ParticleLaplacian(
                pairs.i, pairs.j, ak, V, dirichlet=odd, active=fluid | odd, isolated="pin"
            )
            self.Mu.append(BackgroundCellMultigrid(lap, grid, x, **mg))
            self.u_index.append(s.ops.pos[lap.index])
        self.u_vol = V[s.ops.fidx]

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        d, s = self.d, self.s
        ru, rq = r[:, :d], r[:, d]
        zq = s.project(self.s_dinv * rq)
        ru = ru - (self.G @ zq[:, None]).reshape(ru.shape)
        if self.velocity == "multigrid":
            cols = []
            for k in range(d):
                idx = self.u_index[k]
                z = torch.zeros_like(ru[:, k])
                cols.append(z.index_copy(0, idx, self.Mu[k](self.u_vol[idx] * ru[idx, k])))
            zu = torch.stack(cols, dim=1)
        else:
            zu = self.u_dinv[:, None] * ru
        return torch.cat([zu, zq[:, None]], dim=1)
