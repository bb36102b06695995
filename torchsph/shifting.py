"""Moved to :mod:`torchsph.physics.shifting`; this re-export serves schemes/vms.py and goes
once it imports the new path."""

from .physics.shifting import fluid_speed_max, shift_displacement

__all__ = ["fluid_speed_max", "shift_displacement"]
