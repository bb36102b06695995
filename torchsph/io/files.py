"""File helpers of the output layer (a leaf of ``torchsph.io``): atomic replace with fsync,
atomic writes of a finished byte image or text that fail cleanly on a full disk
(:class:`DiskFullError`), frame-name order, the package version recorded in every file."""

from __future__ import annotations

import errno
import math
import os
import pathlib
import shutil
import sys
from importlib import metadata as importlib_metadata

import h5py

from ..errors import SimulationError

#: errno values that mean "no room": no space, quota exceeded, file too large
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


class DiskFullError(SimulationError):
    """An output file could not be written for lack of space (exit 3 at the CLI): ``path``,
    ``needed`` [bytes] (None when unknown) and ``free`` [bytes] on its file system. The
    temporary file is removed; the file at ``path`` (if any) is the previous, complete one."""

    def __init__(self, path, needed: int | None, free: int | None, reason: str = ""):
        self.path, self.needed, self.free = pathlib.Path(path), needed, free
        need = f"{needed} bytes needed" if needed is not None else "size unknown"
        have = f", {free} bytes free" if free is not None else ""
        why = f" ({reason})" if reason else ""
        super().__init__(f"no space left on device writing {self.path}: {need}{have}{why}")


def free_bytes(directory: os.PathLike | str) -> int | None:
    """Bytes available to this user on the file system holding ``directory`` (None: unknown)."""
    try:
        return shutil.disk_usage(os.fspath(directory)).free
    except OSError:
        return None


def space_for_copy(paths, directory) -> tuple[int, int | None]:
    """(bytes a copy of the files ``paths`` needs, + 10% + 1 MiB; bytes free in ``directory``)."""
    return int(1.1 * sum(pathlib.Path(p).stat().st_size for p in paths)) + 2**20, free_bytes(
        directory
    )


def is_full(exc: BaseException) -> bool:
    """Whether ``exc`` (or an exception it was raised from) is a full-disk OSError."""
    seen = 0
    while exc is not None and seen < 16:
        if isinstance(exc, DiskFullError) or (
            isinstance(exc, OSError) and exc.errno in FULL_ERRNOS
        ):
            return True
        if "errno = 28" in str(exc) or "No space left on device" in str(exc):  # HDF5's text
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def write_bytes_atomic(path: os.PathLike | str, data, *, fsync: bool = True) -> pathlib.Path:
    """Write the finished image ``data`` (bytes-like) to ``<path>.tmp``, fsync and replace
    ``path``. A full disk raises :class:`DiskFullError` (bytes needed and free), any error
    removes the temporary file, so ``path`` stays the previous complete file or absent."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    view = memoryview(data)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            done = 0
            while done < len(view):
                done += os.write(fd, view[done:])
            if fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno in FULL_ERRNOS:
            raise DiskFullError(
                path, len(view), free_bytes(path.parent), os.strerror(exc.errno)
            ) from exc
        raise
    if fsync:
        fsync_dir(path.parent)
    return path


def write_text_atomic(path: os.PathLike | str, text: str) -> pathlib.Path:
    """:func:`write_bytes_atomic` of UTF-8 ``text`` (its folder created): a run folder's small
    files (``config_resolved.yaml``, the ``.hydra/`` record), :class:`DiskFullError` on a
    full disk like every other output."""
    path = pathlib.Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        if exc.errno in FULL_ERRNOS:
            raise DiskFullError(path, None, free_bytes(path.parent.parent), "mkdir") from exc
        raise
    return write_bytes_atomic(path, text.encode("utf-8"))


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


def write_h5_atomic(path: os.PathLike | str, fill, *, fsync: bool = True) -> pathlib.Path:
    """Build an HDF5 file in memory (``fill(f)`` on an ``h5py.File`` with the core driver, no
    backing store) and write its image with :func:`write_bytes_atomic`: the HDF5 library never
    sees a failed write, so a full disk is one clean :class:`DiskFullError`."""
    path = pathlib.Path(path)
    f = h5py.File(path.with_name(path.name + ".mem"), "w", driver="core", backing_store=False)
    try:
        fill(f)
        f.flush()
        image = f.id.get_file_image()
    finally:
        f.close()
    return write_bytes_atomic(path, image, fsync=fsync)


def sort_frame_names(names) -> list[str]:
    """Frame group names in time order (numeric names first, by value)."""
    return sorted(names, key=lambda s: (int(s), s) if s.isdigit() else (math.inf, s))
