"""Crash-safe HDF5 run writer.

Stable layout of a run file ``<stem>.h5`` (outside tools rely on it):

- ``/frames/<k>`` with ``k`` zero-padded (``000000``, ...; lexical order = time order): datasets
  ``x`` (N, dim) [m], ``v`` (N, 3) [m/s] (2-D: z = 0, read back (N, 2); ``xdmf.pad_vectors``),
  ``p`` (N,) [Pa], ``rho`` (N,) [kg/m^3], ``kind`` (N,) int8 (0 fluid, 1 wall), ``id`` (N,)
  int64, plus any extra per-frame datasets (2-D (N, 2) ones padded too); attribute ``t`` [s].
- attributes of ``/``: ``config`` (resolved config, YAML text), ``torchsph_version``,
  ``torch_version``, ``h5py_version``, ``hdf5_version``, ``device``, ``dtype``, ``scene``, ``dim``
  and everything passed in ``metadata``.
- series groups (``/solver``, ``/probes``, ...): one resizable dataset per column, one row per
  record: (n_rows,) for scalars, (n_rows, k) for 1-D values. Rows of groups with a ``t``
  column after a restart time are dropped on resume; ``/segments`` (no ``t``: one row per
  process that advanced the run, ``t_start``, ``t_stop`` [s], ``step_start``, ``step_stop``,
  ``seconds`` of wall time, ``threads``, ``ranks``) keeps them all, so its ``seconds`` sum is
  the compute spent on the file, recomputed spans after a restart from an earlier checkpoint
  included.

Crash safety (a kill at any moment leaves a readable file):

- During a run every frame goes to its own file ``<stem>.frames/<k>.h5`` (group ``/frame``),
  written to a temporary name, fsync'ed and ``os.replace``'d into place.
- The main file is small: metadata, ``/frames/<k>`` as ``h5py.ExternalLink`` to
  ``<stem>.frames/<k>.h5:/frame`` (path relative to the main file's folder, which HDF5 searches
  before the working directory) and the series. It is rewritten whole to ``<stem>.h5.tmp`` and
  ``os.replace``'d on every frame and flush, so it only ever lists complete frame files.
- ``close(consolidate=True)`` copies everything into one self-contained file (tmp + replace),
  then deletes the frames folder; interrupted, the linked file is still valid. Readers use the same
  paths (``f["frames/000003/x"]``) in both forms.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import sys
import warnings
from dataclasses import dataclass

import h5py
import numpy as np
import torch

from .files import (
    DiskFullError,
    atomic_replace,
    free_bytes,
    fsync_dir,
    is_full,
    sort_frame_names,
    space_for_copy,
    torchsph_version,
    write_h5_atomic,
)
from .xdmf import pad_vectors, write_xdmf

__all__ = ["RunWriter", "DEFAULT_FIELDS", "atomic_replace", "fsync_dir", "torchsph_version"]

DEFAULT_FIELDS: tuple[str, ...] = ("x", "v", "p", "rho", "kind", "id")
_STATE_FIELDS = ("x", "v", "p", "rho", "m", "kind", "id")
_FRAME_GROUP = "/frame"  # group inside each per-frame file
_BASE_NAME = "base.h5"  # a consolidated file moved aside when a run is resumed
_SERIES_CHUNK_ROWS = 256


# ---------------------------------------------------------------------------------- helpers
def _to_numpy(value) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        t = value.detach()
        if t.dtype == torch.bfloat16:
            t = t.to(torch.float32)
        return t.cpu().numpy()
    return np.asarray(value)


def _attr_value(value):
    """A value h5py can store as an attribute (other objects become JSON or ``str``)."""
    if isinstance(value, str):
        return str(value)  # plain str (h5py rejects subclasses such as torch's TorchVersion)
    if isinstance(value, (bytes, bool, int, float, np.generic, np.ndarray)):
        return value
    if isinstance(value, torch.Tensor):
        return _to_numpy(value)
    if isinstance(value, (torch.dtype, torch.device, os.PathLike)):
        return str(value)
    if value is None:
        return "None"
    if isinstance(value, (list, tuple)) and all(
        isinstance(v, (bool, int, float, np.number)) for v in value
    ):
        return np.asarray(value)
    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return str(value)


def _frame_name(k: int) -> str:
    return f"{k:06d}"


@dataclass
class _Frame:
    name: str  # "000003"
    t: float
    file: str  # file holding the frame, relative to the main file's folder
    obj: str  # path of the frame group in that file


class _Series:
    """Columns of one series group: name -> list of (n_i, ...) blocks."""

    def __init__(self) -> None:
        self.cols: dict[str, list[np.ndarray]] = {}
        self.rows = 0

    def append(self, group: str, row: dict) -> None:
        if not row:
            raise ValueError(f"write_series('{group}'): empty row")
        values = {}
        for name, value in row.items():
            if not isinstance(name, str) or not name or "/" in name:
                raise ValueError(f"write_series('{group}'): bad column name {name!r}")
            arr = _to_numpy(value)
            if arr.ndim > 1:
                raise ValueError(
                    f"write_series('{group}'): column '{name}' must be a scalar or 1-D, "
                    f"got shape {arr.shape}"
                )
            if arr.dtype.kind not in "biuf":
                raise ValueError(
                    f"write_series('{group}'): column '{name}' must be numeric, got {arr.dtype}"
                )
            values[name] = arr
        if self.cols:
            if set(values) != set(self.cols):
                raise ValueError(
                    f"write_series('{group}'): columns {sorted(values)} differ from the "
                    f"group's columns {sorted(self.cols)}"
                )
            for name, arr in values.items():
                tail = self.cols[name][0].shape[1:]
                if arr.shape != tail:
                    raise ValueError(
                        f"write_series('{group}'): column '{name}' has shape {arr.shape}, "
                        f"earlier rows have {tail}"
                    )
        for name, arr in values.items():
            self.cols.setdefault(name, []).append(arr[None])
        self.rows += 1

    def array(self, name: str) -> np.ndarray:
        blocks = self.cols[name]
        if len(blocks) > 1:
            blocks[:] = [np.concatenate(blocks, axis=0)]
        return blocks[0]

    def truncate_after(self, t_restart: float) -> None:
        """Drop rows whose column ``t`` exceeds ``t_restart`` (no-op without a ``t`` column)."""
        if "t" not in self.cols or self.rows == 0:
            return
        keep = self.array("t") <= t_restart
        for name in self.cols:
            self.cols[name] = [self.array(name)[keep]]
        self.rows = int(keep.sum())


# ---------------------------------------------------------------------------------- writer
class RunWriter:
    """Writes a run's frames, metadata and series to ``<stem>.h5``, crash-safely.

    Args:
        path: the run file ``<stem>.h5``; an existing file is replaced unless ``resume``.
        config_yaml: the resolved config as YAML text (stored as attribute ``config``). With
            ``resume`` it may be None to keep the file's config.
        metadata: extra attributes of ``/`` (``scene``, ``device``, ``dtype``, ``dim`` given here
            override the values inferred from the first frame). Non-scalar objects become JSON.
        fields: state fields written per frame: names of ``ParticleState`` tensors (``x``, ``v``,
            ``p``, ``rho``, ``m``, ``kind``, ``id``) or ``extra.<name>`` for ``state.extra``.
        derived_fields: ``output.fields`` beyond the state's, which the run loop derives and passes
            to :meth:`write_frame` as ``extra_fields`` (``speed`` = |v| [m/s], ``m`` [kg]).
        resume: append to an existing run file (linked or consolidated; a missing file starts a
            new run). Frames and series rows with ``t > t_restart`` are dropped; the first frame
            written then replaces resumed frames with ``t >= state.t``.
        t_restart: restart time [s] (e.g. the checkpoint's ``state.t``); None keeps everything.
        compression: h5py compression for frame datasets (e.g. ``"gzip"``), default none.
        fsync: fsync files and folders before/after each rename (durability across power loss).

    Use as a context manager: a normal exit consolidates; an exception flushes and keeps the
    linked form (still readable).
    """

    def __init__(
        self,
        path: os.PathLike | str,
        *,
        config_yaml: str | None,
        metadata: dict | None = None,
        fields: tuple[str, ...] = DEFAULT_FIELDS,
        derived_fields: tuple[str, ...] = (),
        resume: bool = False,
        t_restart: float | None = None,
        compression: str | None = None,
        fsync: bool = True,
    ) -> None:
        self._path = pathlib.Path(path).absolute()
        if self._path.suffix != ".h5":
            raise ValueError(f"run file must end in .h5, got {self._path}")
        self._stem = self._path.stem
        self._dir = self._path.parent
        self._frames_dir = self._dir / f"{self._stem}.frames"
        self._tmp = self._dir / f"{self._path.name}.tmp"
        self.fields = tuple(fields)
        for name in self.fields:
            if name not in _STATE_FIELDS and not name.startswith("extra."):
                raise ValueError(f"unknown frame field '{name}' (use {_STATE_FIELDS} or extra.*)")
        self.derived_fields = tuple(derived_fields)
        self._compression = compression
        self._fsync = fsync
        self._frames: list[_Frame] = []
        self._series: dict[str, _Series] = {}
        self._n_resumed = 0  # leading frames that came from the file being resumed
        self._unlink_after_write: list[pathlib.Path] = []
        self._closed = False
        self._dir.mkdir(parents=True, exist_ok=True)

        metadata = dict(metadata or {})
        self._explicit = {k for k in ("device", "dtype", "dim", "scene") if k in metadata}
        attrs: dict = {}
        if resume and self._path.exists():
            attrs = self._load_existing(t_restart)
            if t_restart is not None:
                prev = np.atleast_1d(np.asarray(attrs.get("restarts", []), dtype=np.float64))
                attrs["restarts"] = np.append(prev, float(t_restart))
        else:
            if config_yaml is None:
                raise ValueError("config_yaml is required for a new run file")
            attrs["scene"] = ""
        if config_yaml is not None:
            attrs["config"] = config_yaml
        attrs.update(
            torchsph_version=torchsph_version(),
            torch_version=str(torch.__version__),
            h5py_version=h5py.__version__,
            hdf5_version=h5py.version.hdf5_version,
        )
        attrs.update(metadata)
        self._attrs = {k: _attr_value(v) for k, v in attrs.items()}

        self._tmp.unlink(missing_ok=True)
        self._write_main()
        for stale in self._unlink_after_write:
            stale.unlink(missing_ok=True)
        if not self._frames:
            # A new run (or nothing kept): stale frame files belong to no listed frame.
            shutil.rmtree(self._frames_dir, ignore_errors=True)
        self._frames_dir.mkdir(exist_ok=True)
        for stale in self._frames_dir.glob("*.tmp"):
            stale.unlink(missing_ok=True)

    @classmethod
    def open_existing(
        cls,
        path: os.PathLike | str,
        *,
        t_restart: float | None = None,
        config_yaml: str | None = None,
        metadata: dict | None = None,
        fields: tuple[str, ...] = DEFAULT_FIELDS,
        **kwargs,
    ) -> RunWriter:
        """Resume ``path`` (see ``resume``/``t_restart``); keeps the file's config if None."""
        return cls(
            path,
            config_yaml=config_yaml,
            metadata=metadata,
            fields=fields,
            resume=True,
            t_restart=t_restart,
            **kwargs,
        )

    # ------------------------------------------------------------------ properties
    @property
    def path(self) -> pathlib.Path:
        """The main run file ``<stem>.h5``."""
        return self._path

    @property
    def frames_dir(self) -> pathlib.Path:
        """The folder of per-frame files used until consolidation."""
        return self._frames_dir

    @property
    def n_frames(self) -> int:
        return len(self._frames)

    @property
    def times(self) -> list[float]:
        """Times [s] of the frames listed so far."""
        return [f.t for f in self._frames]

    # ------------------------------------------------------------------ writing
    def write_frame(self, state, extra_fields: dict[str, torch.Tensor] | None = None) -> int:
        """Write ``state`` (its ``fields`` plus ``extra_fields``, each (N, ...)) at ``state.t``.

        Tensors are moved to CPU numpy; ``kind`` is stored as int8 and ``id`` as int64.
        Returns the frame index k (group ``/frames/<k>``).
        """
        self._check_open()
        t = float(state.t)
        data = self._frame_data(state, extra_fields or {})
        self._drop_frames_from(t)
        k = len(self._frames)
        name = _frame_name(k)
        rel = self._frame_file(name)
        dst = self._dir / rel

        def fill(f: h5py.File) -> None:
            g = f.create_group(_FRAME_GROUP)
            g.attrs["t"] = t
            for key, (arr, attrs) in pad_vectors(data, int(state.x.shape[1])).items():
                g.create_dataset(key, data=arr, compression=self._compression).attrs.update(attrs)

        write_h5_atomic(dst, fill, fsync=self._fsync)
        self._frames.append(_Frame(name=name, t=t, file=rel, obj=_FRAME_GROUP))
        self._infer_attrs(state)
        self._write_main()
        return k

    def write_series(self, group: str, row: dict) -> None:
        """Append one row (column name -> scalar or 1-D array/tensor) to series ``/<group>``.

        Buffered: rows reach the file at the next ``write_frame``, ``flush`` or ``close``.
        All rows of a group must have the same columns and per-column shapes.
        """
        self._check_open()
        group = self._group_name(group)
        self._series.setdefault(group, _Series()).append(group, row)

    def flush(self) -> None:
        """Rewrite the main file with all frames and series rows so far (while an exception
        is handled, a full disk keeps the previous main file and does not mask it)."""
        self._check_open()
        try:
            self._write_main()
        except DiskFullError:
            if sys.exc_info()[1] is None:
                raise

    def close(self, consolidate: bool = True, *, xdmf: bool = True) -> pathlib.Path:
        """Finish the run and return the path of the run file.

        ``consolidate``: copy all frames into one self-contained ``<stem>.h5`` and delete
        ``<stem>.frames/`` (otherwise the linked form stays). ``xdmf``: write ``<stem>.xdmf``.
        """
        if self._closed:
            return self._path
        if consolidate and self._room_to_consolidate():
            self._consolidate()
        else:
            self._write_main()
        self._closed = True
        if xdmf:
            write_xdmf(self._path, fsync=self._fsync)
        return self._path

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            try:
                self.close(consolidate=False)
            except Exception as err:  # do not mask the original exception
                warnings.warn(f"RunWriter: flushing {self._path} failed: {err}", stacklevel=2)
        return False

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"RunWriter for {self._path} is closed")

    @staticmethod
    def _group_name(group: str) -> str:
        name = group.strip("/")
        if not name or name.split("/")[0] == "frames":
            raise ValueError(f"invalid series group {group!r} (empty or under /frames)")
        return name

    def _frame_data(self, state, extra_fields: dict) -> dict[str, np.ndarray]:
        data: dict[str, np.ndarray] = {}
        for name in self.fields:
            if name.startswith("extra."):
                key = name[len("extra.") :]
                if key not in state.extra:
                    raise ValueError(f"frame field '{name}': state.extra has no '{key}'")
                data[name] = _to_numpy(state.extra[key])
            else:
                data[name] = _to_numpy(getattr(state, name))
        if "kind" in data:
            data["kind"] = data["kind"].astype(np.int8, copy=False)
        if "id" in data:
            data["id"] = data["id"].astype(np.int64, copy=False)
        n = int(state.x.shape[0])
        for name, value in extra_fields.items():
            if name in data or not name or "/" in name:
                raise ValueError(f"extra frame field '{name}' is invalid or clashes with a field")
            data[name] = _to_numpy(value)
        for name, arr in data.items():
            if arr.ndim == 0 or arr.shape[0] != n:
                raise ValueError(f"frame field '{name}' has shape {arr.shape}, expected ({n}, ...)")
        return data

    def _infer_attrs(self, state) -> None:
        inferred = {
            "device": str(state.x.device),
            "dtype": str(state.x.dtype).removeprefix("torch."),
            "dim": int(state.x.shape[1]),
        }
        for key, value in inferred.items():
            if key not in self._explicit:
                self._attrs[key] = value

    def _frame_file(self, name: str) -> str:
        """A file name for a new frame that no listed frame uses (relative to the main file)."""
        used = {f.file for f in self._frames}
        rel, i = f"{self._stem}.frames/{name}.h5", 0
        while rel in used:
            i += 1
            rel = f"{self._stem}.frames/{name}-{i}.h5"
        return rel

    def _drop_frames_from(self, t: float) -> None:
        """Keep time order: resumed frames at or after ``t`` are replaced; otherwise t must grow."""
        session = self._frames[self._n_resumed :]
        if session and session[-1].t > t:
            raise ValueError(
                f"write_frame: t = {t!r} is earlier than frame t = {session[-1].t!r} "
                f"written by this writer (frames must be in time order)"
            )
        cut = next((i for i, f in enumerate(self._frames[: self._n_resumed]) if f.t >= t), None)
        if cut is not None:
            self._truncate_frames(cut)

    def _truncate_frames(self, keep: int) -> None:
        """List only the first ``keep`` frames, then delete files no frame references."""
        dropped = self._frames[keep:]
        del self._frames[keep:]
        self._n_resumed = min(self._n_resumed, keep)
        self._write_main()
        used = {f.file for f in self._frames}
        for f in dropped:
            if f.file not in used:
                (self._dir / f.file).unlink(missing_ok=True)

    def _write_root(self, f: h5py.File) -> None:
        for key, value in self._attrs.items():
            f.attrs[key] = value

    def _write_series_into(self, f: h5py.File) -> None:
        for group, series in self._series.items():
            g = f.require_group(group)
            for name in series.cols:
                arr = series.array(name)
                g.create_dataset(
                    name,
                    data=arr,
                    maxshape=(None,) + arr.shape[1:],
                    chunks=(_SERIES_CHUNK_ROWS,) + arr.shape[1:],
                )

    def _write_main(self) -> None:
        """Rewrite the linked main file to ``<stem>.h5.tmp`` and replace ``<stem>.h5``."""

        def fill(f: h5py.File) -> None:
            self._write_root(f)
            frames = f.create_group("frames")
            for fr in self._frames:
                frames[fr.name] = h5py.ExternalLink(fr.file, fr.obj)
            self._write_series_into(f)

        write_h5_atomic(self._path, fill, fsync=self._fsync)

    def _room_to_consolidate(self) -> bool:
        """Room for the consolidated copy (frame and main files + 10% + 1 MiB)? If not, a
        warning says so and the linked form stays."""
        files = {self._dir / fr.file for fr in self._frames} | {self._path}
        needed, free = space_for_copy(files, self._dir)
        if free is None or free >= needed:
            return True
        warnings.warn(
            f"{self._path} not consolidated: about {needed} bytes needed, {free} free; the "
            f"linked form ({self._path.name} + {self._frames_dir.name}/) holds every frame",
            stacklevel=3,
        )
        return False

    def _consolidate(self) -> None:
        """Write a self-contained ``<stem>.h5`` (tmp + replace), then delete the frames folder.
        A full disk meanwhile removes the temporary file and keeps the linked form."""
        sources: dict[str, h5py.File] = {}
        try:
            with h5py.File(self._tmp, "w") as f:
                self._write_root(f)
                frames = f.create_group("frames")
                for fr in self._frames:
                    src = sources.get(fr.file)
                    if src is None:
                        src = sources[fr.file] = h5py.File(self._dir / fr.file, "r")
                    src.copy(src[fr.obj], frames, name=fr.name)
                self._write_series_into(f)
        except Exception as exc:
            self._tmp.unlink(missing_ok=True)
            if not is_full(exc):
                raise
            self._write_main()
            raise DiskFullError(self._tmp, None, free_bytes(self._dir), "consolidating") from exc
        finally:
            for src in sources.values():
                src.close()
        atomic_replace(self._tmp, self._path, fsync=self._fsync)
        shutil.rmtree(self._frames_dir, ignore_errors=True)

    def _load_existing(self, t_restart: float | None) -> dict:
        """Read frames, series and root attributes of the run file being resumed."""
        frames: list[_Frame] = []
        consolidated: list[str] = []
        with h5py.File(self._path, "r") as f:
            attrs = dict(f.attrs)
            if "frames" not in f:
                raise ValueError(f"cannot resume {self._path}: it has no /frames group")
            group = f["frames"]
            for name in sort_frame_names(group.keys()):
                link = group.get(name, getlink=True)
                try:
                    t = float(group[name].attrs["t"])
                except (KeyError, OSError, RuntimeError) as err:
                    warnings.warn(
                        f"resume {self._path}: skipping unreadable frame {name}: {err}",
                        stacklevel=3,
                    )
                    continue
                if isinstance(link, h5py.ExternalLink):
                    frames.append(_Frame(name, t, link.filename, link.path))
                else:
                    consolidated.append(name)
                    frames.append(_Frame(name, t, "", f"/frames/{name}"))

            def visit(gname: str, obj) -> None:
                if isinstance(obj, h5py.Dataset) and gname.split("/")[0] != "frames":
                    parent, _, col = gname.rpartition("/")
                    if parent:
                        s = self._series.setdefault(parent, _Series())
                        s.cols[col] = [obj[()]]
                        s.rows = obj.shape[0]

            f.visititems(visit)
        for s in self._series.values():
            lengths = {s.cols[c][0].shape[0] for c in s.cols}
            if len(lengths) != 1:
                raise ValueError(f"cannot resume {self._path}: series columns differ in length")

        if consolidated:
            # Set the consolidated file aside as <stem>.frames/base.h5 and link into it. Any
            # frames folder here is a leftover (a consolidated file references none).
            shutil.rmtree(self._frames_dir, ignore_errors=True)
            self._frames_dir.mkdir()
            base = self._frames_dir / _BASE_NAME
            try:
                os.link(self._path, base)
            except OSError:
                tmp = base.with_name(base.name + ".tmp")
                shutil.copyfile(self._path, tmp)
                atomic_replace(tmp, base, fsync=self._fsync)
            rel = f"{self._stem}.frames/{_BASE_NAME}"
            for fr in frames:
                if not fr.file:
                    fr.file = rel
        # Renumber names 0..n-1 (names are positions in time order).
        for k, fr in enumerate(frames):
            fr.name = _frame_name(k)

        dropped: list[_Frame] = []
        if t_restart is not None:
            dropped = [fr for fr in frames if fr.t > t_restart]
            frames = [fr for fr in frames if fr.t <= t_restart]
            for s in self._series.values():
                s.truncate_after(float(t_restart))
        self._frames = frames
        self._n_resumed = len(frames)
        used = {fr.file for fr in frames}
        # Deleted only once the rewritten main file no longer lists them.
        self._unlink_after_write = [self._dir / fr.file for fr in dropped if fr.file not in used]
        return attrs
