"""XDMF sidecar so ParaView/VisIt open a run file as a time series of point clouds.

``write_xdmf(run.h5)`` writes ``run.xdmf`` beside it: a temporal collection with one Uniform grid
per frame (``Polyvertex`` topology, ``XY``/``XYZ`` geometry from ``x``, ``Time`` = frame ``t``)
and one node-centred Attribute per other frame dataset of N rows: (N,) -> Scalar, (N, dim) ->
Vector, other (N, k) -> Matrix. Data items reference ``<file name>:/frames/<k>/<field>``, the same
path in the linked and the consolidated form of the file, relative to the .xdmf file's folder.

Connectivity: each frame's n points are n Polyvertex cells 0 .. n-1, a HyperSlab (start 0,
stride 1, count n) of ``point_ids`` = 0 .. n_max-1 (int32), stored once in the HDF5 file
``<stem>.point_ids.hdf5`` beside the .xdmf (not ``.h5``: it is no run file). Without it
ParaView's default XDMF3 readers (Xdmf3ReaderS/T) make N points and 0 cells, and the default
view shows nothing. Measured alternatives that fail (ParaView 5.11, vtk 9.7 XDMF2 reader): the
ids as one shared XML item (XDMF3 releases it after the first grid: later frames 0 cells), a
HyperSlab of an XML item or an HDF item shorter than its dataset (XDMF2 corrupts memory), the
ids inline per grid (works; 7 bytes per particle per frame).

Vectors have 3 components in 2-D too (ParaView's Glyph needs 3): :func:`pad_vectors` makes the
writer store a 2-D run's vector fields (every (N, 2) numeric field but ``x``) as (N, 3) with
z = 0 and the dataset attribute ``components`` = 2, which :class:`~torchsph.io.reader.RunFile`
drops again on reading. The XDMF declares the stored (N, 3) datasets. Measured alternatives
that keep (N, 2) in the file and fail in ParaView 5.11's XDMF3 readers (Xdmf3ReaderS/T: the
attribute dropped, "Skipping unrecognized array type"): any ``ItemType="Function"`` over HDF5
items (``JOIN($0, $1, $2)`` of column HyperSlabs and a zero array, ``$0 # $1``, even
``$0 + $1``: XDMF3 evaluates the function before reading the HDF5 data); the XDMF2 readers
accept ``JOIN``.
"""

from __future__ import annotations

import os
import pathlib
import xml.etree.ElementTree as ET

import numpy as np

from .files import write_bytes_atomic, write_h5_atomic
from .reader import COMPONENTS, RunFile, RunFileError

__all__ = ["pad_vectors", "point_ids_path", "write_xdmf", "write_xdmf_ranks"]


def pad_vectors(data: dict[str, np.ndarray], dim: int) -> dict[str, tuple[np.ndarray, dict]]:
    """The frame datasets ``data`` (name -> (N, ...) array) as stored: name -> (array,
    dataset attributes). In 2-D (``dim`` = 2) every numeric (N, 2) field but the positions
    ``x`` becomes (N, 3) with column 2 = 0 and attribute ``components`` = 2; the rest is
    unchanged."""
    out = {}
    for name, arr in data.items():
        if (
            dim == 2
            and name != "x"
            and arr.ndim == 2
            and arr.shape[1] == 2
            and arr.dtype.kind in "fiu"
        ):
            padded = np.zeros((arr.shape[0], 3), dtype=arr.dtype)
            padded[:, :2] = arr
            out[name] = (padded, {COMPONENTS: 2})
        else:
            out[name] = (arr, {})
    return out


def _number_type(dtype: np.dtype) -> tuple[str, int]:
    if dtype.kind == "f":
        return "Float", dtype.itemsize
    if dtype.kind == "i":
        return ("Char", 1) if dtype.itemsize == 1 else ("Int", dtype.itemsize)
    if dtype.kind in "ub":
        return ("UChar", 1) if dtype.itemsize == 1 else ("UInt", dtype.itemsize)
    raise ValueError(f"no XDMF number type for {dtype}")


def _data_item(parent: ET.Element, shape: tuple[int, ...], dtype, ref: str) -> ET.Element:
    number_type, precision = _number_type(np.dtype(dtype))
    item = ET.SubElement(
        parent,
        "DataItem",
        Dimensions=" ".join(str(n) for n in shape),
        NumberType=number_type,
        Precision=str(precision),
        Format="HDF",
    )
    item.text = ref
    return item


def point_ids_path(xdmf: os.PathLike | str) -> pathlib.Path:
    """The connectivity file ``<stem>.point_ids.hdf5`` of the XDMF file ``xdmf``."""
    xdmf = pathlib.Path(xdmf)
    return xdmf.with_name(xdmf.stem + ".point_ids.hdf5")


def _write_point_ids(xdmf: pathlib.Path, n_max: int, fsync: bool) -> str:
    """Write ``point_ids`` = 0 .. n_max-1 (int32, or int64 past 2**31 - 1) atomically into
    ``point_ids_path(xdmf)``; returns its XDMF reference ``<file name>:/point_ids``."""
    out = point_ids_path(xdmf)
    dtype = np.int64 if n_max > 2**31 - 1 else np.int32
    write_h5_atomic(
        out,
        lambda f: f.create_dataset("point_ids", data=np.arange(n_max, dtype=dtype)),
        fsync=fsync,
    )
    return f"{out.name}:/point_ids"


def _connectivity(topology: ET.Element, n: int, ids: tuple[str, int]) -> None:
    """Polyvertex connectivity 0 .. n-1: a HyperSlab (start 0, stride 1, count n) of the HDF5
    ``point_ids`` (``ids`` = (reference, length))."""
    ref, n_max = ids
    slab = ET.SubElement(topology, "DataItem", ItemType="HyperSlab", Dimensions=str(n))
    start_stride_count = ET.SubElement(
        slab, "DataItem", Dimensions="3 1", NumberType="Int", Format="XML"
    )
    start_stride_count.text = f"0 1 {n}"
    _data_item(slab, (n_max,), np.dtype(np.int64 if n_max > 2**31 - 1 else np.int32), ref)


def _frame_grid(
    parent: ET.Element,
    fields: dict,
    name: str,
    ref: str,
    t: float | None = None,
    ids: tuple[str, int] | None = None,
):
    """One Uniform Polyvertex grid for frame ``name`` (``fields``: dataset name -> (shape,
    dtype), data under ``ref``), with its time ``t`` [s] where given. Its n points are n cells:
    the connectivity 0 .. n-1 is a HyperSlab of ``ids`` = (reference, length) of point_ids."""
    if "x" not in fields:
        raise ValueError(f"{ref}: frame {name} has no dataset 'x'")
    x_shape, x_dtype = fields["x"]
    n, dim = x_shape
    grid = ET.SubElement(parent, "Grid", Name=f"frame_{name}", GridType="Uniform")
    if t is not None:
        ET.SubElement(grid, "Time", Value=repr(float(t)))
    topo = ET.SubElement(
        grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n), NodesPerElement="1"
    )
    if n > 0 and ids is not None:
        _connectivity(topo, n, ids)
    geom = ET.SubElement(grid, "Geometry", GeometryType="XY" if dim == 2 else "XYZ")
    _data_item(geom, x_shape, x_dtype, f"{ref}/x")
    for field, (shape, dtype) in fields.items():
        if field == "x" or len(shape) not in (1, 2):
            continue
        if shape[0] != n or dtype.kind not in "fiub":
            continue
        if len(shape) == 1:
            kind = "Scalar"
        elif shape[1] in (dim, 3):
            kind = "Vector"
        else:
            kind = "Matrix"
        attr = ET.SubElement(grid, "Attribute", Name=field, AttributeType=kind)
        attr.set("Center", "Node")
        _data_item(attr, shape, dtype, f"{ref}/{field}")
    return grid


def _write(root: ET.Element, out: pathlib.Path, fsync: bool) -> pathlib.Path:
    ET.indent(root)
    text = (
        b'<?xml version="1.0" encoding="utf-8"?>\n'
        b'<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
        + ET.tostring(root, encoding="unicode").encode("utf-8")
        + b"\n"
    )
    write_bytes_atomic(out, text, fsync=fsync)
    return out


def _ids(out: pathlib.Path, counts, fsync: bool) -> tuple[str, int] | None:
    """Write the point_ids file for ``out`` (length: the largest of ``counts``); returns
    (reference, length), or None where no frame has a point."""
    n_max = max((int(n) for n in counts), default=0)
    if n_max == 0:
        return None
    return _write_point_ids(out, n_max, fsync), n_max


def _new_root() -> tuple[ET.Element, ET.Element]:
    """The ``Xdmf`` element and its temporal collection of frames."""
    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    series = ET.SubElement(
        domain, "Grid", Name="frames", GridType="Collection", CollectionType="Temporal"
    )
    return root, series


def write_xdmf_ranks(paths, out: os.PathLike | str, *, fsync: bool = True) -> pathlib.Path:
    """One XDMF over the per-rank run files ``paths`` (same folder as ``out``, the same frames
    in each): a temporal collection whose every frame is a spatial collection of the ranks'
    point clouds (ranks with no particle in a frame are left out); also writes its
    ``point_ids`` file."""
    out = pathlib.Path(out)
    paths = [pathlib.Path(p) for p in paths]
    files = []
    try:
        for p in paths:
            files.append(RunFile(p))
        names = files[0].frames()
        times = files[0].times()
        for rf in files[1:]:
            if sorted(rf.frames()) != sorted(names):
                raise RunFileError(rf.path, f"frames differ from {paths[0]}'s")
        parts = [[rf.frame_fields(name, stored=True) for rf in files] for name in names]
    finally:
        for rf in files:
            rf.close()
    ids = _ids(out, (fields["x"][0][0] for step in parts for fields in step), fsync)
    root, series = _new_root()
    for name, t, step_fields in zip(names, times, parts, strict=True):
        step = ET.SubElement(
            series, "Grid", Name=f"frame_{name}", GridType="Collection", CollectionType="Spatial"
        )
        ET.SubElement(step, "Time", Value=repr(float(t)))
        for fields, p in zip(step_fields, paths, strict=True):
            if fields["x"][0][0] == 0:
                continue
            grid = _frame_grid(step, fields, name, f"{p.name}:/frames/{name}", ids=ids)
            grid.set("Name", f"{p.stem}_{name}")
    return _write(root, out, fsync)


def write_xdmf(h5_path: os.PathLike | str, *, fsync: bool = True) -> pathlib.Path:
    """Write ``<stem>.xdmf`` (and its ``point_ids`` file) for the run file ``h5_path``
    atomically; returns the .xdmf path."""
    h5_path = pathlib.Path(h5_path)
    out = h5_path.with_suffix(".xdmf")
    with RunFile(h5_path) as rf:
        frames = [
            (name, t, rf.frame_fields(name, stored=True))
            for name, t in zip(rf.frames(), rf.times(), strict=True)
        ]
    ids = _ids(out, (fields["x"][0][0] for _, _, fields in frames if "x" in fields), fsync)
    root, series = _new_root()
    for name, t, fields in frames:
        _frame_grid(series, fields, name, f"{h5_path.name}:/frames/{name}", t, ids)
    return _write(root, out, fsync)
