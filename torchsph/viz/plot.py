"""``torchsph plot RUN``: one frame of a run coloured by a field (PNG)."""

from __future__ import annotations

from pathlib import Path

from .figure import Canvas, frame_title, save_figure, scatter_particles, title_lines
from .render import (
    colour_extend,
    colour_range,
    fluid_spacing,
    frame_extent,
    make_view,
    rasterise,
    reduce_view,
    resolve_slice,
)
from .source import VizError, check_field, open_run, read_frame, select_frame

__all__ = ["plot_frame"]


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
    normal: str | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    method: str = "raster",
) -> Path:
    """Picture of the particles at one frame (default: last), coloured by ``field``.

    3D runs are shown as a slice ``|x_n - slice_at| < thickness`` normal to ``normal``
    (default ``y``: a side view, z up; the slice in the middle of the fluid, one particle
    spacing either side; the title gives its position), or as a projection along ``normal``
    with ``project=True``. The colour bar has an arrow at an end of the colour range that
    clips the data (the 1-99 % percentiles by default). A per-rank file opened alone is
    titled as holding that rank's particles only.  ``method="scatter"`` draws
    with ``ax.scatter(rasterized=True)`` instead of the numpy raster. Returns the PNG path.
    """
    if method not in ("raster", "scatter"):
        raise VizError(f"unknown method {method!r}; allowed: raster, scatter")
    with open_run(path) as run:
        check_field(field, run.dim)
        view = make_view(normal, project, slice_at, thickness)
        k = select_frame(run, frame, t)
        x, wall, val = read_frame(run, k, field)
        dx = fluid_spacing(x, wall)
        view = resolve_slice(x, wall, run.dim, view, dx)
        px, py, wall, val = reduce_view(x, wall, val, run.dim, view, dx)
        lims = colour_range(field, val[~wall], vmin, vmax)
        extent = frame_extent(px, py, dx)
        cv = Canvas(
            extent,
            size,
            dpi,
            field,
            lims,
            run.dim,
            view,
            lines=title_lines(run, run.dim),
            extend=colour_extend(val[~wall], lims),
        )
        cv.title.set_text(frame_title(run, k, run.dim, view))
        ny, nx = cv.raster_shape(dx)
        if method == "raster":
            cv.im.set_data(
                rasterise(px, py, wall, val, extent, (ny, nx), dx, view.project, cv.norm, cv.cmap)
            )
        else:
            cv.im.set_visible(False)
            scatter_particles(cv.ax, px, py, wall, val, dx, extent, cv.norm, cv.cmap, cv.fig)
        if out is None:
            out = run.path.with_name(f"{run.stem}_frame{k}_{field}.png")
        out = Path(out)
        save_figure(cv.fig, out)
    return out
