"""Thermal convection at infinite Prandtl number: the Stokes limit of the VMS scheme
(no inertia, free-slip mirror walls, A11 = -div(eta (grad u + grad u^T)), tau in its
viscous form h_e^2 / (c1 eta) as rho/dt -> 0) with the heat equation of
:mod:`torchsph.physics.thermal`. Validated on Blankenbach et al. (1989), GJI 98:23-38.
"""

from __future__ import annotations

from .config import CONFIG_KEYS, cross_check, from_config
from .preconditioner import StokesPreconditioner
from .scheme import Stokes
from .system import StokesSystem, viscous_tau

__all__ = [
    "CONFIG_KEYS",
    "Stokes",
    "StokesPreconditioner",
    "StokesSystem",
    "cross_check",
    "from_config",
    "viscous_tau",
]
