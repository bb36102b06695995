"""The ``scheme=vms`` config group: its keys, the renamed ones, cross checks, the builder."""

from __future__ import annotations

from ...config.keys import ConfigError, has_free_surface
from .. import scene_defaults
from .keys import CONFIG_KEYS, RENAMED_KEYS
from .scheme import VMS
from .settings import resolve_walls

__all__ = ["CONFIG_KEYS", "RENAMED_KEYS", "cross_check", "from_config"]


def cross_check(cfg: dict) -> None:
    """Combinations the scheme cannot run (raises ConfigError)."""
    sol = cfg.get("solver") or {}
    if sol.get("method") not in (None, "cg", "gmres", "bicgstab"):
        raise ConfigError(f"solver.method = {sol.get('method')!r}: vms runs gmres or bicgstab")
    if cfg["scheme"]["velocity_block"] == "multigrid" and sol.get("preconditioner") == "none":
        raise ConfigError(
            "scheme.velocity_block = multigrid needs solver.preconditioner = multigrid or jacobi"
        )
    ops = cfg["scheme"].get("operators", "standard")
    if ops != "standard" and not cfg["scheme"].get("no_slip", True):
        raise ConfigError(
            f"scheme.operators = {ops} with scheme.no_slip = false: the consistent viscous "
            "Laplacian needs the no-slip ghost velocities; use operators=standard"
        )
    sch = cfg["scheme"]
    for key in ("compile", "block_table"):
        if sch.get(key) and ops != "standard":
            raise ConfigError(
                f"scheme.{key} = true with scheme.operators = {ops}: the block operator on the "
                "padded table covers the standard operators only"
            )
    try:
        resolve_walls(sch.get("walls"), sch.get("pairing", "consistent"), ops)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    _ = has_free_surface(cfg["scene"])


def from_config(cfg: dict, *, neighbours, scene, solver=None) -> VMS:
    """VMS from the validated scheme group (without ``name``) and the solver group."""
    kw = dict(cfg)
    kw["u_floor"] = kw.pop("u_floor") * scene.u_ref
    kw["u_ref"] = scene.u_ref
    scene_defaults(kw, scene)
    if kw.get("shifting_walls") is None:
        kw["shifting_walls"] = "tangential" if scene.disordering else "free"
    return VMS.from_keywords(
        neighbours=neighbours,
        rho0=scene.rho0,
        nu=scene.nu,
        gravity=scene.gravity,
        free_surface=scene.free_surface,
        solver=solver,
        **kw,
    )
