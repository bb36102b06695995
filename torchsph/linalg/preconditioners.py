"""Preconditioners of the Krylov solvers: the interface, identity and Jacobi (the multigrid
V-cycle is :class:`torchsph.linalg.multigrid.BackgroundCellMultigrid`)."""

from __future__ import annotations

import time

import torch


class Preconditioner:
    """Base class: ``__call__(r) -> z`` (a fixed linear map), ``setup_seconds``, ``info()``."""

    setup_seconds: float = 0.0
    symmetric: bool = True

    def __call__(self, r: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def info(self) -> dict:
        return {"type": type(self).__name__, "setup_seconds": self.setup_seconds}


class IdentityPreconditioner(Preconditioner):
    """z = r."""

    def __call__(self, r):
        return r


class JacobiPreconditioner(Preconditioner):
    """z = r / diag(A), from the operator's diagonal (no assembly).

    Args:
        diag: (n,) diagonal of A (rows of an (n, k) residual share it). Entries <= 0 or
            non-finite (rows without couplings) get z = 0 there, so the map stays SPD on
            the remaining unknowns.
    """

    def __init__(self, diag: torch.Tensor):
        t0 = time.perf_counter()
        ok = (diag > 0) & torch.isfinite(diag)
        safe = torch.where(ok, diag, torch.ones_like(diag))
        self.inv_diag = torch.where(ok, 1.0 / safe, torch.zeros_like(diag))
        self.n_bad = int((~ok).sum())
        self.setup_seconds = time.perf_counter() - t0

    def __call__(self, r):
        d = self.inv_diag
        if r.dim() > 1:
            d = d.reshape(-1, *([1] * (r.dim() - 1)))
        return d * r

    def info(self) -> dict:
        return {**super().info(), "zero_rows": self.n_bad}
