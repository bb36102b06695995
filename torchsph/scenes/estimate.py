"""The particle count of a scene at spacing dx, estimated before it is built.

Any builder, by two coarse builds: at spacings c and c / 1.5 (c the finest power-of-two
multiple of dx whose build holds at least ``MIN_COARSE`` particles; the kernel support scaled
with the spacing) the counts fix N(dx) = a (c/dx)^dim + b (c/dx)^(dim-1), the bulk (fluid,
~ volume / dx^dim) and the wall layers (~ area / dx^(dim-1), a fixed number of layers since
the support is a fixed multiple of dx). Lengths snapped to multiples of the coarse spacing
make it approximate: within a few per cent for the box scenes at c / dx >= 8.
"""

from __future__ import annotations

import warnings

import torch

from .builders import build_scene

MIN_COARSE = 400  # particles in the coarser build
MAX_HALVINGS = 24  # c starts at dx * 2**MAX_HALVINGS


def _count(name: str, spacing: float, support: float, kwargs: dict) -> int | None:
    """Particles of scene ``name`` built at ``spacing`` (None: it cannot be built there)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = build_scene(
                name,
                support=support,
                device="cpu",
                dtype=torch.float32,
                **{**kwargs, "dx": spacing},
            )
    except Exception:  # noqa: BLE001 - too coarse for this geometry: try a finer spacing
        return None
    return int(scene.state.n)


def estimate_count(name: str, *, dx: float, support: float, **kwargs) -> float | None:
    """Estimated particle count of scene ``name`` at ``dx`` [m] with kernel support ``support``
    [m] and the scene's other keywords; None when the scene is small (its coarse builds never
    reach ``MIN_COARSE`` particles before dx: building it is then cheap)."""
    dim = int(kwargs.get("dim", 2))
    ratio = support / dx
    q = 2.0**MAX_HALVINGS
    while q > 4.0:  # at c / dx <= 4 the scene is small enough to build
        n_a = _count(name, dx * q, ratio * dx * q, kwargs)
        if n_a is not None and n_a >= MIN_COARSE:
            break
        q /= 2.0
    else:
        return None
    r = 1.5
    n_b = _count(name, dx * q / r, ratio * dx * q / r, kwargs)
    if n_b is None:
        return float(n_a) * q**dim
    a = (n_b - n_a * r ** (dim - 1)) / (r ** (dim - 1) * (r - 1.0))
    a = min(max(a, 0.0), float(n_a))
    b = n_a - a
    return a * q**dim + b * q ** (dim - 1)
