"""The run as the pictures see it: readable frames in time order, the fields a picture colours.

Reads through :class:`torchsph.io.reader.RunFile` (a run file, a run folder or its .xdmf; a
per-rank set assembled). Frames whose link target cannot be read yet (a frame still being
written) are left out with a warning.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.reader import RunFile

__all__ = [
    "FIELDS",
    "Frame",
    "Run",
    "VizError",
    "check_field",
    "open_run",
    "read_frame",
    "select_frame",
]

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
_VELOCITY = ("speed", "vx", "vy", "vz")


class VizError(ValueError):
    """Bad input for a viz command (message is meant for the user)."""


@dataclass(frozen=True)
class Frame:
    """One readable frame: group name and time ``t`` [s] (NaN where the frame has none)."""

    name: str
    t: float


class Run:
    """An open run for pictures: ``frames`` (readable, time order), ``dim``, ``scene``, the
    output ``stem`` and ``path``, ``rank`` (the rank of one per-rank file opened alone: its
    frames hold that rank's particles only; None for a whole run); a context manager around
    its :class:`RunFile`."""

    def __init__(self, rf: RunFile) -> None:
        self.file = rf
        self.path: Path = rf.path
        self.stem: str = rf.stem
        self.frames = [Frame(n, float(t)) for n, t in zip(rf.frames(), rf.times(), strict=True)]
        self.dim: int = rf.dim
        self.scene: str = rf.scene
        self.rank: int | None = rf.rank

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> Run:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def series(self, group: str) -> dict[str, np.ndarray]:
        """Series ``/<group>`` (column -> array); empty where the run has none."""
        return self.file.series(group) if self.file.has_series(group) else {}

    def units(self, group: str) -> dict[str, str]:
        """Units of the columns of ``/<group>`` that carry them."""
        return self.file.series_units(group) if self.file.has_series(group) else {}

    def frame(self, k: int, fields) -> dict:
        """The datasets ``fields`` of readable frame ``k`` that it has (name -> array)."""
        return self.file.frame(self.frames[k].name, fields=fields)

    def n_particles(self, k: int) -> int:
        """Rows of readable frame ``k`` (without reading it)."""
        return int(self.file.frame_fields(self.frames[k].name)["x"][0][0])

    def frame_interval(self) -> float:
        """Median time between frames [s] (NaN for fewer than two timed frames)."""
        t = np.sort([fr.t for fr in self.frames if np.isfinite(fr.t)])
        return float(np.median(np.diff(t))) if t.size > 1 else float("nan")

    def frame_range(self) -> str:
        n = len(self.frames)
        return f"{n} frame{'s' if n != 1 else ''}, --frame 0..{n - 1} (or -{n}..-1)"

    def time_range(self) -> str:
        t = np.array([fr.t for fr in self.frames])
        return f"t in [{np.nanmin(t):.6g}, {np.nanmax(t):.6g}] s"


def open_run(path) -> Run:
    """The run at ``path`` with at least one readable frame.

    Raises :class:`~torchsph.io.reader.RunFileError` for a missing or unreadable file and
    :class:`VizError` for a run without readable frames."""
    rf = RunFile(path, skip_unreadable=True)
    if rf.n_frames == 0:
        rf.close()
        raise VizError(f"{rf.path} has no readable frames under /frames")
    try:
        return Run(rf)
    except BaseException:
        rf.close()
        raise


def check_field(fieldname: str, dim: int) -> str:
    """``fieldname`` if a ``dim``-D run can be coloured by it, else a VizError listing those."""
    allowed = [k for k in FIELDS if k != "vz" or dim == 3]
    if fieldname not in allowed:
        raise VizError(
            f"unknown field {fieldname!r} for a {dim}D run; allowed fields: {', '.join(allowed)}"
        )
    return fieldname


def select_frame(run: Run, frame: int | None, t: float | None) -> int:
    """Index of frame ``frame`` (negative: from the end) or of the frame nearest time ``t``
    (default: the last frame)."""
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


def read_frame(run: Run, k: int, fieldname: str):
    """Positions (N, dim) float64, wall mask (N,) and the colour values (N,) of frame ``k``."""
    name = run.frames[k].name
    need = "v" if fieldname in _VELOCITY else fieldname
    data = run.frame(k, ("x", "kind", need))
    if need not in data:
        raise VizError(f"frame /frames/{name} has no dataset {need!r}")
    x = np.asarray(data["x"], dtype=np.float64)
    n = x.shape[0]
    kind = np.asarray(data["kind"]).reshape(-1) if "kind" in data else np.zeros(n, np.int8)
    wall = kind != 0
    if fieldname == "speed":
        v = np.asarray(data["v"], dtype=np.float64)
        val = np.sqrt(np.einsum("ij,ij->i", v, v))
    elif fieldname in _VELOCITY:
        val = np.asarray(data["v"], dtype=np.float64)[:, "xyz".index(fieldname[1])]
    else:
        val = np.asarray(data[fieldname], dtype=np.float64).reshape(-1)
    return x, wall, val
