"""The run's messages through ``logging``: one line each, into the run folder's log file
``torchsph.log`` and (warnings, errors) standard error, from rank 0 only in distributed runs.

Which mechanism says what (Python's own rule, the ``logging`` HOWTO's "when to use"):

- ``warnings.warn``: something the caller can avoid by changing the call or the configuration
  (a length snapped to dx, a fixed dt above the stability limit). A library user gets them
  through the warnings filters (``-W error``, ``pytest.warns``).
- ``logging`` (loggers under ``torchsph``): events of a running run the caller cannot prevent
  (a step retried with a smaller dt, particles removed) and the CLI's start banner and end
  summary. Without a configured handler ``logging`` prints warnings on standard error.

Under the CLI (:class:`RunLog`) both end up in the same place: every warning, whichever module
raised it, is logged on one line (no source line; its category named unless a UserWarning), on
standard error as ``torchsph: warning: ...`` and in ``<run folder>/torchsph.log`` with a time
stamp.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from pathlib import Path

from .io.files import FULL_ERRNOS, DiskFullError, free_bytes

LOGGER = "torchsph"
LOG_FILE = "torchsph.log"  # in the run folder, appended to by continuations


def get(name: str = "") -> logging.Logger:
    """The package logger ``torchsph`` or its child ``torchsph.<name>``."""
    return logging.getLogger(f"{LOGGER}.{name}" if name else LOGGER)


def one_line(text: str) -> str:
    """``text`` with its line breaks joined by ``; `` (one log line per message)."""
    return "; ".join(s.strip() for s in str(text).splitlines() if s.strip())


class ConsoleFormatter(logging.Formatter):
    """``torchsph: warning: <message>`` (``torchsph: <message>`` for errors, whose text says
    what failed)."""

    def format(self, record: logging.LogRecord) -> str:
        level = "" if record.levelno >= logging.ERROR else f"{record.levelname.lower()}: "
        return f"torchsph: {level}{one_line(record.getMessage())}"


class FileFormatter(logging.Formatter):
    """``<ISO time> <LEVEL> <message>``, one line."""

    def format(self, record: logging.LogRecord) -> str:
        stamp = self.formatTime(record, "%Y-%m-%dT%H:%M:%S")
        return f"{stamp} {record.levelname} {one_line(record.getMessage())}"


class RunLogFile(logging.FileHandler):
    """The run folder's log file (appended; opened at the first record). A full disk raises
    :class:`~torchsph.io.files.DiskFullError` from the logging call once (the run then stops
    as on any full-disk write, exit 3); later records are dropped."""

    def __init__(self, path: Path):
        super().__init__(path, mode="a", encoding="utf-8", delay=True)
        self.full = False

    def emit(self, record: logging.LogRecord) -> None:
        if self.full:
            return
        msg = self.format(record) + self.terminator
        try:
            if self.stream is None:
                self.stream = self._open()
            self.stream.write(msg)
            self.stream.flush()
        except OSError as exc:
            if exc.errno not in FULL_ERRNOS:
                self.handleError(record)
                return
            self.full = True
            path = Path(self.baseFilename)
            raise DiskFullError(
                path, len(msg.encode()), free_bytes(path.parent), os.strerror(exc.errno)
            ) from None

    def close(self) -> None:
        try:
            super().close()
        except OSError:  # the buffered tail of a full disk: dropped
            self.stream = None


def _console_filter(record: logging.LogRecord) -> bool:
    return getattr(record, "console", True)


class Keep(logging.Handler):
    """Keeps the records (for a file attached later)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


class RunLog:
    """The logging of one CLI run (a context manager): ``torchsph`` loggers and every Python
    warning go to standard error (warnings and errors; on ranks > 0 errors only: global
    messages once) and, after :meth:`attach`, to ``<run folder>/torchsph.log`` (rank 0),
    the records logged before it included. A record with ``extra={"console": False}`` goes
    to the file only. Leaving restores the logger and the warnings module."""

    def __init__(self, *, rank: int = 0):
        self.rank = rank
        self.logger = get()
        self.console = logging.StreamHandler(sys.stderr)
        self.console.setLevel(logging.WARNING if rank == 0 else logging.ERROR)
        self.console.setFormatter(ConsoleFormatter())
        self.console.addFilter(_console_filter)
        self.early = Keep()
        self.file: RunLogFile | None = None
        self._saved = None
        self._warnings = warnings.catch_warnings()

    def __enter__(self) -> RunLog:
        lg = self.logger
        self._saved = (lg.level, lg.propagate)
        lg.setLevel(logging.INFO)
        lg.propagate = False  # Hydra's root handlers print on standard output
        lg.addHandler(self.console)
        if self.rank == 0:
            lg.addHandler(self.early)
        self._warnings.__enter__()
        # the warnings module's documented hook (as logging.captureWarnings uses it); the
        # catch_warnings block restores it
        warnings.showwarning = self._show
        return self

    def _show(self, message, category, filename, lineno, file=None, line=None) -> None:
        kind = "" if category is UserWarning else f"{category.__name__}: "
        get("warnings").warning("%s%s", kind, message)

    def attach(self, run_dir: Path) -> None:
        """Write from now on (and what was logged so far) into ``run_dir/torchsph.log``
        (rank 0). A full disk raises DiskFullError."""
        if self.rank != 0 or self.file is not None:
            return
        self.file = RunLogFile(Path(run_dir) / LOG_FILE)
        self.file.setFormatter(FileFormatter())
        self.file.setLevel(logging.INFO)
        self.logger.removeHandler(self.early)
        self.logger.addHandler(self.file)
        for record in self.early.records:
            self.file.handle(record)
        self.early.records = []

    def note(self, level: int, msg: str, *, console: bool = True) -> None:
        """Log ``msg`` (the file too, if attached), never raising for a full disk: for the
        last messages of a run that is ending anyway."""
        try:
            self.logger.log(level, msg, extra={"console": console})
        except DiskFullError:
            pass

    def __exit__(self, *exc) -> None:
        self._warnings.__exit__(*exc)
        lg = self.logger
        lg.removeHandler(self.console)
        lg.removeHandler(self.early)
        if self.file is not None:
            lg.removeHandler(self.file)
            self.file.close()
        lg.setLevel(self._saved[0])
        lg.propagate = self._saved[1]


# ---------------------------------------------------------------- the CLI's start and end
def banner(c: dict, meta: dict, run_dir: Path, payload: dict | None) -> str:
    """The start block: scene, scheme, dim, particles, dx, end time, run folder (and the
    checkpoint a restart continues, the rank count)."""
    t_end = c["scene"]["t_end"]
    steps = c["output"]["max_steps"]
    until = f"t_end = {t_end:g} s" + (f" (at most {steps} steps)" if steps else "")
    lines = [
        f"torchsph: {meta['scene']} / {meta['scheme']}, {meta['dim']}D, "
        f"{meta['n_particles']} particles, dx = {meta['dx']:g} m, {until}",
        f"  run folder: {run_dir.resolve()}",
    ]
    if payload is not None:
        t, step = float(payload["state"]["t"]), int(payload["step"])
        lines.append(f"  continues: {c['restart']} (step {step}, t = {t:.6g} s)")
    if "ranks" in meta:
        lines.append(f"  ranks: {meta['ranks']}")
    return "\n".join(lines)


def end_message(summary: str, files: dict) -> str:
    """The end block: the summary line, then one line per file that exists (``files``: label
    -> path, in order: the HDF5 file, the XDMF for ParaView, the checkpoint; the picture of
    the last frame goes here too, as ``files["picture"]``)."""
    width = max(len(k) for k in files) + 1
    rows = [
        f"  {k + ':':<{width}} {Path(v).resolve()}" for k, v in files.items() if Path(v).exists()
    ]
    return "\n".join([summary, *rows])


def summary_line(c: dict, t: float, info, n_total: int, ranks: int | None) -> str:
    """The run's summary line: particles, steps to time ``t`` [s], wall time, cost per
    particle-step (``info``: the loop's RunInfo), rank count (None: one process)."""
    per = info.seconds / max(info.steps, 1) / max(n_total, 1) * 1e6
    return (
        f"{c['scene']['name']}/{c['scheme']['name']}: {n_total} particles, {info.steps} steps "
        f"to t = {t:.6g} s in {info.seconds:.1f} s ({per:.2f} us/particle-step), "
        f"{info.neighbour_builds} neighbour builds" + (f"; {ranks} ranks" if ranks else "")
    )
