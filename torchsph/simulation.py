"""The stable import path of the simulation module (README's Python API):
``from torchsph.simulation import Simulation``. The code lives in :mod:`torchsph.run`."""

from __future__ import annotations

from .errors import ConfigError, RunInterrupted, SimulationError
from .run import DTYPES, RunInfo, RunPolicy, Simulation, make_scheme

__all__ = [
    "DTYPES",
    "ConfigError",
    "RunInfo",
    "RunInterrupted",
    "RunPolicy",
    "Simulation",
    "SimulationError",
    "make_scheme",
]
