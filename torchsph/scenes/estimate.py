"""The particle count of a scene at spacing dx, estimated before it is built.

Any builder, by coarse builds (the kernel support scaled with the spacing): at spacings c, 2c
and 4c (c a power-of-two multiple of dx, see :func:`estimate_count`) the counts fix the bulk
(fluid, ~ volume / dx^dim), the wall layers (~ area / dx^(dim-1), a fixed number of layers
since the support is a fixed multiple of dx) and the edges (~ dx^(2-dim)). Lengths snapped to
multiples of the coarse spacing make it approximate: the 2D scenes within 10 %, the 3D tank
within 25 % (a 0.3 m cube at dx = 1e-5: 3.27e13 against 2.7e13 of fluid alone).
"""

from __future__ import annotations

import warnings

import torch

from .builders import build_scene

MIN_COARSE = {1: 100, 2: 4_000, 3: 100_000}  # particles in the finest build, per dim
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


def estimate_count(
    name: str, *, dx: float, support: float, min_coarse: int | None = None, **kwargs
) -> float | None:
    """Estimated particle count of scene ``name`` at ``dx`` [m] with kernel support ``support``
    [m] and the scene's other keywords (``min_coarse``: ``MIN_COARSE`` for its dim unless
    given); None when the scene is small (no resolved coarse build
    of ``MIN_COARSE`` particles at c >= 8 dx: building it is then cheap).

    Halving c from dx 2**MAX_HALVINGS, the first build at c with N(c) >= ``MIN_COARSE`` that
    grows like a resolved geometry, N(c) / N(2c) >= 0.75 x 2^(dim-1) (a spacing coarser than
    the scene gives a clamped lattice whose count hardly grows), and N(2c), N(4c) fix
    N = a s^dim + b s^(dim-1) + e s^(dim-2), s = c / spacing (bulk, walls, edges)."""
    dim = int(kwargs.get("dim", 2))
    least = min_coarse or MIN_COARSE.get(dim, 100_000)
    ratio = support / dx
    q, seen = 2.0**MAX_HALVINGS, []  # (q, N) of the coarser builds
    while q >= 8.0:
        n_q = _count(name, dx * q, ratio * dx * q, kwargs)
        prev = seen[-1][1] if seen else None
        grows = n_q is not None and bool(prev) and n_q >= 0.75 * 2 ** (dim - 1) * prev
        if grows and n_q >= least and len(seen) >= 2 and seen[-2][1]:
            return _fit([(q, n_q), seen[-1], seen[-2]], dim)
        seen.append((q, n_q))
        q /= 2.0
    return None


def _fit(points: list[tuple[float, int]], dim: int) -> float:
    """N at q = 1 from (q, N(q)) at three q: N = a x^dim + b x^(dim-1) + e x^(dim-2), x = 1/q;
    never below the finest count scaled with the wall term alone."""
    rows = [[(1 / q) ** (dim - k) for k in range(3)] for q, _ in points]
    coef = torch.linalg.solve(
        torch.tensor(rows, dtype=torch.float64),
        torch.tensor([float(n) for _, n in points], dtype=torch.float64),
    )
    q, n = points[0]
    return max(float(coef.sum()), n * q ** (dim - 1))
