"""Projection incompressible SPH (:class:`ISPH`): the scheme (:mod:`.scheme`), its pressure
Poisson equation (:mod:`.ppe`) and its settings (:mod:`.config`)."""

from __future__ import annotations

from ...linalg import make_solver
from .. import scene_defaults
from .config import CONFIG_KEYS, RENAMED_KEYS, cross_check
from .scheme import ISPH

__all__ = ["CONFIG_KEYS", "ISPH", "RENAMED_KEYS", "cross_check", "from_config"]


def from_config(cfg: dict, *, neighbours, scene, solver=None) -> ISPH:
    """ISPH from the validated scheme group (without ``name``) and the solver group."""
    kw = dict(cfg)
    scene_defaults(kw, scene, cond_max_free_surface=10.0)
    if kw.get("walls") is None:  # the consistent sets need wall pressures as a field
        kw["walls"] = "mirror" if kw.get("operators", "standard") == "standard" else "active"
    kw["u_floor"] = kw.get("u_floor", 0.0) * scene.u_ref
    return ISPH(
        neighbours=neighbours,
        solver=make_solver(solver),
        rho0=scene.rho0,
        gravity=scene.gravity,
        nu=scene.nu,
        dx=scene.dx,
        free_surface=scene.free_surface,
        u_ref=scene.u_ref,
        **kw,
    )
