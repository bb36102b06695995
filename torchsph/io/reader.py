"""The one reader of run files written by ``RunWriter`` (linked or consolidated, one or per rank).

``RunFile(path)`` opens, read-only:

- a run file ``<stem>.h5``;
- a run folder: its run file, or else its per-rank set ``<stem>.rank<r>.h5``;
- the XDMF sidecar ``<stem>.xdmf``: the run file beside it, or the per-rank set it assembles.

A per-rank set is assembled: frames are the ranks' parts concatenated and ordered by the global
particle id ``id`` (the layout of a gathered run file), series and root attributes come from
rank 0's file (the only one that records series). One rank's file opened alone is flagged:
``rank`` is that rank and its frames hold that rank's particles only.

Padded vectors: a 2-D run file stores its vector fields (``v``, any (N, 2) field but ``x``) as
(N, 3) with z = 0 and the dataset attribute ``components`` = 2 (ParaView's Glyph needs three
components; see :mod:`torchsph.io.xdmf`). Every read here gives the first ``components``
columns: (N, 2) as written, for files written before the padding too (no attribute).

The open file is a consistent snapshot: a running writer replaces ``<stem>.h5`` atomically, so
an open ``RunFile`` keeps seeing the version it opened. Frames are read lazily, field by field.

Errors: ``RunFileError`` (a ``ValueError``) names the path and what is wrong with it (no HDF5
signature, truncated or corrupt, no ``/frames``, a frame that cannot be read);
``RunFileNotFoundError`` (also a ``FileNotFoundError``) a path that does not exist or a folder
without a run file. A missing frame or series group is a ``KeyError``.
"""

from __future__ import annotations

import math
import os
import pathlib
import re
import warnings

import h5py
import numpy as np
import yaml

from .files import sort_frame_names

__all__ = ["COMPONENTS", "RunFile", "RunFileError", "RunFileNotFoundError", "run_paths"]

COMPONENTS = "components"  # dataset attribute: the meaningful columns of a padded vector
_RANK_FILE = re.compile(r"^(?P<stem>.+)\.rank(?P<rank>\d+)\.h5$")


class RunFileError(ValueError):
    """A run file (or folder) that cannot be read; ``path`` and ``problem`` say which and why."""

    def __init__(self, path: os.PathLike | str, problem: str) -> None:
        self.path = pathlib.Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class RunFileNotFoundError(RunFileError, FileNotFoundError):
    """The run file or folder does not exist, or a folder holds no run file."""


def _plain(value):
    """An attribute value as plain Python: bytes decoded, 0-d arrays unwrapped."""
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return value


def _rank_set(folder: pathlib.Path, stem: str | None = None) -> list[pathlib.Path]:
    """The per-rank files ``<stem>.rank<r>.h5`` of ``folder`` in rank order (the first stem)."""
    found = [
        (m["stem"], int(m["rank"]), p)
        for p in folder.glob("*.h5")
        if (m := _RANK_FILE.match(p.name))
    ]
    if stem is None and found:
        stem = min(s for s, _, _ in found)
    return [p for _, _, p in sorted(f for f in found if f[0] == stem)]


def run_paths(path: os.PathLike | str) -> list[pathlib.Path]:
    """The HDF5 file(s) of the run at ``path``: one run file, or a per-rank set in rank order.

    A folder gives its first run file (by name) or else its per-rank set; ``<stem>.xdmf`` gives
    ``<stem>.h5`` beside it or else the per-rank set ``<stem>.rank<r>.h5``; a file gives itself.
    Raises ``RunFileNotFoundError`` where there is none.
    """
    path = pathlib.Path(path)
    if not path.exists():
        raise RunFileNotFoundError(path, "run file not found (does not exist)")
    if path.is_dir():
        plain = sorted(p for p in path.glob("*.h5") if not _RANK_FILE.match(p.name))
        found = plain[:1] or _rank_set(path)
        if not found:
            raise RunFileNotFoundError(path, "no .h5 run file in this folder")
        return found
    if path.suffix.lower() == ".xdmf":
        beside = path.with_suffix(".h5")
        found = [beside] if beside.exists() else _rank_set(path.parent, path.stem)
        if not found:
            raise RunFileNotFoundError(path, f"neither {beside.name} nor per-rank files beside it")
        return found
    return [path]


def _open_h5(path: pathlib.Path) -> h5py.File:
    """``path`` opened read-only (without file locking where a live writer holds the lock)."""
    if not h5py.is_hdf5(path):
        raise RunFileError(
            path, "not a readable HDF5 file: no HDF5 signature (not an HDF5 file, or empty)"
        )
    try:
        return h5py.File(path, "r")
    except OSError:
        try:
            return h5py.File(path, "r", locking=False)
        except (OSError, TypeError) as err:
            raise RunFileError(
                path, f"not a readable HDF5 file: truncated or corrupt ({err})"
            ) from err


def _frame_time(g: h5py.Group) -> float:
    """Attribute ``t`` of a frame group [s]; NaN where it is missing or not a number."""
    try:
        return float(np.asarray(g.attrs.get("t", np.nan)).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        return math.nan


class _Part:
    """One HDF5 file of a run: its frame groups, resolved on demand (external links too)."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = path
        self.file = _open_h5(path)
        self.linked: dict[str, h5py.Group] = {}  # frames resolved by hand (no locking)
        self._files: list[h5py.File] = []
        if not isinstance(self.file.get("frames"), h5py.Group):
            self.close()
            raise RunFileError(path, "no /frames group; not a torchsph run file")
        self.names = sort_frame_names(self.file["frames"].keys())

    def group(self, name: str) -> h5py.Group | None:
        """The frame group ``name``; None where its link target cannot be read."""
        frames = self.file["frames"]
        try:
            return frames[name]
        except (KeyError, OSError):
            link = frames.get(name, getlink=True)
        if name in self.linked:
            return self.linked[name]
        if not isinstance(link, h5py.ExternalLink):
            return None
        target = pathlib.Path(link.filename)
        target = target if target.is_absolute() else self.path.parent / target
        try:  # a frame file a live writer still holds: open it without locking
            f = h5py.File(target, "r", locking=False)
        except (OSError, TypeError):
            return None
        self._files.append(f)
        g = f.get(link.path)
        if not isinstance(g, h5py.Group):
            return None
        self.linked[name] = g
        return g

    def link_target(self, name: str) -> str:
        return getattr(self.file["frames"].get(name, getlink=True), "filename", "?")

    def close(self) -> None:
        for f in self._files:
            f.close()
        self.file.close()


def _scene_from_config(text: str) -> str | None:
    """``scene.name`` (or a plain ``scene: NAME``) of the resolved config YAML."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        m = re.search(r"^scene:\s*\n(?:[ \t]+.*\n)*?[ \t]+name:\s*['\"]?([^'\"\n#]+)", text, re.M)
        return m.group(1).strip() if m else None
    sc = data.get("scene") if isinstance(data, dict) else None
    if isinstance(sc, dict) and sc.get("name"):
        return str(sc["name"])
    return sc if isinstance(sc, str) and sc else None


class RunFile:
    """Read-only view of a run (see the module docstring for what ``path`` may be).

    Use as a context manager. ``skip_unreadable=True`` leaves out, with a warning, frames whose
    link target cannot be read (a frame still being written) or that have no ``x``.
    Raises ``RunFileNotFoundError`` / ``RunFileError`` (see the module docstring).
    """

    def __init__(self, path: os.PathLike | str, *, skip_unreadable: bool = False) -> None:
        paths = run_paths(path)
        self.paths: tuple[pathlib.Path, ...] = tuple(paths)
        self.path: pathlib.Path = paths[0]
        self._parts: list[_Part] = []
        try:
            for p in paths:
                self._parts.append(_Part(p))
            names = self._parts[0].names
            for part in self._parts[1:]:
                if sorted(part.names) != sorted(names):
                    raise RunFileError(part.path, f"frames differ from {paths[0].name}'s")
            if skip_unreadable:
                names = [n for n in names if self._readable(n)]
        except BaseException:
            self.close()
            raise
        self._names = names

    # ------------------------------------------------------------------ frames
    def _readable(self, name: str) -> bool:
        groups = [part.group(name) for part in self._parts]
        if all(g is not None and "x" in g for g in groups):
            return True
        warnings.warn(f"skipping unreadable frame /frames/{name}", stacklevel=3)
        return False

    def frames(self) -> list[str]:
        """Frame group names in time order (``"000000"``, ...)."""
        return list(self._names)

    @property
    def n_frames(self) -> int:
        return len(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def _name(self, k: int | str) -> str:
        name = self._names[k] if isinstance(k, (int, np.integer)) else str(k)
        if name not in self._names:
            raise KeyError(f"{self.path} has no frame {name!r}")
        return name

    def _groups(self, name: str, n_parts: int | None = None) -> list[h5py.Group]:
        """Frame ``name``'s group in each part (the first ``n_parts`` only, where given)."""
        groups = []
        for part in self._parts[:n_parts]:
            g = part.group(name)
            if g is None:
                raise RunFileError(
                    part.path,
                    f"frame {name} links to {part.link_target(name)}, which cannot be read",
                )
            groups.append(g)
        return groups

    def times(self) -> np.ndarray:
        """Frame times [s], (n_frames,) float64 (NaN for a frame without ``t``)."""
        return np.array([_frame_time(self._groups(n, 1)[0]) for n in self._names], dtype=np.float64)

    def frame_fields(
        self, k: int | str, *, stored: bool = False
    ) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Datasets of frame ``k``, not read: name -> (shape, dtype); rows summed over ranks.
        Padded vectors have their ``components`` columns, or with ``stored=True`` the
        columns in the file (3)."""
        groups = self._groups(self._name(k))
        out = {}
        for name, ds in groups[0].items():
            if isinstance(ds, h5py.Dataset):
                shape = ds.shape
                if ds.ndim and len(groups) > 1:
                    shape = (sum(g[name].shape[0] for g in groups), *shape[1:])
                if not stored and ds.ndim == 2 and COMPONENTS in ds.attrs:
                    shape = (shape[0], int(ds.attrs[COMPONENTS]))
                out[name] = (shape, ds.dtype)
        return out

    def _read(self, name: str, groups: list[h5py.Group], field: str) -> np.ndarray:
        """Dataset ``field`` of frame ``name``, ranks concatenated, padding dropped."""
        try:
            parts = []
            for g in groups:
                ds = g[field]
                if ds.ndim == 2 and COMPONENTS in ds.attrs:
                    parts.append(np.ascontiguousarray(ds[()][:, : int(ds.attrs[COMPONENTS])]))
                else:
                    parts.append(ds[()])
        except (KeyError, OSError) as err:
            raise RunFileError(self.path, f"frame {name}: cannot read {field!r} ({err})") from err
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def frame(self, k: int | str, fields=None) -> dict:
        """Frame ``k`` (index, negative allowed, or name): dataset name -> numpy array, + ``t``.

        ``fields`` limits it to those names (the ones the frame lacks are absent). A per-rank
        set's frame is its ranks' rows in global ``id`` order (rank order without ``id``).
        """
        name = self._name(k)
        groups = self._groups(name)
        have = [n for n, ds in groups[0].items() if isinstance(ds, h5py.Dataset)]
        want = have if fields is None else [f for f in fields if f in have]
        out: dict = {f: self._read(name, groups, f) for f in want}
        if len(groups) > 1 and "id" in have:
            ids = out["id"] if "id" in out else self._read(name, groups, "id")
            order = np.argsort(ids, kind="stable")
            out = {
                f: a[order] if a.ndim and a.shape[0] == ids.shape[0] else a for f, a in out.items()
            }
        out["t"] = _frame_time(groups[0])
        return out

    def is_linked(self) -> bool:
        """True for the in-run form (frames are external links), False once consolidated."""
        for part in self._parts:
            group = part.file["frames"]
            if any(isinstance(group.get(n, getlink=True), h5py.ExternalLink) for n in self._names):
                return True
        return False

    # ------------------------------------------------------------------ metadata
    @property
    def attrs(self) -> dict:
        """Attributes of ``/`` (config, versions, device, dtype, scene, dim, metadata)."""
        return {k: _plain(v) for k, v in self._parts[0].file.attrs.items()}

    @property
    def config(self) -> str:
        """The resolved config as YAML text ('' if absent)."""
        return str(_plain(self._parts[0].file.attrs.get("config", "")))

    @property
    def scene(self) -> str:
        """The scene's name: attribute ``scene``, else ``scene.name`` of the config, else the stem."""
        attrs = self._parts[0].file.attrs
        name = _plain(attrs.get("scene"))
        if name:
            return str(name)
        return (_scene_from_config(self.config) if self.config else None) or self.stem

    @property
    def dim(self) -> int | None:
        """2 or 3: attribute ``dim``, else the columns of the first frame's ``x`` (None: no frame)."""
        try:
            dim = int(np.asarray(self._parts[0].file.attrs.get("dim")).reshape(-1)[0])
        except (TypeError, ValueError, IndexError):
            dim = None
        if dim in (2, 3) or not self._names:
            return dim
        return int(self.frame_fields(0)["x"][0][1])

    @property
    def stem(self) -> str:
        """The run's file stem (``dam_break`` for ``dam_break.h5`` and its per-rank set)."""
        m = _RANK_FILE.match(self.path.name)
        return m["stem"] if m and len(self.paths) > 1 else self.path.stem

    @property
    def ranks(self) -> int:
        """Number of files assembled (1 unless a per-rank set)."""
        return len(self._parts)

    @property
    def rank(self) -> int | None:
        """The rank of a per-rank file opened alone (its frames hold that rank's particles
        only); None for a whole run (one file, or an assembled per-rank set)."""
        r = self._parts[0].file.attrs.get("rank")
        return None if r is None or len(self._parts) > 1 else int(_plain(r))

    # ------------------------------------------------------------------ series
    def series_groups(self) -> list[str]:
        """Names of the series groups (e.g. ``solver``, ``probes``)."""
        found: list[str] = []

        def visit(name: str, obj) -> None:
            if isinstance(obj, h5py.Dataset) and name.split("/")[0] != "frames":
                parent = name.rpartition("/")[0]
                if parent and parent not in found:
                    found.append(parent)

        self._parts[0].file.visititems(visit)
        return sorted(found)

    def has_series(self, group: str) -> bool:
        """Whether series group ``/<group>`` exists."""
        name = group.strip("/")
        return name != "frames" and isinstance(self._parts[0].file.get(name), h5py.Group)

    def _series_group(self, group: str) -> h5py.Group:
        if not self.has_series(group):
            raise KeyError(
                f"{self.path} has no series group {group!r}; available: {self.series_groups()}"
            )
        return self._parts[0].file[group.strip("/")]

    def series(self, group: str) -> dict[str, np.ndarray]:
        """Series ``/<group>``: column name -> array, (n_rows,) or (n_rows, k)."""
        g = self._series_group(group)
        try:
            return {k: ds[()] for k, ds in g.items() if isinstance(ds, h5py.Dataset)}
        except OSError as err:
            raise RunFileError(self.path, f"series /{group}: cannot be read ({err})") from err

    def series_units(self, group: str) -> dict[str, str]:
        """Attribute ``units`` of the columns of ``/<group>`` that carry one."""
        g = self._series_group(group)
        units = {k: _plain(ds.attrs.get("units")) for k, ds in g.items()}
        return {k: str(u) for k, u in units.items() if u is not None}

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        for part in self._parts:
            part.close()

    def __enter__(self) -> RunFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
