"""The picture at the end of a run: its last frame coloured by speed (``output.picture``).

:func:`write_last_frame` is :func:`~torchsph.viz.plot.plot_frame` at fixed settings: the last
readable frame, the fluid coloured by speed |v| [m/s] (colour bar with its units, the 1-99 %
range with arrows where it clips), walls grey, the title with the scene and the time; 3D runs
as a side view (a slice normal to y through the middle of the fluid, z up). Drawn on an Agg
canvas with the numpy raster (no display, no artist per particle), 960 px wide.
"""

from __future__ import annotations

import logging
import os
import pathlib

from ..io.reader import RunFileError
from .plot import plot_frame
from .source import VizError

__all__ = ["PICTURE_DPI", "PICTURE_FIELD", "run_picture", "write_last_frame"]

PICTURE_FIELD = "speed"  # colour of the fluid: |v| [m/s]
PICTURE_DPI = 120  # 8 in wide (the figure's width unless the domain is tall): 960 px


def write_last_frame(h5_path: os.PathLike | str, png_path: os.PathLike | str) -> pathlib.Path:
    """Write the PNG ``png_path`` of the last frame of the run at ``h5_path`` (a run file,
    its run folder or its .xdmf; a per-rank set given by its folder or .xdmf is assembled,
    one per-rank file alone is titled as one rank's particles). Returns ``png_path``.

    Raises :class:`~torchsph.viz.source.VizError` / ``RunFileError`` where the run has no
    readable frame."""
    return plot_frame(h5_path, field=PICTURE_FIELD, out=png_path, dpi=PICTURE_DPI)


def run_picture(path: os.PathLike | str) -> pathlib.Path:
    """The end-of-run picture (``output.picture``): ``<stem>.png`` of the last frame beside the
    run file ``path``. A picture that cannot be drawn is a logged warning, never a failed run
    (its files are written). Returns the PNG's path."""
    png = pathlib.Path(path).with_suffix(".png")
    try:
        return write_last_frame(path, png)
    except (VizError, RunFileError, OSError) as exc:
        logging.getLogger("torchsph").warning("no picture of the last frame: %s", exc)
        return png
