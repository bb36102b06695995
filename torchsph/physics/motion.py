"""Prescribed wall motion x_w(t) (piston and flap wave makers) as per-step scene hooks.

A scene that moves walls lists a :class:`PrescribedMotion` in ``scene.info['step_hooks']``
and carries, per particle, ``extra['x_wall0']`` (N, d) [m] (the rest positions of the moving
walls) and ``extra['moving']`` (N,) (1.0 on the moving wall rows, else 0), plus ``v_wall`` and
``a_wall`` (N, d). The simulation calls, around every scheme step of any scheme whose contract
reads ``v_wall`` (:func:`check_hooks`):

- ``before_step(state, dt)``: the moving rows get the step's mean velocity
  v_wall = (x_w(t + dt) - x_w(t)) / dt (a scheme that drifts walls with their velocity, e.g.
  the kick-drift-kick of WCSPH, lands them on the law) and a_wall = x_w''(t + dt/2);
- ``after_step(state, dt)``: the moving rows are put on the law, x = x_w(t_{n+1}) (schemes
  that keep walls in place during a step, ISPH, move them here).

The wall velocity enters the Adami closure and the no-slip ghost velocity
(:mod:`torchsph.physics.walls`). Laws: :mod:`torchsph.physics.wavemaker`.

Piston: x_w = x0 + X(t) e_axis. Flap hinged at ``hinge`` (d,) [m]: rotation in the
(axis, vertical) plane by theta(t) = atan(X(t) / l), l the hinge's depth below the still-water
level (``lever``), so that the flap moves X(t) at that level.
"""

from __future__ import annotations

import math

import torch

from ..errors import ConfigError

MOTION_FIELDS = ("x_wall0", "moving", "v_wall", "a_wall")


def moving_wall_extras(x: torch.Tensor, moving: torch.Tensor) -> dict[str, torch.Tensor]:
    """The per-particle fields a scene with moving walls adds to ``state.extra``:
    x (N, d) positions, moving (N,) bool mask of the moving wall rows."""
    z = torch.zeros_like(x)
    return {
        "x_wall0": torch.where(moving[:, None], x, z),
        "moving": moving.to(x.dtype),
        "v_wall": z.clone(),
        "a_wall": z.clone(),
    }


class PrescribedMotion:
    """Rigid motion of the rows with ``extra['moving'] > 0`` by ``law`` (an object with
    ``position``, ``velocity``, ``acceleration`` of t, as :mod:`~torchsph.physics.wavemaker`).

    Args:
        law: the paddle law X(t) [m]. axis: the direction of motion (piston) or of the
            flap's sweep. kind: 'piston' | 'flap'. hinge: (d,) flap hinge point [m].
        lever: the hinge's distance below the still-water level [m] (flap).
    """

    needs = frozenset({"v_wall"})

    def __init__(self, law, *, axis: int = 0, kind: str = "piston", hinge=None, lever=None):
        if kind not in ("piston", "flap"):
            raise ValueError(f"motion kind = {kind!r}: allowed 'piston', 'flap'")
        if kind == "flap" and (hinge is None or not lever):
            raise ValueError("motion kind = 'flap' needs a hinge point and a lever > 0")
        self.law, self.axis, self.kind = law, int(axis), kind
        self.hinge = None if hinge is None else [float(h) for h in hinge]
        self.lever = None if lever is None else float(lever)

    def positions(self, x0: torch.Tensor, t: float) -> torch.Tensor:
        """x_w(t) (M, d) of the rest positions x0 (M, d)."""
        X = self.law.position(t)
        if self.kind == "piston":
            out = x0.clone()
            out[:, self.axis] += X
            return out
        th = math.atan2(X, self.lever)
        c, s = math.cos(th), math.sin(th)
        h = x0.new_tensor(self.hinge)
        r = x0 - h
        out = x0.clone()
        a, z = self.axis, x0.shape[1] - 1
        out[:, a] = h[a] + c * r[:, a] + s * r[:, z]
        out[:, z] = h[z] - s * r[:, a] + c * r[:, z]
        return out

    def before_step(self, state, dt: float):
        """v_wall = (x_w(t + dt) - x_w(t)) / dt, a_wall = x_w''(t + dt/2) on the moving rows."""
        mv = state.extra["moving"] > 0
        x0 = state.extra["x_wall0"]
        t = state.t
        x_now, x_next = self.positions(x0, t), self.positions(x0, t + dt)
        vw = (x_next - x_now) / dt
        if self.kind == "piston":
            aw = torch.zeros_like(x0)
            aw[:, self.axis] = self.law.acceleration(t + 0.5 * dt)
        else:  # second difference of the rotation over the step
            h = 0.5 * dt
            aw = (x_next - 2 * self.positions(x0, t + h) + x_now) / (h * h)
        m = mv[:, None]
        return state.with_extra(
            v_wall=torch.where(m, vw, state.extra["v_wall"]),
            a_wall=torch.where(m, aw, state.extra["a_wall"]),
        ).replace(v=torch.where(m, vw, state.v))

    def after_step(self, state, dt: float):
        """The moving rows at x_w(t_{n+1}) (state.t is already t_{n+1})."""
        mv = (state.extra["moving"] > 0)[:, None]
        x = torch.where(mv, self.positions(state.extra["x_wall0"], state.t), state.x)
        return state.replace(x=x)


class StepHooks:
    """The scene's per-step hooks in order (``before_step`` in order, ``after_step`` in
    order); a scheme step between them. Holds no particle data."""

    def __init__(self, hooks):
        self.hooks = list(hooks)

    def __bool__(self) -> bool:
        return bool(self.hooks)

    def step(self, state, dt: float, scheme_step):
        for h in self.hooks:
            state = h.before_step(state, dt)
        state = scheme_step(state, dt)
        for h in self.hooks:
            state = h.after_step(state, dt)
        return state


def check_hooks(scene, contract, *, distributed: bool) -> StepHooks:
    """The scene's ``info['step_hooks']`` as :class:`StepHooks`, after checking that the
    scheme's contract reads what each hook writes (``hook.needs``) and that the run is serial;
    a ConfigError naming the scene, the scheme and what is allowed otherwise."""
    hooks = list(scene.info.get("step_hooks") or [])
    for h in hooks:
        missing = set(getattr(h, "needs", ())) - set(contract.reads)
        if missing:
            raise ConfigError(
                f"scene {scene.name}: its {type(h).__name__} writes {sorted(missing)}, which "
                f"scheme {contract.name} does not read; use a scheme whose contract reads them"
            )
    if hooks and distributed:
        raise ConfigError(
            f"scene {scene.name}: moving walls and damping zones run on one process only "
            "(launch without torchrun / with one rank)"
        )
    return StepHooks(hooks)
