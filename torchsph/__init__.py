"""torchsph: incompressible SPH on PyTorch.

Explicit WCSPH, projection ISPH and a VMS-stabilised monolithic implicit scheme, with cell-list
neighbour search whose background cells double as a geometric multigrid preconditioner.
"""

__version__ = "0.1.0"

from .state import FLUID, WALL, ParticleState  # noqa: E402

__all__ = ["FLUID", "WALL", "ParticleState", "__version__"]


def __getattr__(name):
    """``torchsph.Simulation`` and ``torchsph.RunPolicy``, imported on first use (a plain
    ``import torchsph`` stays light: no scheme, config or I/O module)."""
    if name in ("Simulation", "RunPolicy"):
        from . import run

        return getattr(run, name)
    raise AttributeError(name)
