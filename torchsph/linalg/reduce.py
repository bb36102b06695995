"""Reductions (dot products, norms) for the Krylov solvers, behind one helper.

Every inner product a Krylov method takes goes through a :class:`Reducer`, so that a
distributed run can make them global by overriding one method (:meth:`Reducer.allreduce`,
e.g. with ``torch.distributed.all_reduce``) while the solvers stay unchanged. The local
reducer is the single-process default.

All results stay on the device as 0-d (or 1-d) tensors; :meth:`Reducer.host` is the one
place a solver copies scalars to the host (one synchronisation for a whole batch).
"""

from __future__ import annotations

import torch


class Reducer:
    """Local (single-process) reductions over all entries of a tensor.

    Tensors of any shape are treated as flat vectors: ``dot(a, b) = sum(a * b)``.
    Subclasses for distributed runs override :meth:`allreduce` only (sum over ranks of a
    small tensor of partial sums); every other method routes through it.
    """

    def allreduce(self, t: torch.Tensor) -> torch.Tensor:
        """Sum of ``t`` over all ranks (identity for one process)."""
        return t

    # ------------------------------------------------------------------ local kernels
    @staticmethod
    def _local_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.dot(a.reshape(-1), b.reshape(-1))

    # ------------------------------------------------------------------ public API
    def dot(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """<a, b> over all entries (0-d tensor on the device)."""
        return self.allreduce(self._local_dot(a, b))

    def norm(self, a: torch.Tensor) -> torch.Tensor:
        """Euclidean norm ||a|| over all entries (0-d tensor)."""
        return torch.sqrt(self.dot(a, a))

    def dots(self, pairs) -> torch.Tensor:
        """Several inner products with one reduction: [(a1, b1), (a2, b2), ...] -> (k,)."""
        return self.allreduce(torch.stack([self._local_dot(a, b) for a, b in pairs]))

    def inner(self, V: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Batched inner products V @ w for a basis V (m, n) and a vector w (n,) -> (m,)."""
        return self.allreduce(V @ w)

    def host(self, *tensors: torch.Tensor) -> list[float]:
        """Copy small tensors (0-d or 1-d) to the host as one flat list of python floats.

        One device synchronisation for the whole batch.
        """
        if not tensors:
            return []
        return torch.cat([t.reshape(-1).to(torch.float64) for t in tensors]).tolist()


LOCAL = Reducer()


def as_reducer(reducer: Reducer | None) -> Reducer:
    """``reducer`` or the local default."""
    return LOCAL if reducer is None else reducer
