"""Quick-look pictures of torchsph runs without ParaView.

Three commands, each also a Python function, and the picture at the end of a run:

* ``torchsph plot RUN``    -> :func:`plot_frame`: one frame coloured by a field (PNG).
* ``torchsph animate RUN`` -> :func:`animate`: all frames, fixed colour range (GIF / MP4).
* ``torchsph report RUN``  -> :func:`report`: time-series panels (PNG).
* :func:`write_last_frame` (``output.picture``): the last frame coloured by speed (PNG).

``RUN`` is a run file, its run folder or its .xdmf, read through :mod:`torchsph.io.reader`
(per-rank sets assembled; frames still being written skipped with a warning).

Modules: ``source`` (the run as the pictures see it), ``render`` (slicing and rasterising
particles: numpy splats, one ``imshow``; ``benchmarks/render_speed.py`` measures it against
``ax.scatter``), ``figure`` (the fixed-layout Agg canvas), ``plot``, ``last_frame``, ``movie``,
``timeseries`` and ``command`` (the command line).
"""

from .command import main
from .last_frame import write_last_frame
from .movie import animate
from .plot import plot_frame
from .source import FIELDS, VizError
from .timeseries import report

__all__ = ["FIELDS", "VizError", "animate", "main", "plot_frame", "report", "write_last_frame"]
