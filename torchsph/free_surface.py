"""Moved to :mod:`torchsph.physics.free_surface`; this re-export serves schemes/vms.py and goes
once it imports the new path."""

from .physics.free_surface import DEFAULT_THRESHOLD, METHODS, detect, outward_normal

__all__ = ["DEFAULT_THRESHOLD", "METHODS", "detect", "outward_normal"]
