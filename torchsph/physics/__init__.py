"""Physics rules written once and shared by the schemes: walls (Adami and mirrored closures,
Shepard extrapolation, the no-penetration guard), free surface (detection, normal, surface
value, air ghosts) and particle shifting. Functions take tensors and return new tensors."""

from . import free_surface, shifting, walls

__all__ = ["free_surface", "shifting", "walls"]
