"""Damping zone: velocity relaxation towards zero over a length at the end of a wave tank.

As DualSPHysics' damping zones (Altomare et al. 2017, Coastal Eng. 127:37): a scene lists a
:class:`DampingZone` in ``scene.info['step_hooks']`` (:mod:`torchsph.physics.motion`), so a
scene without one pays nothing.
"""

from __future__ import annotations

import torch

from ..state import FLUID


class DampingZone:
    """Velocity relaxation towards zero at the end of a wave tank (as DualSPHysics' damping
    zones): after each step the fluid velocity in the zone is scaled,
    v <- v max(0, 1 - dt beta xi^2), xi = clamp((x_axis - x_start) / (x_end - x_start), 0, 1),
    ``strength`` beta [1/s]. Units: x [m], dt [s]."""

    needs = frozenset()

    def __init__(self, *, x_start: float, x_end: float, axis: int = 0, strength: float = 10.0):
        if x_end == x_start:
            raise ValueError("damping zone: x_end must differ from x_start")
        self.x_start, self.x_end = float(x_start), float(x_end)
        self.axis, self.strength = int(axis), float(strength)

    def factor(self, x: torch.Tensor, dt: float) -> torch.Tensor:
        """The scale (N,) of the velocity at positions x (N, d) for a step dt."""
        xi = ((x[:, self.axis] - self.x_start) / (self.x_end - self.x_start)).clamp(0.0, 1.0)
        return (1.0 - dt * self.strength * xi * xi).clamp(min=0.0)

    def before_step(self, state, dt: float):
        return state

    def after_step(self, state, dt: float):
        f = torch.where(state.kind == FLUID, self.factor(state.x, dt), 1.0)
        return state.replace(v=state.v * f[:, None])
