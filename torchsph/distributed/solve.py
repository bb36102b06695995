"""Krylov solves over the local (owned + ghost) layout of a :class:`~.domain.Domain`.

A matrix assembled from the local pair list has exact rows for the owned particles (their
whole support is local) and truncated rows for the ghosts. The global operator is then

    (A x)_owned = A_local (halo(x))_owned,

with ``halo`` the ghost refresh of :meth:`Domain.halo_update`. The Krylov vectors live on the
local rows; dot products count owned rows only (:class:`~.comm.DistributedReducer`), the
ghost rows of every vector are don't-cares that the next operator application overwrites. So
a distributed CG with a pointwise preconditioner (Jacobi) takes the same iterates as the
serial one up to round-off, and a rank-local preconditioner applied to the owned rows
(``R M_local R^T``, block Jacobi over ranks: symmetric positive definite when ``M_local`` is)
keeps CG valid.

Connected components without a Dirichlet particle (a splash droplet) are global objects: a
component may cross ranks. :func:`floating_roots` finds them by local components plus halo
exchanges of (smallest global id, touches-Dirichlet) until nothing changes anywhere.
"""

from __future__ import annotations

import torch

from ..linalg.krylov import Preconditioner


class HaloOperator:
    """``x -> A.apply(halo(x))`` for a matrix over the unknowns ``rows`` of the local layout.

    Args:
        A: operator with ``apply``, ``diagonal``, ``shape``, ``dtype``, ``device`` (e.g. a
            :class:`~torchsph.linalg.ParticleLaplacian`).
        domain: the :class:`~.domain.Domain`.
        rows: (n,) local particle row of each unknown (``A.index``), or None (all rows).
        shift: optional (volume, c) with ``x -> volume x + c A x`` (an implicit viscous matrix).
    """

    def __init__(self, A, domain, rows=None, volume=None, c: float = 1.0):
        self.A, self.domain, self.rows = A, domain, rows
        self.volume, self.c = volume, float(c)
        self.shape = getattr(A, "shape", None)
        self.dtype = getattr(A, "dtype", None)
        self.device = getattr(A, "device", None)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        xh = self.domain.halo_update(x, self.rows)
        y = self.A.apply(xh)
        return y if self.volume is None else self.volume * xh + self.c * y

    apply = __call__

    def diagonal(self) -> torch.Tensor:
        d = self.A.diagonal()
        return d if self.volume is None else self.volume + self.c * d

    def to_csr(self):
        raise NotImplementedError("HaloOperator: no assembled global matrix on one rank")


class OwnedPreconditioner(Preconditioner):
    """``r -> mask * M(mask * r)``: a rank-local preconditioner restricted to owned rows."""

    def __init__(self, M, owned: torch.Tensor):
        self.M, self.owned = M, owned
        self.setup_seconds = getattr(M, "setup_seconds", 0.0)

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        w = self.owned.to(r.dtype)
        w = w if r.dim() == 1 else w.reshape(-1, *([1] * (r.dim() - 1)))
        return w * self.M(w * r)

    def info(self) -> dict:
        return {"kind": "owned-block", "local": self.M.info() if hasattr(self.M, "info") else {}}


def floating_roots(domain, lab, touch, rows, ids, max_rounds: int = 1000) -> torch.Tensor:
    """Unknowns to pin: the smallest-id particle of every *global* component without Dirichlet.

    Args:
        domain: the :class:`~.domain.Domain` (None: one process, local components).
        lab: (n,) local component label (a representative unknown) of each unknown.
        touch: (n,) bool, unknown couples to a Dirichlet particle.
        rows: (n,) local particle row of each unknown.
        ids: (N_local,) global particle ids.
    Returns:
        (n,) bool over the unknowns (the same particle is pinned on its owner and as a ghost):
        the choice depends on the ids only, so every rank count pins the same particles.
    """
    n = int(lab.numel())
    gid = ids[rows].to(torch.float64)  # exact below 2**53
    t = touch.to(torch.float64)
    for _ in range(1 if domain is None else max_rounds):
        cmin = torch.full((n,), float("inf"), dtype=torch.float64, device=gid.device)
        cmin = cmin.scatter_reduce(0, lab, gid, reduce="amin")
        cmax = torch.zeros(n, dtype=torch.float64, device=gid.device)
        cmax = cmax.scatter_reduce(0, lab, t, reduce="amax")
        g2, t2 = cmin[lab], cmax[lab]
        if domain is None:  # one process: the local components are the components
            gid, t = g2, t2
            break
        h = domain.halo_update(torch.stack([g2, t2], dim=1), rows)
        g3, t3 = torch.minimum(g2, h[:, 0]), torch.maximum(t2, h[:, 1])
        changed = ((g3 != gid) | (t3 != t)).any().to(torch.float64).reshape(1)
        gid, t = g3, t3
        if float(domain.allreduce(changed, "max")[0]) == 0.0:
            break
    else:
        raise RuntimeError(f"floating_roots: no fixed point after {max_rounds} rounds")
    return (t == 0) & (ids[rows].to(torch.float64) == gid)
