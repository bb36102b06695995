"""``torchsph animate RUN``: all frames of a run with one colour range and extent (GIF / MP4).

Two passes over the frames: the first fixes the common extent and the colour range
(percentiles over a sample of every frame's fluid values, at most 2e6 in all), the second
rasterises each frame into the same canvas and grabs it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .figure import Canvas, frame_title, title_lines
from .render import (
    View,
    colour_extend,
    colour_range,
    fluid_spacing,
    frame_extent,
    make_view,
    rasterise,
    reduce_view,
    resolve_slice,
)
from .source import Run, VizError, check_field, open_run, read_frame

__all__ = ["animate"]


def _output(run: Run, field: str, out) -> Path:
    """The animation's path (default ``<stem>_<field>.gif``); .gif, or .mp4 with ffmpeg."""
    if out is None:
        out = run.path.with_name(f"{run.stem}_{field}.gif")
    out = Path(out)
    ext = out.suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise VizError(f"unsupported animation format {out.suffix!r}; use .gif or .mp4")
    if ext == ".mp4" and shutil.which("ffmpeg") is None:
        raise VizError("writing .mp4 needs ffmpeg on PATH (not found); use a .gif output")
    return out


def _common_frame(run: Run, field: str, view: View, vmin, vmax):
    """Particle spacing [m] and slice position (first frame), extent over all frames, the
    colour range and the colour bar's ``extend`` (the ends that clip some frame's values)."""
    x, wall, val = read_frame(run, 0, field)
    dx = fluid_spacing(x, wall)
    view = resolve_slice(x, wall, run.dim, view, dx)
    rng = np.random.default_rng(0)
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    samples = []
    per_frame = max(2000, 2_000_000 // len(run.frames))
    for k in range(len(run.frames)):
        x, wall, val = read_frame(run, k, field)
        px, py, wall, val = reduce_view(x, wall, val, run.dim, view, dx)
        if px.size:
            lo = np.minimum(lo, [px.min(), py.min()])
            hi = np.maximum(hi, [px.max(), py.max()])
        v = val[~wall]
        if v.size > per_frame:
            v = rng.choice(v, per_frame, replace=False)
        samples.append(v)
    sample = np.concatenate(samples)
    lims = colour_range(field, sample, vmin, vmax)
    if np.isfinite(lo).all():
        extent = frame_extent(np.array([lo[0], hi[0]]), np.array([lo[1], hi[1]]), dx)
    else:
        extent = (0.0, 1.0, 0.0, 1.0)
    return dx, view, extent, lims, colour_extend(sample, lims)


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
    normal: str | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    progress: bool = True,
) -> Path:
    """Animation of all frames with a fixed colour range, extent and slice (GIF or MP4); the
    options as :func:`~torchsph.viz.plot.plot_frame`'s (the slice position of a 3D run is
    fixed from the first frame)."""
    from matplotlib import animation
    from tqdm.auto import tqdm

    if not fps > 0:
        raise VizError(f"fps must be positive, got {fps}")
    with open_run(path) as run:
        check_field(field, run.dim)
        view = make_view(normal, project, slice_at, thickness)
        out = _output(run, field, out)
        dx, view, extent, lims, extend = _common_frame(run, field, view, vmin, vmax)
        lines = title_lines(run, run.dim)
        cv = Canvas(extent, size, dpi, field, lims, run.dim, view, lines=lines, extend=extend)
        cv.title.set_text(frame_title(run, 0, run.dim, view))
        shape = cv.raster_shape(dx)
        if out.suffix.lower() == ".gif":
            writer = animation.PillowWriter(fps=fps)
        else:
            writer = animation.FFMpegWriter(fps=fps)
        out.parent.mkdir(parents=True, exist_ok=True)
        frames = tqdm(
            range(len(run.frames)), desc=f"animate {field}", unit="frame", disable=not progress
        )
        with writer.saving(cv.fig, str(out), dpi):
            for k in frames:
                x, wall, val = read_frame(run, k, field)
                px, py, wall, val = reduce_view(x, wall, val, run.dim, view, dx)
                cv.im.set_data(
                    rasterise(px, py, wall, val, extent, shape, dx, view.project, cv.norm, cv.cmap)
                )
                cv.title.set_text(frame_title(run, k, run.dim, view))
                writer.grab_frame()
    return out
