"""Launch detection from environment variables only (no torch import), for the CLI."""

from __future__ import annotations

import os

MPI_RANK_VARS = ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK", "MV2_COMM_WORLD_RANK")
MPI_SIZE_VARS = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE")


def env_int(names, default=None):
    for n in names:
        v = os.environ.get(n)
        if v not in (None, ""):
            try:
                return int(v)
            except ValueError:
                pass
    return default


def launcher() -> str | None:
    """'torchrun', 'mpi' or None (a plain single process), from the environment."""
    if env_int(("WORLD_SIZE",), 1) > 1 and "MASTER_ADDR" in os.environ:
        return "torchrun"
    if env_int(MPI_SIZE_VARS, 1) > 1:
        return "mpi"
    if env_int(("SLURM_NTASKS",), 1) > 1 and "SLURM_PROCID" in os.environ:
        return "mpi"
    return None
