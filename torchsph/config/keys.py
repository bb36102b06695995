"""Configuration keys: one declaration per key (type, check, allowed text), and the group check.

A leaf of the config package: scheme modules declare their ``CONFIG_KEYS`` with these helpers,
and :func:`torchsph.config.validate.validate` checks a composed config against them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError

__all__ = [
    "NONNEG",
    "POS",
    "ConfigError",
    "Key",
    "boolean",
    "check_group",
    "has_free_surface",
    "integer",
    "number",
    "string",
    "FREE_SURFACE_SCENES",
]


@dataclass(frozen=True)
class Key:
    """One allowed key: its types, a check and the text saying what is allowed."""

    types: tuple
    check: Callable[[Any], bool] | None = None
    allowed: str = ""
    nullable: bool = False


def number(check=None, allowed="a number", nullable=False):
    return Key((int, float), check, allowed, nullable)


def integer(check=None, allowed="an integer", nullable=False):
    return Key((int,), check, allowed, nullable)


def boolean():
    return Key((bool,), None, "true or false")


def string(choices=None, nullable=False):
    if choices is None:
        return Key((str,), None, "a string", nullable)
    return Key((str,), lambda v: v in choices, f"one of {sorted(choices)}", nullable)


POS = (lambda v: v > 0, "a number > 0")
NONNEG = (lambda v: v >= 0, "a number >= 0")

FREE_SURFACE_SCENES = (
    "dam_break",
    "hydrostatic",
    "step_tank",
    "viscous_gravity_current",
    "solitary_runup",
    "wave_tank",
)


def has_free_surface(scene_cfg: Mapping) -> bool:
    """Whether the configured scene has a free surface (decided before the scene is built)."""
    return scene_cfg["name"] in FREE_SURFACE_SCENES


def check_group(group: str, cfg: Mapping, spec: Mapping[str, Key]) -> dict:
    out = {}
    for k in cfg:
        if k not in spec:
            raise ConfigError(f"{group}.{k}: unknown key; allowed keys are {sorted(spec)}")
    for k, key in spec.items():
        if k not in cfg:
            raise ConfigError(f"{group}.{k}: missing; expected {key.allowed}")
        v = cfg[k]
        if v is None:
            if not key.nullable:
                raise ConfigError(f"{group}.{k} = null: expected {key.allowed}")
            out[k] = None
            continue
        if isinstance(v, bool) and bool not in key.types:
            raise ConfigError(f"{group}.{k} = {v!r}: expected {key.allowed}")
        if not isinstance(v, key.types):
            raise ConfigError(f"{group}.{k} = {v!r} ({type(v).__name__}): expected {key.allowed}")
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{group}.{k} = {v!r}: expected a finite value ({key.allowed})")
        if key.check is not None and not key.check(v):
            raise ConfigError(f"{group}.{k} = {v!r}: expected {key.allowed}")
        out[k] = list(v) if isinstance(v, (list, tuple)) else v
    return out
