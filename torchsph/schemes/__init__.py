"""Time-stepping schemes, looked up by name.

Each scheme module defines ``CONFIG_KEYS`` (the allowed keys of its ``conf/scheme/<name>.yaml``,
as :class:`torchsph.config.Key` checks) and ``from_config(cfg, *, neighbours, scene, solver)``
returning an ``nn.Module`` with ``step(state, dt)``, ``stable_dt(state)`` and
``initialise(state)``. ``cfg`` is the validated scheme group without ``name``; ``solver`` the
validated ``solver`` group (implicit schemes) or None. A module may also define
``cross_check(cfg: dict) -> None`` raising ConfigError for combinations it cannot run, and
``RENAMED_KEYS`` (old key -> new key) that the validator refuses naming the new key.
"""

from __future__ import annotations

from .registry import SCHEMES, available, scheme_module

__all__ = ["SCHEMES", "available", "scheme_module", "scene_defaults"]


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
