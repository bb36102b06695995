"""File helpers of the output layer (a leaf of ``torchsph.io``): atomic replace with fsync,
frame-name order, the package version recorded in every file."""

from __future__ import annotations

import math
import os
import pathlib
import sys
from importlib import metadata as importlib_metadata


def torchsph_version() -> str:
    """The installed torchsph version, or ``torchsph.__version__``, or ``"unknown"``."""
    try:
        return importlib_metadata.version("torchsph")
    except importlib_metadata.PackageNotFoundError:
        pkg = sys.modules.get("torchsph")
        return str(getattr(pkg, "__version__", "unknown"))


def fsync_dir(directory: os.PathLike | str) -> None:
    """fsync a directory so a rename in it is durable (no-op where unsupported)."""
    try:
        fd = os.open(os.fspath(directory), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: os.PathLike | str) -> None:
    fd = os.open(os.fspath(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_replace(tmp: os.PathLike | str, dst: os.PathLike | str, *, fsync: bool = True) -> None:
    """Move the finished file ``tmp`` over ``dst`` atomically (fsync file, rename, fsync dir)."""
    if fsync:
        _fsync_file(tmp)
    os.replace(tmp, dst)
    if fsync:
        fsync_dir(pathlib.Path(dst).parent)


def sort_frame_names(names) -> list[str]:
    """Frame group names in time order (numeric names first, by value)."""
    return sorted(names, key=lambda s: (int(s), s) if s.isdigit() else (math.inf, s))
