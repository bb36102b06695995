"""Schemes looked up by name: the module of each is imported only when it is asked for."""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

from ..errors import ConfigError

SCHEMES = {
    "wcsph": "torchsph.schemes.wcsph",  # explicit weakly compressible SPH
    "isph": "torchsph.schemes.isph",  # projection incompressible SPH
    "vms": "torchsph.schemes.vms",  # velocity-pressure monolithic implicit, VMS-stabilised
    "stokes": "torchsph.schemes.stokes",  # Stokes limit of vms + heat equation (convection)
}


def available() -> list[str]:
    """Scheme names whose module is present."""
    return [name for name, mod in SCHEMES.items() if importlib.util.find_spec(mod) is not None]


def scheme_module(name) -> ModuleType:
    """The module of scheme ``name``; ConfigError if the name is unknown."""
    if name not in SCHEMES or importlib.util.find_spec(SCHEMES[name]) is None:
        raise ConfigError(f"scheme.name = {name!r}: allowed {available()}")
    return importlib.import_module(SCHEMES[name])
