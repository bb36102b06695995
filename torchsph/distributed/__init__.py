"""Distributed runs over ``torch.distributed`` (Gloo on CPU, NCCL on GPU).

- :mod:`.launch`: launcher detection from the environment (torchrun, mpirun/srun).
- :mod:`.comm`: process-group set-up (torchrun env rendezvous or mpi4py), collective helpers,
  :class:`DistributedReducer` for the Krylov solvers.
- :mod:`.domain`: :class:`Domain` (migration, halos, ``halo_update``, gather).
- :mod:`.decompose`: rank boxes on the search grid (recursive bisection, slabs), owners.
- :mod:`.packing`: per-particle tensors packed into message buffers, gather onto one rank.
- :mod:`.output`: :class:`GatheringWriter` (one HDF5 file written by rank 0).

One process never creates a process group: ``make_domain`` returns ``None`` and the simulation
takes its serial path unchanged.
"""

from .comm import DistributedReducer, init, is_distributed, rank, shutdown, world_size
from .domain import Domain, make_domain
from .launch import launcher
from .output import GatheringWriter

__all__ = [
    "Domain",
    "DistributedReducer",
    "GatheringWriter",
    "init",
    "is_distributed",
    "launcher",
    "make_domain",
    "rank",
    "shutdown",
    "world_size",
]
