"""Pair geometry and the one reduction helper (a leaf: every operator module imports it).

Notation (NUMERICS.md §1): x_ij = x_i - x_j, r_ij = |x_ij|, gradW_ij = W'(r_ij) x_ij / r_ij
(gradient with respect to x_i). :class:`Pairs` holds the per-step geometry of a neighbour
list, computed once per step and reused by every operator and Krylov iteration;
:func:`scatter_sum` is the single reduction (PyG's ``scatter``, JAX-SPH's ``segment_sum``).
"""

from __future__ import annotations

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
