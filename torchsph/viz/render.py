"""Rasterising particles: a frame reduced to its picture plane and splatted into pixels.

A 3D frame is sliced (``|x_n - c| < thickness``) or projected along one axis (:class:`View`).
Particles are drawn by splatting into a pixel grid with numpy (weighted ``np.bincount`` splats
about one particle spacing wide, radius ``0.75 dx`` so a square lattice leaves no holes): no
per-particle Python loop, no artist per particle. Fluid pixels take the splat-weighted mean
value through the colour map; wall pixels are grey.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .source import VizError

__all__ = [
    "AXES",
    "MAX_SPLAT_PX",
    "WALL_RGBA",
    "View",
    "colour_extend",
    "colour_limits",
    "colour_range",
    "fluid_spacing",
    "frame_extent",
    "make_view",
    "particle_spacing",
    "rasterise",
    "reduce_view",
    "resolve_slice",
    "SIDE_NORMAL",
]

WALL_RGBA = (0.55, 0.55, 0.55, 1.0)
AXES = "xyz"
SIDE_NORMAL = "y"  # default normal of a 3D picture: a side view, gravity (z) up the picture
MAX_SPLAT_PX = 12.0  # particle spacing (raster px) above which the raster is coarsened


@dataclass
class View:
    """How a 3D frame is reduced to a plane (unused for 2D)."""

    normal: int = 1  # axis index normal to the picture plane (default y: a side view)
    project: bool = False  # project all particles instead of slicing
    center: float | None = None  # slice position along the normal (None: middle of fluid)
    thickness: float | None = None  # keep |x_n - center| < thickness (None: particle spacing)

    def plane_axes(self, dim: int) -> tuple[int, int]:
        if dim == 2:
            return 0, 1
        ax = [i for i in range(3) if i != self.normal]
        return ax[0], ax[1]


def _colrange(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column min and max (column by column: much faster than axis=0 for N x 2/3)."""
    lo = np.array([x[:, i].min() for i in range(x.shape[1])])
    hi = np.array([x[:, i].max() for i in range(x.shape[1])])
    return lo, hi


def particle_spacing(x: np.ndarray) -> float:
    """Estimate the particle spacing from particles per occupied cell (O(N))."""
    n, dim = x.shape
    if n < 2:
        return 1.0
    if n > 200_000:  # a uniform random subsample has spacing dx * (n / m)^(1/d)
        m = 200_000
        sub = x[np.random.default_rng(0).integers(0, n, m)]
        lo, hi = _colrange(x)
        d_live = int(np.count_nonzero(hi - lo > 1e-9 * (hi - lo).max())) or 1
        return particle_spacing(sub) * (m / n) ** (1.0 / d_live)
    lo, hi = _colrange(x)
    ext = np.maximum(hi - lo, 1e-12)
    live = ext > 1e-9 * ext.max()
    d = int(live.sum())
    if d == 0:
        return 1.0
    vol = float(np.prod(ext[live]))
    dx = (vol / n) ** (1.0 / d)  # upper bound: spacing if the particles filled the box
    h = 4.0 * dx
    for _ in range(4):
        cols = [np.floor((x[:, i] - lo[i]) / h).astype(np.int64) for i in np.flatnonzero(live)]
        dims = [int(c.max()) + 1 for c in cols]
        key = np.ravel_multi_index(cols, dims)
        if np.prod(dims) < 5e7:
            occ = np.bincount(key)
            occ = occ[occ > 0]
        else:
            occ = np.unique(key, return_counts=True)[1]
        # mean count of the full cells; partly filled cells on the free surface and at
        # the edges (below half the particle-weighted median count) would bias it low
        occ = np.sort(occ)
        cum = np.cumsum(occ)
        med = occ[np.searchsorted(cum, 0.5 * cum[-1])]
        per_cell = float(occ[occ >= 0.5 * med].mean())
        if per_cell < 2.0**d:  # cells too fine for a per-cell count; grow them
            h *= 2.0
            continue
        dx = h / per_cell ** (1.0 / d)
        h = 4.0 * dx
    return float(dx) if np.isfinite(dx) and dx > 0 else float(ext.max() / max(n, 1))


def resolve_slice(x, wall, dim: int, view: View, dx: float) -> View:
    """``view`` with its slice position and half-thickness filled in for a 3D slice: the
    middle of the fluid's extent along the normal [m] and one particle spacing ``dx`` [m]."""
    if dim != 3 or view.project:
        return view
    zn = x[:, view.normal]
    zsrc = zn[~wall] if (~wall).any() else zn
    c = view.center if view.center is not None else 0.5 * (zsrc.min() + zsrc.max())
    th = view.thickness if view.thickness is not None else dx
    return replace(view, center=float(c), thickness=float(th))


def reduce_view(x, wall, val, dim: int, view: View, dx: float):
    """Slice (``|x_n - c| < thickness``) or project a 3D frame onto its picture plane;
    returns the 2D coordinates, wall mask and values of the particles kept."""
    a, b = view.plane_axes(dim)
    if dim == 3 and not view.project:
        v = resolve_slice(x, wall, dim, view, dx)
        keep = np.abs(x[:, v.normal] - v.center) < v.thickness
        x, wall, val = x[keep], wall[keep], val[keep]
    return x[:, a], x[:, b], wall, val


def colour_limits(fieldname: str, vals: np.ndarray) -> tuple[float, float]:
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return 0.0, 1.0
    if fieldname == "id":
        lo, hi = float(vals.min()), float(vals.max())
    elif fieldname == "speed":
        lo, hi = 0.0, float(np.percentile(vals, 99.0))
    elif fieldname in ("vx", "vy", "vz"):
        m = float(np.percentile(np.abs(vals), 99.0))
        lo, hi = -m, m
    else:
        lo, hi = (float(q) for q in np.percentile(vals, [1.0, 99.0]))
    if not hi > lo:  # constant field
        pad = 0.5 * abs(hi) if hi != 0 else 1.0
        lo, hi = lo - pad, hi + pad
    return lo, hi


def _splat(ix, iy, offs, shape, val=None):
    """Sum of splat weights (and weight * value) per pixel, one bincount per batch of offsets.

    Batches keep the index arrays at a few million entries, so the cost is
    O(N * offsets + pixels) rather than O(offsets * pixels).
    """
    ny, nx = shape
    npix = nx * ny
    sw = np.zeros(npix)
    sv = np.zeros(npix) if val is not None else None
    n = ix.size
    if n == 0:
        return sw, sv
    batch = max(1, int(4_000_000 // n))
    for s in range(0, len(offs), batch):
        o = offs[s : s + batch]
        jx = (ix[None, :] + o[:, 0, None].astype(np.int64)).ravel()
        jy = (iy[None, :] + o[:, 1, None].astype(np.int64)).ravel()
        w = np.repeat(o[:, 2], n)
        ok = (jx >= 0) & (jx < nx) & (jy >= 0) & (jy < ny)
        idx = jy[ok] * nx + jx[ok]
        w = w[ok]
        sw += np.bincount(idx, weights=w, minlength=npix)
        if val is not None:
            sv += np.bincount(idx, weights=w * np.tile(val, len(o))[ok], minlength=npix)
    return sw, sv


def rasterise(px, py, wall, val, extent, shape, dx, project: bool, norm, cmap) -> np.ndarray:
    """Splat particles into an (ny, nx) RGBA image; weighted mean value per pixel."""
    x0, x1, y0, y1 = extent
    ny, nx = shape
    sx, sy = (x1 - x0) / nx, (y1 - y0) / ny
    ix = np.floor((px - x0) / sx).astype(np.int64)
    iy = np.floor((py - y0) / sy).astype(np.int64)
    # splat radius 0.75 particle spacings (> sqrt(2)/2) so a square lattice leaves no holes;
    # weights fall off with distance so the nearer particle wins where splats overlap
    dpx = dx / max(sx, sy)
    r = 0.75 * dpx + min(1.0, dpx / 8.0)  # + up to a pixel for the rounding to pixels
    ri = int(math.floor(r))
    offs = np.array(
        [
            (i, j, 1.0 - (i * i + j * j) / (r + 1.0) ** 2)
            for i in range(-ri, ri + 1)
            for j in range(-ri, ri + 1)
            if i * i + j * j <= max(r * r, 0.25)
        ]
    )
    fl = ~wall & np.isfinite(val)
    wf, wv = _splat(ix[fl], iy[fl], offs, shape, val[fl])
    ww, _ = _splat(ix[wall], iy[wall], offs, shape)
    rgba = np.zeros((nx * ny, 4), dtype=np.float32)
    has_f = wf > 0
    if has_f.any():
        rgba[has_f] = cmap(norm(wv[has_f] / wf[has_f]))
    is_wall = (ww > 0) & ~has_f if project else (ww > wf)
    rgba[is_wall] = WALL_RGBA
    return rgba.reshape(ny, nx, 4)


def frame_extent(px, py, dx) -> tuple[float, float, float, float]:
    """Picture extent (x0, x1, y0, y1) [m]: the particles' box padded by max(dx, 1 %)."""
    if px.size == 0:
        return 0.0, 1.0, 0.0, 1.0
    x0, x1, y0, y1 = px.min(), px.max(), py.min(), py.max()
    pad = max(dx, 0.01 * max(x1 - x0, y1 - y0, 1e-12))
    return float(x0 - pad), float(x1 + pad), float(y0 - pad), float(y1 + pad)


def make_view(normal: str | None, project: bool, slice_at, thickness) -> View:
    """The :class:`View` of the user's options (normal axis ``x|y|z``, None: ``y``, a side
    view); VizError if invalid."""
    normal = SIDE_NORMAL if normal is None else normal
    if normal not in AXES:
        raise VizError(f"unknown slice normal {normal!r}; allowed: x, y, z")
    if thickness is not None and not thickness > 0:
        raise VizError(f"slice thickness must be positive, got {thickness:g}")
    return View(AXES.index(normal), bool(project), slice_at, thickness)


def fluid_spacing(x: np.ndarray, wall: np.ndarray) -> float:
    """Particle spacing of the fluid (of all particles where fewer than 50 are fluid) [m]."""
    return particle_spacing(x[~wall] if np.count_nonzero(~wall) >= 50 else x)


def colour_range(fieldname: str, vals: np.ndarray, vmin=None, vmax=None) -> tuple[float, float]:
    """:func:`colour_limits` of ``vals``, with ``vmin`` / ``vmax`` where given; a VizError
    for an empty range."""
    lims = colour_limits(fieldname, vals)
    lims = (lims[0] if vmin is None else vmin, lims[1] if vmax is None else vmax)
    if not lims[1] > lims[0]:
        raise VizError(f"empty colour range: vmin={lims[0]:g} >= vmax={lims[1]:g}")
    return lims


def colour_extend(vals: np.ndarray, lims: tuple[float, float]) -> str:
    """Colour bar ``extend`` (``neither|min|max|both``): which ends of the range ``lims``
    clip finite values of ``vals`` (an arrow on the bar says the colours saturate there)."""
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return "neither"
    below, above = bool(vals.min() < lims[0]), bool(vals.max() > lims[1])
    return {(False, False): "neither", (True, False): "min", (False, True): "max"}.get(
        (below, above), "both"
    )
