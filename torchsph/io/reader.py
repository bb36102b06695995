"""Reading run files written by ``RunWriter`` (linked or consolidated form).

The open file is a consistent snapshot: a running writer replaces ``<stem>.h5`` atomically, so
an open ``RunFile`` keeps seeing the version it opened.
"""

from __future__ import annotations

import os
import pathlib

import h5py
import numpy as np

from .files import sort_frame_names

__all__ = ["RunFile"]


def _plain(value):
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return value


class RunFile:
    """Read-only view of a run file ``<stem>.h5``; use as a context manager.

    Raises FileNotFoundError if ``path`` is missing and ValueError if it is not an HDF5 file or
    has no ``/frames`` group.
    """

    def __init__(self, path: os.PathLike | str) -> None:
        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"run file {self.path} does not exist")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as err:
            raise ValueError(f"{self.path} is not a readable HDF5 file: {err}") from err
        if "frames" not in self._f:
            self._f.close()
            raise ValueError(f"{self.path} has no /frames group; not a torchsph run file")
        self._names = sort_frame_names(self._f["frames"].keys())

    # ------------------------------------------------------------------ frames
    def frames(self) -> list[str]:
        """Frame group names in time order (``"000000"``, ...)."""
        return list(self._names)

    @property
    def n_frames(self) -> int:
        return len(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def _group(self, k: int | str) -> h5py.Group:
        name = self._names[k] if isinstance(k, (int, np.integer)) else str(k)
        try:
            return self._f["frames"][name]
        except KeyError as err:
            if name in self._names:
                link = self._f["frames"].get(name, getlink=True)
                target = getattr(link, "filename", "?")
                raise ValueError(
                    f"{self.path}: frame {name} links to {target}, which cannot be read"
                ) from err
            raise KeyError(f"{self.path} has no frame {name!r}") from err

    def times(self) -> np.ndarray:
        """Frame times [s], (n_frames,) float64."""
        return np.array([float(self._group(n).attrs["t"]) for n in self._names], dtype=np.float64)

    def frame(self, k: int | str) -> dict:
        """Frame ``k`` (index, negative allowed, or name): dataset name -> numpy array, + ``t``."""
        g = self._group(k)
        out: dict = {name: ds[()] for name, ds in g.items() if isinstance(ds, h5py.Dataset)}
        out["t"] = float(g.attrs["t"])
        return out

    def is_linked(self) -> bool:
        """True for the in-run form (frames are external links), False once consolidated."""
        group = self._f["frames"]
        return any(isinstance(group.get(n, getlink=True), h5py.ExternalLink) for n in self._names)

    # ------------------------------------------------------------------ metadata, series
    @property
    def attrs(self) -> dict:
        """Attributes of ``/`` (config, versions, device, dtype, scene, dim, metadata)."""
        return {k: _plain(v) for k, v in self._f.attrs.items()}

    @property
    def config(self) -> str:
        """The resolved config as YAML text ('' if absent)."""
        return str(_plain(self._f.attrs.get("config", "")))

    def series_groups(self) -> list[str]:
        """Names of the series groups (e.g. ``solver``, ``probes``)."""
        found: list[str] = []

        def visit(name: str, obj) -> None:
            if isinstance(obj, h5py.Dataset) and name.split("/")[0] != "frames":
                parent = name.rpartition("/")[0]
                if parent and parent not in found:
                    found.append(parent)

        self._f.visititems(visit)
        return sorted(found)

    def series(self, group: str) -> dict[str, np.ndarray]:
        """Series ``/<group>``: column name -> array, (n_rows,) or (n_rows, k)."""
        name = group.strip("/")
        if name not in self._f or not isinstance(self._f[name], h5py.Group) or name == "frames":
            raise KeyError(
                f"{self.path} has no series group {group!r}; available: {self.series_groups()}"
            )
        g = self._f[name]
        return {k: ds[()] for k, ds in g.items() if isinstance(ds, h5py.Dataset)}

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> RunFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
