"""Running a simulation: the module that steps a state, the run policy and the run loop.

- :mod:`.simulation`: :class:`Simulation`, the ``torch.nn.Module`` that steps a
  :class:`~torchsph.state.ParticleState` with a scheme (``from_config``, ``forward``,
  ``stable_dt``, diagnostics, checkpoint payload and restore);
- :mod:`.policy`: :class:`RunPolicy` (failure retries, removal limits, probe interval);
- :mod:`.loop`: the run loop (output schedule, signals, progress, retries, failure and
  interrupt checkpoints) and :class:`RunInfo`;
- :mod:`.removal`: removal of lost particles and spray, the state check.
"""

from __future__ import annotations

from .loop import RunInfo, Schedule
from .policy import RunPolicy
from .removal import Removed
from .simulation import DTYPES, Simulation, make_scheme, make_search

__all__ = [
    "DTYPES",
    "Removed",
    "RunInfo",
    "RunPolicy",
    "Schedule",
    "Simulation",
    "make_scheme",
    "make_search",
]
