"""Time-stepping schemes, looked up by name.

Each scheme module defines ``CONFIG_KEYS`` (the allowed keys of its ``conf/scheme/<name>.yaml``,
as :class:`torchsph.config.Key` checks) and ``from_config(cfg, *, neighbours, scene, solver)``
returning an ``nn.Module`` with ``step(state, dt)``, ``stable_dt(state)`` and
``initialise(state)``. ``cfg`` is the validated scheme group without ``name``; ``solver`` the
validated ``solver`` group (implicit schemes) or None. A module may also define
``cross_check(cfg: dict) -> None`` raising ConfigError for combinations it cannot run.
"""

from __future__ import annotations

import importlib
from types import ModuleType

SCHEMES = {
    "wcsph": "torchsph.schemes.wcsph",  # explicit weakly compressible SPH
    "isph": "torchsph.schemes.isph",  # projection incompressible SPH
    "vms": "torchsph.schemes.vms",  # velocity-pressure monolithic implicit, VMS-stabilised
}


def available() -> list[str]:
    """Scheme names whose module is present."""
    out = []
    for name, mod in SCHEMES.items():
        if importlib.util.find_spec(mod) is not None:
            out.append(name)
    return out


def scheme_module(name) -> ModuleType:
    """The module of scheme ``name``; ConfigError if the name is unknown."""
    from ..config import ConfigError

    if name not in SCHEMES or importlib.util.find_spec(SCHEMES[name]) is None:
        raise ConfigError(f"scheme.name = {name!r}: allowed {available()}")
    return importlib.import_module(SCHEMES[name])


def scene_defaults(kw: dict, scene, *, cond_max_free_surface: float = 0.0) -> dict:
    """Fill the implicit schemes' scene-dependent keys left null in ``kw`` (in place):

    - ``shifting``: 1 where the scene disorders the particles (``Scene.disordering``), else 0;
    - ``correction_cond_max``: 10 without a free surface; with one, ``cond_max_free_surface``
      (ISPH: 10, its late-stage dam-break splash fragments without the guard; VMS: 0, the
      determinant test only, as its runs were validated).
    """
    if kw.get("shifting") is None:
        kw["shifting"] = 1.0 if scene.disordering else 0.0
    if "correction_cond_max" in kw and kw["correction_cond_max"] is None:
        kw["correction_cond_max"] = cond_max_free_surface if scene.free_surface else 10.0
    return kw
