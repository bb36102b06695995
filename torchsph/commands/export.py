"""``torchsph export RUN --probes|--diagnostics|--solver [--out FILE.csv]``: one series group
of a run (``/probes``, ``/diagnostics`` or ``/solver``; a file, folder or ``.xdmf`` read
through :class:`torchsph.io.reader.RunFile`) as CSV, one row per record, with a header row of
column names and their units where known (``S1 [Pa]``, ``H1 [m]``, ``t [s]``)."""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

import numpy as np

from ..io.reader import RunFile, RunFileError

GROUPS = ("probes", "diagnostics", "solver")

# column name pattern -> unit, for columns whose dataset carries no ``units`` attribute
KNOWN_UNITS = (
    (r"t|dt|t_start|t_stop|seconds", "s"),
    (r"S\d+", "Pa"),  # pressure sensors
    (r"H\d+|front", "m"),  # water-level gauges, the surge front position
    (r"max_speed", "m/s"),
)


def unit_of(name: str, stored: dict[str, str]) -> str | None:
    """The unit of column ``name``: its dataset's ``units`` attribute, else :data:`KNOWN_UNITS`."""
    if name in stored:
        return stored[name]
    return next((u for pat, u in KNOWN_UNITS if re.fullmatch(pat, name)), None)


def columns(series: dict[str, np.ndarray], stored: dict[str, str]) -> tuple[list, np.ndarray]:
    """(header, table (n_rows, n_columns)): ``t`` first, a (n_rows, k) column as k columns
    ``name[0] .. name[k-1]``."""
    names = sorted(series, key=lambda k: (k != "t", k != "step", k))
    header, cols = [], []
    for name in names:
        a = np.asarray(series[name])
        a = a.reshape(len(a), -1) if a.ndim > 1 else a[:, None]
        unit = unit_of(name, stored)
        for j in range(a.shape[1]):
            label = name if a.shape[1] == 1 else f"{name}[{j}]"
            header.append(f"{label} [{unit}]" if unit else label)
            cols.append(a[:, j])
    n = min((len(c) for c in cols), default=0)
    return header, np.stack([c[:n] for c in cols], axis=1) if cols else np.empty((0, 0))


def _cell(v: float) -> int | str:
    """A CSV cell: whole numbers as integers, others as the shortest exact float."""
    v = float(v)
    return int(v) if np.isfinite(v) and v == int(v) and abs(v) < 2**53 else repr(v)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="torchsph export", description="A run's series (probes, diagnostics, solver) as CSV."
    )
    ap.add_argument("run", type=Path, help="run folder, .h5 file or .xdmf")
    which = ap.add_mutually_exclusive_group(required=True)
    for g in GROUPS:
        which.add_argument(f"--{g}", dest="group", action="store_const", const=g, help=f"/{g}")
    ap.add_argument("--out", type=Path, default=None, help="CSV file (default: standard output)")
    return ap


def main(argv: list[str]) -> int:
    """Entry point (``argv`` after ``export``); exit 2 with one line for an unreadable run."""
    try:
        a = _parser().parse_args(argv)
    except SystemExit as e:  # argparse already printed the message
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        with RunFile(a.run) as rf:
            if not rf.has_series(a.group):
                raise RunFileError(
                    rf.path, f"no /{a.group} series; it has {', '.join(rf.series_groups())}"
                )
            header, table = columns(rf.series(a.group), rf.series_units(a.group))
    except (RunFileError, OSError, KeyError) as exc:
        print(f"torchsph export: error: {exc}", file=sys.stderr)
        return 2
    out = sys.stdout if a.out is None else a.out.open("w", newline="")
    try:
        w = csv.writer(out, lineterminator="\n")
        w.writerow(header)
        w.writerows([[_cell(v) for v in row] for row in table])
    finally:
        if a.out is not None:
            out.close()
            print(f"{a.group}: {len(table)} rows x {len(header)} columns -> {a.out}")
    return 0
