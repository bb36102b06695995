"""Scenes: geometry, materials and physics flags, and the initial particle state.

Each scene is a YAML file in ``conf/scene/`` plus a builder here. A builder takes keyword
arguments (the scene config minus ``name``), a device and a dtype, and returns a
:class:`Scene`. The scene declares which physics it needs (gravity, walls, viscosity, free
surface, periodic axes) so that schemes compose only those terms.
"""

from __future__ import annotations

from .base import Scene, lattice, wall_layers
from .builders import SCENES, build_scene

__all__ = ["SCENES", "Scene", "build_scene", "lattice", "wall_layers"]
