"""The ``scheme=vms`` config group: its keys, the renamed ones, cross checks, the builder."""

from __future__ import annotations

from ...config.keys import NONNEG, POS, ConfigError, boolean, has_free_surface, number, string
from ...consistent import OPERATOR_SETS
from .. import scene_defaults
from .scheme import VMS
from .settings import resolve_walls

__all__ = ["CONFIG_KEYS", "RENAMED_KEYS", "cross_check", "from_config"]

# one spelling per setting across schemes (ISPH's names); config/validate refuses the old ones
RENAMED_KEYS = {
    "fs_method": "surface_method",
    "fs_threshold": "surface_threshold",
    "fs_offset": "surface_offset",
    "correction": "kernel_correction",
    "alpha": "density_relaxation",
}

CONFIG_KEYS = {
    "name": string({"vms"}),
    "tau_dyn": number(*POS),
    "c1": number(*NONNEG),
    "c2": number(*NONNEG),
    "h_e": number(*POS, nullable=True),
    "dt": number(*POS, nullable=True),
    "cfl": number(lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "force_factor": number(*POS),
    "dt_max": number(*POS, nullable=True),
    "u_floor": number(*NONNEG),
    "kernel_correction": boolean(),
    "no_slip": boolean(),
    "surface_method": string({"divergence", "number_density"}),
    "surface_threshold": number(*POS, nullable=True),
    "surface_offset": number(lambda v: 0 <= v <= 1, "a number in [0, 1] (fraction of dx)"),
    "pairing": string({"adjoint", "consistent"}),
    "dry_walls": boolean(),
    "density_relaxation": number(lambda v: 0 <= v <= 1, "a number in [0, 1]"),
    "air_ghosts": boolean(),
    "oss": boolean(),
    "wall_guard": number(*NONNEG),
    "shifting_walls": string({"tangential", "free"}, nullable=True),
    "correction_cond_max": number(
        lambda v: v == 0 or v >= 1, "0 (off), a number >= 1, or null", nullable=True
    ),
    "time_integration": string({"euler", "midpoint"}),
    "operators": string(set(OPERATOR_SETS)),
    "shifting": number(
        lambda v: 0 <= v <= 5, "a number in [0, 5] or null (scene default)", nullable=True
    ),
    "velocity_block": string({"auto", "multigrid", "jacobi"}),
    "cahouet_chabard": boolean(),
    "walls": string({"adami", "mirror"}, nullable=True),
    "surface_extrapolation": string({"gravity", "lagged"}),
    "anchor_radius": number(
        lambda v: 0.5 <= v <= 1, "a number in [0.5, 1] (fraction of the support)"
    ),
}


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
