"""Restart checks: the config a checkpoint continues with, and the refusals of a restart that
contradicts the checkpoint's state.

A checkpoint stores the validated config of its run (``config``, YAML). ``restart=PATH`` takes
what the run simulates from it (the groups :data:`STATE_GROUPS`: scene, geometry, dx, dim,
scheme, solver, kernel, neighbour settings) and how it runs from the command line (runtime,
output). A key given on the command line on purpose (``scene.nu=0.02``) wins over the
checkpoint's; a group chosen on the command line (``scene=taylor_green``) keeps the
checkpoint's keys when it names the checkpoint's own choice. Contradictions of the stored
state (scene name, dx, dim, particle count) and per-rank failure checkpoints are refused with a
:class:`~torchsph.errors.ConfigError` (exit 2). On the command line a restart takes the
checkpoint's scene (:func:`with_restart_scene`) and, unless ``hydra.run.dir`` is given, its
folder (:func:`with_restart_dir`): the run continues in place, in its own HDF5 file.
"""

from __future__ import annotations

import copy
import re
from importlib.resources import files
from pathlib import Path

import torch
from omegaconf import OmegaConf

from ..errors import ConfigError

STATE_GROUPS = ("scene", "scheme", "solver", "kernel", "neighbours")
FIXED_SCENE_KEYS = ("dx", "dim")  # keys that fix the stored particles' layout
RANK_PART = re.compile(r"^(?P<stem>.+)\.failed\.rank(?P<rank>\d+)\.pt$")


def given_keys(overrides) -> tuple[set[str], set[str]]:
    """(groups chosen, dotted keys set) by Hydra command-line overrides such as
    ``scene=taylor_green``, ``scene.dx=0.02``, ``+scene.foo=1``, ``~scheme.dt``."""
    groups, keys = set(), set()
    for o in overrides or ():
        key = o.split("=", 1)[0].lstrip("+~").split("@", 1)[0]
        (keys if "." in key else groups).add(key)
    return groups, keys


def stored_config(payload: dict, path) -> dict | None:
    """The checkpoint's validated config (a dict), None for a checkpoint without one."""
    text = payload.get("config")
    if not text:
        return None
    try:
        cfg = OmegaConf.to_container(OmegaConf.create(text))
    except Exception as exc:  # noqa: BLE001 - any parse error of the stored text
        raise ConfigError(f"checkpoint {path}: its stored config does not parse: {exc}") from None
    return cfg if isinstance(cfg, dict) else None


def stored_scene(path) -> str | None:
    """The scene name in the checkpoint at ``path`` (tensors memory-mapped, not read), None
    where it cannot be told (the restart's own load then reports why)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        return str(stored_config(payload, path)["scene"]["name"])
    except Exception:  # noqa: BLE001 - any unreadable file: no name
        return None


def option_defaults(group: str, name) -> dict:
    """The keys of config option ``conf/<group>/<name>.yaml`` (empty when there is none): the
    defaults of keys added since a checkpoint was written."""
    if not isinstance(name, str):
        return {}
    path = files("torchsph.conf") / group / f"{name}.yaml"
    if not path.is_file():
        return {}
    return OmegaConf.to_container(OmegaConf.load(path))


def refuse_rank_part(path, payload: dict) -> None:
    """Refuse one rank's part of a distributed failure checkpoint (its own particles only)."""
    path = Path(path)
    m = RANK_PART.match(path.name)
    part = payload.get("part")
    if m is None and not part:
        return
    stem = m.group("stem") if m else path.stem.split(".failed")[0]
    whole = path.with_name(f"{stem}.pt")
    parts = sorted(p.name for p in path.parent.glob(f"{stem}.failed.rank*.pt"))
    rank = part["rank"] if part else int(m.group("rank"))
    world = f" of {part['world']}" if part else ""
    raise ConfigError(
        f"restart = {path}: rank {rank}{world}'s part of a distributed failure checkpoint "
        f"(that rank's particles only; the parts {parts} are not assembled); restart from "
        f"the last whole checkpoint, restart={whole}"
        + ("" if whole.exists() else f" (not in {path.parent}: use the run's checkpoint.pt)")
    )


def _check_choice(composed: dict, stored: dict, path, groups: set[str]) -> None:
    if "scene" in groups and composed["scene"].get("name") != stored["scene"].get("name"):
        raise ConfigError(
            f"scene = {composed['scene'].get('name')} contradicts the checkpoint {path}: its "
            f"scene is {stored['scene'].get('name')} (drop scene= to continue it)"
        )


def restart_config(composed: dict, payload: dict, path, overrides) -> dict:
    """The config of a restart from ``payload`` (loaded from ``path``): the checkpoint's
    :data:`STATE_GROUPS` with the command line's ``overrides`` on top, the command line's
    runtime and output. ``overrides=None`` (no command line known): ``composed`` as given,
    checked against the checkpoint. Raises ConfigError on a contradiction."""
    refuse_rank_part(path, payload)
    stored = stored_config(payload, path)
    if stored is None:
        return composed
    if overrides is None:  # every key given on purpose
        groups, keys = set(STATE_GROUPS), {f"scene.{k}" for k in composed.get("scene", {})}
    else:
        groups, keys = given_keys(overrides)
    if "experiment" in groups:  # a named complete set-up: all of it on purpose
        groups |= set(STATE_GROUPS)
        keys |= {f"{g}.{k}" for g in STATE_GROUPS for k in (composed.get(g) or {})}
    _check_choice(composed, stored, path, groups)
    out = copy.deepcopy(composed)
    for g in STATE_GROUPS:
        mine, theirs = composed.get(g), stored.get(g)
        if theirs is None or (g in groups and (mine or {}).get("name") != theirs.get("name")):
            continue  # another scheme/solver/kernel chosen on purpose: the command line's
        merged = {**option_defaults(g, theirs.get("name")), **copy.deepcopy(theirs)}
        for k in mine or {}:
            if f"{g}.{k}" in keys:
                merged[k] = mine[k]
        out[g] = merged
    for k in FIXED_SCENE_KEYS:
        new, old = out["scene"].get(k), stored["scene"].get(k)
        if old is not None and new != old:
            raise ConfigError(
                f"scene.{k} = {new} contradicts the checkpoint {path}: it holds particles at "
                f"scene.{k} = {old} (drop the override to continue it)"
            )
    return out


def check_particles(payload: dict, path, *, n_scene: int, dim: int) -> None:
    """Refuse a checkpoint whose particles do not belong to the scene built for the restart:
    its dimension, or its particle count plus those removed, differs from the scene's."""
    x = payload["state"]["x"]
    n_saved, d_saved = int(x.shape[0]), int(x.shape[-1])
    removed = int((payload.get("counters") or {}).get("n_lost", 0))
    if d_saved != dim:
        raise ConfigError(
            f"scene.dim = {dim} contradicts the checkpoint {path}: its particles are {d_saved}D"
        )
    if n_saved + removed != n_scene:
        raise ConfigError(
            f"the scene has {n_scene} particles, the checkpoint {path} {n_saved} (+ {removed} "
            "removed): the geometry differs from the checkpoint's (drop the geometry overrides)"
        )


def check_time(payload: dict, path, *, t_end: float) -> None:
    """Refuse a restart with nothing to do: the checkpoint at or past ``scene.t_end`` [s]."""
    t = float(payload["state"]["t"])
    if t >= t_end - 1e-12 * max(1.0, abs(t_end)):
        raise ConfigError(
            f"scene.t_end = {t_end:g}: the checkpoint {path} is at t = {t:.6g} s already, "
            "nothing to continue; give a later scene.t_end"
        )


# ---------------------------------------------------------------- the command line
def with_restart_scene(argv: list[str]) -> list[str]:
    """``argv`` with ``scene=<the checkpoint's scene>`` for a ``restart=`` that names no scene:
    the composed defaults and the run folder (``runs/<scene>/...``) are the checkpoint's."""
    restart = [a.split("=", 1)[1] for a in argv if a.lstrip("+").startswith("restart=")]
    if not restart or any(a.lstrip("+").startswith(("scene=", "experiment=")) for a in argv):
        return argv
    name = stored_scene(restart[-1])
    return argv if name is None else [*argv, f"scene={name}"]  # after any -m flag


def with_restart_dir(argv: list[str]) -> list[str]:
    """``argv`` with ``hydra.run.dir=<the checkpoint's folder>`` for a single run with
    ``restart=`` and no run folder given: the run continues in place, appending to its own
    HDF5 file (frames after the checkpoint's time replaced)."""
    restart = [a.split("=", 1)[1] for a in argv if a.lstrip("+").startswith("restart=")]
    if (
        not restart
        or restart[-1] in ("null", "")
        or any(a in ("-m", "--multirun") for a in argv)
        or any(a.lstrip("+").startswith("hydra.run.dir=") for a in argv)
    ):
        return argv
    folder = str(Path(restart[-1].strip("'\"")).parent)
    if not re.fullmatch(r"[\w./~-]+", folder):  # quoted for Hydra's override parser
        folder = "'" + folder.replace("\\", "\\\\").replace("'", "\\'") + "'"
    return [*argv, f"hydra.run.dir={folder}"]
