"""The package's error types (a leaf module: every other module may import it).

- :class:`ConfigError`: a configuration key or value is invalid (exit code 2 at the CLI).
- :class:`SimulationError`: the run stopped (non-finite fields, particles outside the domain,
  solver failure; exit code 3).
- :class:`RunInterrupted`: SIGINT / SIGTERM stopped the run after saving its last step.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration key or value is invalid."""


class SimulationError(RuntimeError):
    """The run stopped: non-finite fields, particles outside the domain, solver failure."""


class RunInterrupted(SimulationError):
    """The run was interrupted (Ctrl-C / SIGINT / SIGTERM); the last completed step was saved."""
