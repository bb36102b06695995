"""Quick-look pictures of torchsph run files without ParaView.

Three commands, each also a Python function:

* ``torchsph plot RUN.h5``    -> :func:`plot_frame`: one frame coloured by a field (PNG).
* ``torchsph animate RUN.h5`` -> :func:`animate`: all frames, fixed colour range (GIF / MP4).
* ``torchsph report RUN.h5``  -> :func:`report`: time-series panels (PNG).

The run file is read directly with h5py (layout: ``/frames/<k>`` groups with
``x, v, p, rho, kind, id`` and attribute ``t``; optional ``/solver``,
``/diagnostics`` and ``/probes`` groups).  Frames may be HDF5 external links;
links that cannot be resolved yet (a frame still being written) are skipped.

Particles are drawn by rasterising into a pixel grid with numpy (weighted
``np.bincount`` splats about one particle spacing wide) and shown with a single
``imshow``: no per-particle Python loop, no artist per particle.  A
``method="scatter"`` alternative (``ax.scatter(..., rasterized=True)``) is kept
for comparison; see ``benchmarks/render_speed.py``.

Figures are built with the object-oriented API on an Agg canvas, so nothing here
needs a display.
"""

from __future__ import annotations

import argparse
import math
import re
import shutil
import sys
import warnings
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import h5py
import numpy as np

__all__ = ["VizError", "plot_frame", "animate", "report", "main", "FIELDS"]

#: field name -> (label, units)
FIELDS: dict[str, tuple[str, str]] = {
    "speed": ("speed", "m/s"),
    "p": ("pressure", "Pa"),
    "rho": ("density", "kg/m^3"),
    "id": ("particle id", ""),
    "vx": ("velocity x", "m/s"),
    "vy": ("velocity y", "m/s"),
    "vz": ("velocity z", "m/s"),
}
_CMAPS = {
    "speed": "viridis",
    "p": "plasma",
    "rho": "cividis",
    "id": "turbo",
    "vx": "RdBu_r",
    "vy": "RdBu_r",
    "vz": "RdBu_r",
}
_WALL_RGBA = (0.55, 0.55, 0.55, 1.0)
_AXES = "xyz"
_MAX_SPLAT_PX = 12.0  # particle spacing (raster px) above which the raster is coarsened


class VizError(ValueError):
    """Bad input for a viz command (message is meant for the user)."""


class RunFileNotFoundError(VizError, FileNotFoundError):
    """The run file does not exist."""


# --------------------------------------------------------------------------------------
# run-file access
# --------------------------------------------------------------------------------------


@dataclass
class _Frame:
    name: str
    t: float
    group: h5py.Group


@dataclass
class _Run:
    path: Path
    file: h5py.File
    frames: list[_Frame]
    dim: int
    scene: str
    _extra: list[h5py.File] = dc_field(default_factory=list)

    def close(self) -> None:
        for f in self._extra:
            f.close()
        self.file.close()

    def __enter__(self) -> _Run:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def group(self, name: str) -> h5py.Group | None:
        try:
            g = self.file.get(name)
        except (KeyError, OSError):
            return None
        return g if isinstance(g, h5py.Group) else None

    def frame_range(self) -> str:
        n = len(self.frames)
        return f"{n} frame{'s' if n != 1 else ''}, --frame 0..{n - 1} (or -{n}..-1)"

    def time_range(self) -> str:
        t = np.array([fr.t for fr in self.frames])
        return f"t in [{np.nanmin(t):.6g}, {np.nanmax(t):.6g}] s"


def _attr_str(v) -> str | None:
    if v is None:
        return None
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
        if isinstance(v, bytes):
            v = v.decode("utf-8", "replace")
    return str(v)


def _scene_name(f: h5py.File, path: Path) -> str:
    name = _attr_str(f.attrs.get("scene"))
    if name:
        return name
    cfg = _attr_str(f.attrs.get("config"))
    if cfg:
        try:
            import yaml

            data = yaml.safe_load(cfg)
            sc = data.get("scene") if isinstance(data, dict) else None
            if isinstance(sc, dict) and sc.get("name"):
                return str(sc["name"])
            if isinstance(sc, str) and sc:
                return sc
        except Exception:
            m = re.search(
                r"^scene:\s*\n(?:[ \t]+.*\n)*?[ \t]+name:\s*['\"]?([^'\"\n#]+)", cfg, re.M
            )
            if m:
                return m.group(1).strip()
    return path.stem


def _open_run(path) -> _Run:
    path = Path(path)
    if not path.exists():
        raise RunFileNotFoundError(f"run file not found: {path}")
    if path.is_dir():
        raise VizError(f"{path} is a directory, not an HDF5 run file")
    if not h5py.is_hdf5(path):
        raise VizError(f"{path} is not an HDF5 run file")
    try:
        f = h5py.File(path, "r")
    except OSError:
        try:  # a run still being written may hold a lock on the file
            f = h5py.File(path, "r", locking=False)
        except (OSError, TypeError) as e:
            raise VizError(f"cannot open run file {path}: {e}") from e
    extra: list[h5py.File] = []
    try:
        fr = f.get("frames")
        if not isinstance(fr, h5py.Group):
            raise VizError(f"{path} is not a torchsph run file (no /frames group)")
        frames: list[_Frame] = []
        for name in sorted(fr.keys(), key=lambda s: (0, int(s), s) if s.isdigit() else (1, 0, s)):
            g = None
            try:
                g = fr[name]
            except (KeyError, OSError):
                link = fr.get(name, getlink=True)
                if isinstance(link, h5py.ExternalLink):
                    target = Path(link.filename)
                    if not target.is_absolute():
                        target = path.parent / target
                    try:
                        ef = h5py.File(target, "r", locking=False)
                        extra.append(ef)
                        g = ef[link.path]
                    except (OSError, KeyError, TypeError):
                        g = None
            if not isinstance(g, h5py.Group) or "x" not in g:
                warnings.warn(f"skipping unreadable frame /frames/{name}", stacklevel=2)
                continue
            t = g.attrs.get("t", np.nan)
            try:
                t = float(np.asarray(t).reshape(-1)[0])
            except (TypeError, ValueError, IndexError):
                t = float("nan")
            frames.append(_Frame(name, t, g))
        if not frames:
            raise VizError(f"{path} has no readable frames under /frames")
        dim = f.attrs.get("dim")
        try:
            dim = int(np.asarray(dim).reshape(-1)[0])
        except (TypeError, ValueError, IndexError):
            dim = int(frames[0].group["x"].shape[1])
        dim = int(frames[0].group["x"].shape[1]) if dim not in (2, 3) else dim
        return _Run(path, f, frames, dim, _scene_name(f, path), extra)
    except BaseException:
        for e in extra:
            e.close()
        f.close()
        raise


def _check_field(fieldname: str, dim: int) -> str:
    allowed = [k for k in FIELDS if k != "vz" or dim == 3]
    if fieldname not in allowed:
        raise VizError(
            f"unknown field {fieldname!r} for a {dim}D run; allowed fields: {', '.join(allowed)}"
        )
    return fieldname


def _select_frame(run: _Run, frame: int | None, t: float | None) -> int:
    n = len(run.frames)
    if frame is not None and t is not None:
        raise VizError("give either a frame or a time, not both")
    if frame is not None:
        k = int(frame)
        if not -n <= k < n:
            raise VizError(f"frame {k} out of range: run has {run.frame_range()}")
        return k % n
    if t is not None:
        ts = np.array([fr.t for fr in run.frames], dtype=float)
        ok = np.isfinite(ts)
        if not ok.any():
            raise VizError("frames carry no time attribute 't'; use --frame instead")
        lo, hi = float(ts[ok].min()), float(ts[ok].max())
        spacing = float(np.median(np.diff(np.sort(ts[ok])))) if ok.sum() > 1 else 0.0
        tol = 0.5 * spacing + 1e-9 * max(1.0, abs(hi))
        if not (lo - tol <= t <= hi + tol):
            raise VizError(f"time {t:g} s out of range: run has {run.time_range()}")
        return int(np.nanargmin(np.where(ok, np.abs(ts - t), np.inf)))
    return n - 1


# --------------------------------------------------------------------------------------
# frame data
# --------------------------------------------------------------------------------------


@dataclass
class _View:
    """How a 3D frame is reduced to a plane (unused for 2D)."""

    normal: int = 2  # axis index normal to the picture plane
    project: bool = False  # project all particles instead of slicing
    center: float | None = None  # slice position along the normal (None: middle of fluid)
    thickness: float | None = None  # keep |x_n - center| < thickness (None: particle spacing)

    def plane_axes(self, dim: int) -> tuple[int, int]:
        if dim == 2:
            return 0, 1
        ax = [i for i in range(3) if i != self.normal]
        return ax[0], ax[1]


def _read_frame(fr: _Frame, fieldname: str):
    g = fr.group
    x = np.asarray(g["x"][...], dtype=np.float64)
    n = x.shape[0]
    kind = np.asarray(g["kind"][...]).reshape(-1) if "kind" in g else np.zeros(n, np.int8)
    wall = kind != 0
    if fieldname in ("speed", "vx", "vy", "vz"):
        v = np.asarray(g["v"][...], dtype=np.float64)
        if fieldname == "speed":
            val = np.sqrt(np.einsum("ij,ij->i", v, v))
        else:
            val = v[:, "xyz".index(fieldname[1])]
    else:
        if fieldname not in g:
            raise VizError(f"frame /frames/{fr.name} has no dataset {fieldname!r}")
        val = np.asarray(g[fieldname][...], dtype=np.float64).reshape(-1)
    return x, wall, val


def _colrange(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column min and max (column by column: much faster than axis=0 for N x 2/3)."""
    lo = np.array([x[:, i].min() for i in range(x.shape[1])])
    hi = np.array([x[:, i].max() for i in range(x.shape[1])])
    return lo, hi


def _spacing(x: np.ndarray) -> float:
    """Estimate the particle spacing from particles per occupied cell (O(N))."""
    n, dim = x.shape
    if n < 2:
        return 1.0
    if n > 200_000:  # a uniform random subsample has spacing dx * (n / m)^(1/d)
        m = 200_000
        sub = x[np.random.default_rng(0).integers(0, n, m)]
        lo, hi = _colrange(x)
        d_live = int(np.count_nonzero(hi - lo > 1e-9 * (hi - lo).max())) or 1
        return _spacing(sub) * (m / n) ** (1.0 / d_live)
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


def _reduce_view(x, wall, val, dim: int, view: _View, dx: float):
    """Slice or project a 3D frame onto its picture plane; returns 2D coords."""
    a, b = view.plane_axes(dim)
    if dim == 3 and not view.project:
        zn = x[:, view.normal]
        fl = ~wall
        zsrc = zn[fl] if fl.any() else zn
        c = view.center if view.center is not None else 0.5 * (zsrc.min() + zsrc.max())
        th = view.thickness if view.thickness is not None else dx
        keep = np.abs(zn - c) < th
        x, wall, val = x[keep], wall[keep], val[keep]
    return x[:, a], x[:, b], wall, val


def _limits(fieldname: str, vals: np.ndarray) -> tuple[float, float]:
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


# --------------------------------------------------------------------------------------
# rasteriser
# --------------------------------------------------------------------------------------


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


def _rasterise(px, py, wall, val, extent, shape, dx, project: bool, norm, cmap) -> np.ndarray:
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
    rgba[is_wall] = _WALL_RGBA
    return rgba.reshape(ny, nx, 4)


# --------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------


def _mpl():
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    return matplotlib, Figure, FigureCanvasAgg


def _field_label(fieldname: str) -> str:
    label, units = FIELDS[fieldname]
    return f"{label} [{units}]" if units else label


def _title(run: _Run, k: int, dim: int, view: _View) -> str:
    fr = run.frames[k]
    ts = f"t = {fr.t:.4g} s" if np.isfinite(fr.t) else f"frame {fr.name}"
    s = f"{run.scene}   {ts}   (frame {k}/{len(run.frames) - 1})"
    if dim == 3:
        ax = _AXES[view.normal]
        s += f"\n{'projection along ' + ax if view.project else 'slice ' + ax}"
    return s


# fixed margins in inches (left, right incl. colour bar, bottom, top for 1 / 2 title lines)
_MARGIN_L, _MARGIN_R, _MARGIN_B = 0.85, 1.45, 0.6
_MARGIN_T = {2: 0.5, 3: 0.75}
_CBAR_PAD, _CBAR_W = 0.15, 0.18


class _Canvas:
    """A figure with one equal-aspect image axes and a colour bar, reused across frames.

    The layout is fixed (margins in inches, axes box fitted to the data aspect
    ratio) so the image area in pixels is known before drawing and animation
    frames do not jitter.
    """

    def __init__(self, extent, size, dpi, fieldname, lims, dim, view):
        matplotlib, Figure, FigureCanvasAgg = _mpl()
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        if size is None:
            size = _auto_size(extent, dim)
        self.fig = Figure(figsize=size, dpi=dpi)
        FigureCanvasAgg(self.fig)
        self.extent = extent
        W, H = (float(v) for v in size)
        top = _MARGIN_T[3 if dim == 3 else 2]
        aw = max(W - _MARGIN_L - _MARGIN_R, 0.2 * W)
        ah = max(H - _MARGIN_B - top, 0.2 * H)
        ar = (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-300)
        w, h = (aw, aw * ar) if aw * ar <= ah else (ah / ar, ah)
        left = min(_MARGIN_L, 0.4 * W) + (aw - w) / 2
        bottom = min(_MARGIN_B, 0.4 * H) + (ah - h) / 2
        self.ax = self.fig.add_axes((left / W, bottom / H, w / W, h / H))
        cax = self.fig.add_axes(((left + w + _CBAR_PAD) / W, bottom / H, _CBAR_W / W, h / H))
        self.cmap = matplotlib.colormaps[_CMAPS[fieldname]]
        self.norm = Normalize(*lims)
        a, b = view.plane_axes(dim)
        self.ax.set_xlabel(f"{_AXES[a]} [m]")
        self.ax.set_ylabel(f"{_AXES[b]} [m]")
        self.ax.set_facecolor("white")
        self.im = self.ax.imshow(
            np.zeros((2, 2, 4), np.float32),
            extent=extent,
            origin="lower",
            interpolation="antialiased",
            aspect="auto",  # the axes box already has the data aspect ratio
        )
        self.ax.set_xlim(extent[0], extent[1])
        self.ax.set_ylim(extent[2], extent[3])
        sm = ScalarMappable(norm=self.norm, cmap=self.cmap)
        self.fig.colorbar(sm, cax=cax, label=_field_label(fieldname))
        self.title = self.ax.set_title("")

    def raster_shape(self, dx: float) -> tuple[int, int]:
        """Pixel size of the image area; coarser if particles are sparse."""
        bb = self.ax.get_window_extent()
        nx, ny = max(int(round(bb.width)), 8), max(int(round(bb.height)), 8)
        x0, x1, y0, y1 = self.extent
        dpx = dx / max((x1 - x0) / nx, (y1 - y0) / ny)
        if dpx > _MAX_SPLAT_PX:
            c = dpx / _MAX_SPLAT_PX
            nx, ny = max(int(nx / c), 8), max(int(ny / c), 8)
        return ny, nx


def _auto_size(extent, dim: int) -> tuple[float, float]:
    """Figure size in inches that suits the data aspect ratio (colour bar on the right)."""
    ar = (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-300)
    top = _MARGIN_T[3 if dim == 3 else 2]
    aw = 8.0 - _MARGIN_L - _MARGIN_R
    w, h = 8.0, aw * ar + _MARGIN_B + top
    if h > 9.0:  # tall domain: fix the height, narrow the figure
        h = 9.0
        w = max(4.0, (9.0 - _MARGIN_B - top) / ar + _MARGIN_L + _MARGIN_R)
    return w, max(h, 2.5)


def _extent(px, py, dx) -> tuple[float, float, float, float]:
    if px.size == 0:
        return 0.0, 1.0, 0.0, 1.0
    x0, x1, y0, y1 = px.min(), px.max(), py.min(), py.max()
    pad = max(dx, 0.01 * max(x1 - x0, y1 - y0, 1e-12))
    return float(x0 - pad), float(x1 + pad), float(y0 - pad), float(y1 + pad)


def _save(fig, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)


def _scatter(ax, px, py, wall, val, dx, extent, norm, cmap, fig) -> None:
    bb = ax.get_window_extent()
    pts_per_m = bb.width / (extent[1] - extent[0]) * 72.0 / fig.dpi
    s = max((1.2 * dx * pts_per_m) ** 2, 0.05)
    kw = dict(s=s, marker="s", linewidths=0, rasterized=True)
    ax.scatter(px[wall], py[wall], color=_WALL_RGBA, **kw)
    ax.scatter(px[~wall], py[~wall], c=val[~wall], norm=norm, cmap=cmap, **kw)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])


def plot_frame(
    path,
    field: str = "speed",
    frame: int | None = None,
    t: float | None = None,
    out=None,
    *,
    dpi: int = 150,
    size: tuple[float, float] | None = None,
    slice_at: float | None = None,
    thickness: float | None = None,
    project: bool = False,
    normal: str = "z",
    vmin: float | None = None,
    vmax: float | None = None,
    method: str = "raster",
) -> Path:
    """Picture of the particles at one frame (default: last), coloured by ``field``.

    3D runs are shown as a slice ``|x_n - slice_at| < thickness`` normal to
    ``normal`` (default: the middle of the fluid, one particle spacing thick), or
    as a projection along ``normal`` with ``project=True``.  Returns the PNG path.
    """
    if method not in ("raster", "scatter"):
        raise VizError(f"unknown method {method!r}; allowed: raster, scatter")
    with _open_run(path) as run:
        _check_field(field, run.dim)
        view = _make_view(normal, project, slice_at, thickness)
        k = _select_frame(run, frame, t)
        x, wall, val = _read_frame(run.frames[k], field)
        dx = _spacing(x[~wall] if np.count_nonzero(~wall) >= 50 else x)
        px, py, wall, val = _reduce_view(x, wall, val, run.dim, view, dx)
        lims = _limits(field, val[~wall])
        lims = (lims[0] if vmin is None else vmin, lims[1] if vmax is None else vmax)
        if not lims[1] > lims[0]:
            raise VizError(f"empty colour range: vmin={lims[0]:g} >= vmax={lims[1]:g}")
        extent = _extent(px, py, dx)
        cv = _Canvas(extent, size, dpi, field, lims, run.dim, view)
        cv.title.set_text(_title(run, k, run.dim, view))
        ny, nx = cv.raster_shape(dx)
        if method == "raster":
            cv.im.set_data(
                _rasterise(px, py, wall, val, extent, (ny, nx), dx, view.project, cv.norm, cv.cmap)
            )
        else:
            cv.im.set_visible(False)
            _scatter(cv.ax, px, py, wall, val, dx, extent, cv.norm, cv.cmap, cv.fig)
        if out is None:
            out = run.path.with_name(f"{run.path.stem}_frame{k}_{field}.png")
        out = Path(out)
        _save(cv.fig, out)
    return out


def _make_view(normal: str, project: bool, slice_at, thickness) -> _View:
    if normal not in _AXES:
        raise VizError(f"unknown slice normal {normal!r}; allowed: x, y, z")
    if thickness is not None and not thickness > 0:
        raise VizError(f"slice thickness must be positive, got {thickness:g}")
    return _View(_AXES.index(normal), bool(project), slice_at, thickness)


def animate(
    path,
    field: str = "speed",
    out=None,
    fps: int = 10,
    *,
    dpi: int = 100,
    size: tuple[float, float] | None = None,
    slice_at: float | None = None,
    thickness: float | None = None,
    project: bool = False,
    normal: str = "z",
    vmin: float | None = None,
    vmax: float | None = None,
    progress: bool = True,
) -> Path:
    """Animation of all frames with a fixed colour range and extent (GIF or MP4)."""
    from tqdm.auto import tqdm

    if not fps > 0:
        raise VizError(f"fps must be positive, got {fps}")
    with _open_run(path) as run:
        _check_field(field, run.dim)
        view = _make_view(normal, project, slice_at, thickness)
        if out is None:
            out = run.path.with_name(f"{run.path.stem}_{field}.gif")
        out = Path(out)
        ext = out.suffix.lower()
        if ext not in (".gif", ".mp4"):
            raise VizError(f"unsupported animation format {out.suffix!r}; use .gif or .mp4")
        if ext == ".mp4" and shutil.which("ffmpeg") is None:
            raise VizError("writing .mp4 needs ffmpeg on PATH (not found); use a .gif output")

        # pass 1: common extent and colour range (percentiles over a sample of all frames)
        x, wall, val = _read_frame(run.frames[0], field)
        dx = _spacing(x[~wall] if np.count_nonzero(~wall) >= 50 else x)
        rng = np.random.default_rng(0)
        lo = np.full(2, np.inf)
        hi = np.full(2, -np.inf)
        samples = []
        per_frame = max(2000, 2_000_000 // len(run.frames))
        for fr in run.frames:
            x, wall, val = _read_frame(fr, field)
            px, py, wall, val = _reduce_view(x, wall, val, run.dim, view, dx)
            if px.size:
                lo = np.minimum(lo, [px.min(), py.min()])
                hi = np.maximum(hi, [px.max(), py.max()])
            v = val[~wall]
            if v.size > per_frame:
                v = rng.choice(v, per_frame, replace=False)
            samples.append(v)
        lims = _limits(field, np.concatenate(samples))
        lims = (lims[0] if vmin is None else vmin, lims[1] if vmax is None else vmax)
        if not lims[1] > lims[0]:
            raise VizError(f"empty colour range: vmin={lims[0]:g} >= vmax={lims[1]:g}")
        if np.isfinite(lo).all():
            extent = _extent(np.array([lo[0], hi[0]]), np.array([lo[1], hi[1]]), dx)
        else:
            extent = (0.0, 1.0, 0.0, 1.0)

        # pass 2: render
        from matplotlib import animation

        cv = _Canvas(extent, size, dpi, field, lims, run.dim, view)
        cv.title.set_text(_title(run, 0, run.dim, view))
        shape = cv.raster_shape(dx)
        if ext == ".gif":
            writer = animation.PillowWriter(fps=fps)
        else:
            writer = animation.FFMpegWriter(fps=fps)
        out.parent.mkdir(parents=True, exist_ok=True)
        with writer.saving(cv.fig, str(out), dpi):
            for k, fr in enumerate(
                tqdm(run.frames, desc=f"animate {field}", unit="frame", disable=not progress)
            ):
                x, wall, val = _read_frame(fr, field)
                px, py, wall, val = _reduce_view(x, wall, val, run.dim, view, dx)
                cv.im.set_data(
                    _rasterise(px, py, wall, val, extent, shape, dx, view.project, cv.norm, cv.cmap)
                )
                cv.title.set_text(_title(run, k, run.dim, view))
                writer.grab_frame()
    return out


# --------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------

_SERIES = {
    # name -> (label, log-scale)
    "dt": ("time step dt [s]", True),
    "iterations": ("solver iterations per step", False),
    "iters": ("solver iterations per step", False),
    "residual": ("final residual per step", True),
    "residuals": ("final residual per step", True),
    "seconds": ("wall time per step [s]", True),
    "kinetic_energy": ("kinetic energy [J]", False),
    "mass": ("total mass [kg]", False),
}


def _series(group: h5py.Group | None, prefix: str) -> list[dict]:
    """1-D (or 2-D, one curve per column) numeric datasets of a group, against its t."""
    if group is None:
        return []
    names = [n for n in group.keys() if isinstance(group.get(n), h5py.Dataset)]
    t = None
    if "t" in names:
        t = np.asarray(group["t"][...], dtype=float).reshape(-1)
    out = []
    for n in names:
        if n == "t":
            continue
        d = group[n]
        if d.dtype.kind not in "biuf" or d.ndim not in (1, 2) or d.shape[0] == 0:
            continue
        y = np.asarray(d[...], dtype=float)
        if t is not None and len(t) == y.shape[0]:
            xs, xl = t, "simulated time [s]"
        else:
            xs, xl = np.arange(y.shape[0]), "step"
        label, log = _SERIES.get(n, (n, False))
        units = _attr_str(d.attrs.get("units"))
        if n not in _SERIES and units:
            label = f"{n} [{units}]"
        out.append(dict(name=n, group=prefix, x=xs, xlabel=xl, y=y, label=label, log=log))
    return out


def _probe_panels(group: h5py.Group | None) -> list[dict]:
    """All probes with the same units on one panel (e.g. the four pressure sensors)."""
    ser = _series(group, "probes")
    panels: dict[tuple, dict] = {}
    for s in ser:
        units = _attr_str(group[s["name"]].attrs.get("units")) or ""
        key = (units, s["xlabel"], len(s["x"]))
        p = panels.setdefault(
            key,
            dict(
                group="probes",
                x=s["x"],
                xlabel=s["xlabel"],
                curves=[],
                label=f"probes [{units}]" if units else "probes",
                log=False,
            ),
        )
        p["curves"].append((s["name"], s["y"]))
    for p in panels.values():
        if len(p["curves"]) == 1:
            p["label"] = p["label"].replace("probes", f"probe {p['curves'][0][0]}", 1)
    return list(panels.values())


def _frame_series(run: _Run) -> list[dict]:
    """Kinetic energy, fluid mass (or particle count) and max speed per frame."""
    t, ke, mass, nf, vmax = [], [], [], [], []
    have_mass = True
    for i, fr in enumerate(run.frames):
        g = fr.group
        v = np.asarray(g["v"][...], dtype=float) if "v" in g else None
        n = g["x"].shape[0]
        kind = np.asarray(g["kind"][...]).reshape(-1) if "kind" in g else np.zeros(n)
        fl = kind == 0
        m = None
        for mn in ("m", "mass"):
            if mn in g:
                m = np.asarray(g[mn][...], dtype=float).reshape(-1)[fl]
        have_mass &= m is not None
        t.append(fr.t if np.isfinite(fr.t) else i)
        nf.append(int(fl.sum()))
        if v is not None:
            v2 = np.einsum("ij,ij->i", v[fl], v[fl])
            ke.append(0.5 * float(np.sum(m * v2)) if m is not None else 0.5 * float(np.mean(v2)))
            vmax.append(float(np.sqrt(v2.max())) if v2.size else 0.0)
        mass.append(float(m.sum()) if m is not None else np.nan)
    xs = np.asarray(t, float)
    xl = "simulated time [s]" if all(np.isfinite(fr.t) for fr in run.frames) else "frame"
    out = []
    base = dict(group="frames", x=xs, xlabel=xl, log=False)
    if ke:
        lab = (
            "kinetic energy [J]" if have_mass else "specific kinetic energy\n0.5 mean |v|^2 [J/kg]"
        )
        out.append(dict(base, name="ke", y=np.asarray(ke), label=lab))
        out.append(dict(base, name="vmax", y=np.asarray(vmax), label="max fluid speed [m/s]"))
    if have_mass:
        out.append(dict(base, name="mass", y=np.asarray(mass), label="fluid mass [kg]"))
    else:
        out.append(dict(base, name="nfluid", y=np.asarray(nf, float), label="fluid particles"))
    return out


def report(path, out=None, *, dpi: int = 120) -> Path:
    """One PNG with the run's time-series panels; never empty (falls back to frames)."""
    with _open_run(path) as run:
        panels = _series(run.group("solver"), "solver")
        diag = _series(run.group("diagnostics"), "diagnostics")
        if any(p["name"] == "dt" for p in panels):
            diag = [p for p in diag if p["name"] != "dt"]
        panels += diag
        if not diag:
            panels += _frame_series(run)
        panels += _probe_panels(run.group("probes"))
        if out is None:
            out = run.path.with_name(f"{run.path.stem}_report.png")
        out = Path(out)
        t_end = max((fr.t for fr in run.frames if np.isfinite(fr.t)), default=float("nan"))
        title = f"{run.scene}: {run.path.name}   ({len(run.frames)} frames, t_end = {t_end:.4g} s)"

        _, Figure, FigureCanvasAgg = _mpl()
        ncol = 1 if len(panels) == 1 else 2
        nrow = math.ceil(len(panels) / ncol)
        fig = Figure(figsize=(6.0 * ncol, 2.8 * nrow + 0.6), dpi=dpi, layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
        for ax, p in zip(axes, panels, strict=False):
            curves = p.get("curves") or [(None, p["y"])]
            for name, y in curves:
                ys = y if y.ndim == 2 else y[:, None]
                for j in range(ys.shape[1]):
                    lab = name if ys.shape[1] == 1 else f"{name or p['name']}[{j}]"
                    ax.plot(p["x"], ys[:, j], lw=1.0, label=lab)
            if p["log"] and np.nanmin(np.concatenate([c[1].ravel() for c in curves])) > 0:
                ax.set_yscale("log")
            else:
                ax.ticklabel_format(axis="y", useOffset=False)
            ax.set_xlabel(p["xlabel"])
            ax.set_ylabel(p["label"], fontsize=8)
            ax.set_title(f"/{p['group']}", fontsize=8, loc="left")
            ax.grid(True, alpha=0.3)
            if len(curves) > 1 or any(c[1].ndim == 2 for c in curves):
                ax.legend(fontsize=7)
        for ax in axes[len(panels) :]:
            ax.set_visible(False)
        fig.suptitle(title)
        _save(fig, out)
    return out


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------


def _view_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("3D runs")
    g.add_argument(
        "--slice",
        dest="slice_at",
        type=float,
        default=None,
        metavar="POS",
        help="slice position along the normal axis (default: middle of the fluid)",
    )
    g.add_argument(
        "--thickness",
        type=float,
        default=None,
        help="keep particles with |x_n - POS| < THICKNESS (default: particle spacing)",
    )
    g.add_argument("--normal", default="z", help="axis normal to the picture: x, y or z")
    g.add_argument("--project", action="store_true", help="project all particles instead")


def _colour_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--field", default="speed", help="one of: " + ", ".join(FIELDS))
    p.add_argument("--vmin", type=float, default=None, help="colour range minimum")
    p.add_argument("--vmax", type=float, default=None, help="colour range maximum")


_SIZE_HELP = "figure size in inches (pixels = size * dpi; default: fit the domain)"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="torchsph", description="Quick-look pictures of a run.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="{plot,animate,report}")

    p = sub.add_parser("plot", help="picture of one frame (PNG)")
    p.add_argument("run", help="run file (.h5)")
    _colour_args(p)
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--frame", type=int, default=None, help="frame index (negative: from end)")
    sel.add_argument("--t", type=float, default=None, help="simulated time [s] (nearest frame)")
    p.add_argument("--out", default=None, help="output PNG")
    p.add_argument("--dpi", type=int, default=150)
    p.add_argument("--size", type=float, nargs=2, default=None, metavar=("W", "H"), help=_SIZE_HELP)
    p.add_argument("--method", default="raster", choices=("raster", "scatter"))
    _view_args(p)

    a = sub.add_parser("animate", help="animation of all frames (GIF, or MP4 with ffmpeg)")
    a.add_argument("run", help="run file (.h5)")
    _colour_args(a)
    a.add_argument("--out", default=None, help="output .gif or .mp4")
    a.add_argument("--fps", type=int, default=10)
    a.add_argument("--dpi", type=int, default=100)
    a.add_argument("--size", type=float, nargs=2, default=None, metavar=("W", "H"), help=_SIZE_HELP)
    a.add_argument("--no-progress", action="store_true", help="no progress bar")
    _view_args(a)

    r = sub.add_parser("report", help="time-series panels of the run (PNG)")
    r.add_argument("run", help="run file (.h5)")
    r.add_argument("--out", default=None, help="output PNG")
    r.add_argument("--dpi", type=int, default=120)
    return ap


def _check_size(args) -> None:
    if args.dpi <= 0 or (args.size is not None and min(args.size) <= 0):
        raise VizError("--dpi and --size must be positive")


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``argv[0]`` is the subcommand (plot, animate or report)."""
    ap = _parser()
    try:
        args = ap.parse_args(sys.argv[1:] if argv is None else list(argv))
    except SystemExit as e:  # argparse already printed the message
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        if args.command == "plot":
            _check_size(args)
            out = plot_frame(
                args.run,
                field=args.field,
                frame=args.frame,
                t=args.t,
                out=args.out,
                dpi=args.dpi,
                size=None if args.size is None else tuple(args.size),
                slice_at=args.slice_at,
                thickness=args.thickness,
                project=args.project,
                normal=args.normal,
                vmin=args.vmin,
                vmax=args.vmax,
                method=args.method,
            )
        elif args.command == "animate":
            _check_size(args)
            out = animate(
                args.run,
                field=args.field,
                out=args.out,
                fps=args.fps,
                dpi=args.dpi,
                size=None if args.size is None else tuple(args.size),
                slice_at=args.slice_at,
                thickness=args.thickness,
                project=args.project,
                normal=args.normal,
                vmin=args.vmin,
                vmax=args.vmax,
                progress=not args.no_progress,
            )
        else:
            out = report(args.run, out=args.out, dpi=args.dpi)
    except VizError as e:
        print(f"torchsph {args.command}: error: {e}", file=sys.stderr)
        return 1
    except (OSError, KeyError) as e:
        print(f"torchsph {args.command}: error: {args.run}: {e}", file=sys.stderr)
        return 1
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
