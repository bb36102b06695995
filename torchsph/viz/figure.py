"""Figures on an Agg canvas (no display needed): one equal-aspect image axes with a colour bar
at a fixed layout, so the image area in pixels is known before drawing and animation frames do
not jitter; frame titles; the ``ax.scatter(rasterized=True)`` alternative to the raster."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from .render import AXES, MAX_SPLAT_PX, WALL_RGBA, View
from .source import FIELDS, Run

__all__ = [
    "Canvas",
    "frame_title",
    "matplotlib_agg",
    "save_figure",
    "scatter_particles",
    "time_label",
    "title_lines",
    "view_label",
]

_CMAPS = {
    "speed": "viridis",
    "p": "plasma",
    "rho": "cividis",
    "id": "turbo",
    "vx": "RdBu_r",
    "vy": "RdBu_r",
    "vz": "RdBu_r",
}


def matplotlib_agg():
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    return matplotlib, Figure, FigureCanvasAgg


def _field_label(fieldname: str) -> str:
    label, units = FIELDS[fieldname]
    return f"{label} [{units}]" if units else label


def time_label(t: float, interval: float) -> str:
    """``t = 0.50 s``: the frame time [s] to the decimals that resolve the frame interval
    ``interval`` [s] (a frame written at 0.5001 s for an output time of 0.5 s reads 0.50 s
    with frames 0.05 s apart); 4 significant digits where the interval is unknown."""
    if not np.isfinite(t):
        return ""
    if not (np.isfinite(interval) and interval > 0):
        return f"t = {t:.4g} s"
    decimals = max(0, math.ceil(-math.log10(interval) - 1e-9))
    return f"t = {t:.{decimals}f} s"


def view_label(view: View) -> str:
    """The second title line of a 3D picture: ``side view: slice y = 0.150 ± 0.044 m`` (slice
    position and half-thickness [m], to the decimals of two significant digits of the
    thickness; normal x, y, z: end, side, plan view), or the projection axis."""
    ax = AXES[view.normal]
    kind = {"x": "end view", "y": "side view", "z": "plan view"}[ax]
    if view.project:
        return f"{kind}: projection along {ax}"
    c, th = view.center, view.thickness
    d = max(0, math.ceil(-math.log10(th)) + 1)  # two significant digits of the thickness
    return f"{kind}: slice {ax} = {c:.{d}f} ± {th:.{d}f} m"


def frame_title(run: Run, k: int, dim: int, view: View) -> str:
    """Title of frame ``k``: scene, time, frame index; the view of a 3D run (``view`` with its
    slice resolved, :func:`~torchsph.viz.render.resolve_slice`); for one per-rank file, that
    it holds that rank's particles only."""
    fr = run.frames[k]
    ts = time_label(fr.t, run.frame_interval()) or f"frame {fr.name}"
    lines = [f"{run.scene}   {ts}   (frame {k}/{len(run.frames) - 1})"]
    if dim == 3:
        lines.append(view_label(view))
    if run.rank is not None:
        lines.append(f"rank {run.rank}'s particles only (open the run folder for all ranks)")
    return "\n".join(lines)


def title_lines(run: Run, dim: int) -> int:
    """Lines of :func:`frame_title` (the canvas keeps room for them)."""
    return 1 + (dim == 3) + (run.rank is not None)


# fixed margins in inches (left, right incl. colour bar, bottom, top per title line)
_MARGIN_L, _MARGIN_R, _MARGIN_B = 0.85, 1.45, 0.6
_MARGIN_T0, _MARGIN_T_LINE = 0.25, 0.25
_CBAR_PAD, _CBAR_W = 0.15, 0.18


class Canvas:
    """A figure with one equal-aspect image axes and a colour bar, reused across frames.

    The layout is fixed (margins in inches, axes box fitted to the data aspect
    ratio) so the image area in pixels is known before drawing and animation
    frames do not jitter.
    """

    def __init__(self, extent, size, dpi, fieldname, lims, dim, view, *, lines=1, extend="neither"):
        """``lines``: title lines to leave room for; ``extend``: colour bar arrows at the ends
        of ``lims`` that clip the data (``neither|min|max|both``)."""
        matplotlib, Figure, FigureCanvasAgg = matplotlib_agg()
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        top = _MARGIN_T0 + _MARGIN_T_LINE * lines
        if size is None:
            size = _auto_size(extent, top)
        self.fig = Figure(figsize=size, dpi=dpi)
        FigureCanvasAgg(self.fig)
        self.extent = extent
        W, H = (float(v) for v in size)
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
        self.ax.set_xlabel(f"{AXES[a]} [m]")
        self.ax.set_ylabel(f"{AXES[b]} [m]")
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
        self.cbar = self.fig.colorbar(sm, cax=cax, label=_field_label(fieldname), extend=extend)
        self.title = self.ax.set_title("")

    def raster_shape(self, dx: float) -> tuple[int, int]:
        """Pixel size of the image area; coarser if particles are sparse."""
        bb = self.ax.get_window_extent()
        nx, ny = max(int(round(bb.width)), 8), max(int(round(bb.height)), 8)
        x0, x1, y0, y1 = self.extent
        dpx = dx / max((x1 - x0) / nx, (y1 - y0) / ny)
        if dpx > MAX_SPLAT_PX:
            c = dpx / MAX_SPLAT_PX
            nx, ny = max(int(nx / c), 8), max(int(ny / c), 8)
        return ny, nx


def _auto_size(extent, top: float) -> tuple[float, float]:
    """Figure size in inches that suits the data aspect ratio (colour bar on the right, a
    top margin of ``top`` inches)."""
    ar = (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-300)
    aw = 8.0 - _MARGIN_L - _MARGIN_R
    w, h = 8.0, aw * ar + _MARGIN_B + top
    if h > 9.0:  # tall domain: fix the height, narrow the figure
        h = 9.0
        w = max(4.0, (9.0 - _MARGIN_B - top) / ar + _MARGIN_L + _MARGIN_R)
    return w, max(h, 2.5)


def save_figure(fig, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)


def scatter_particles(ax, px, py, wall, val, dx, extent, norm, cmap, fig) -> None:
    bb = ax.get_window_extent()
    pts_per_m = bb.width / (extent[1] - extent[0]) * 72.0 / fig.dpi
    s = max((1.2 * dx * pts_per_m) ** 2, 0.05)
    kw = dict(s=s, marker="s", linewidths=0, rasterized=True)
    ax.scatter(px[wall], py[wall], color=WALL_RGBA, **kw)
    ax.scatter(px[~wall], py[~wall], c=val[~wall], norm=norm, cmap=cmap, **kw)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
