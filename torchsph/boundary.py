"""Moved to :mod:`torchsph.physics.walls`; this re-export serves the modules not yet moved
(neighbourhood.py, schemes/vms.py) and goes once they import the new path."""

from .physics.walls import WallPairs, adami_values, extrapolate_wall

__all__ = ["WallPairs", "adami_values", "extrapolate_wall"]
