"""XDMF sidecar so ParaView/VisIt open a run file as a time series of point clouds.

``write_xdmf(run.h5)`` writes ``run.xdmf`` beside it: a temporal collection with one Uniform grid
per frame (``Polyvertex`` topology, ``XY``/``XYZ`` geometry from ``x``, ``Time`` = frame ``t``)
and one node-centred Attribute per other frame dataset of N rows: (N,) -> Scalar, (N, dim) ->
Vector, other (N, k) -> Matrix. 2-D vectors are declared as Vector with Dimensions "N 2" and no
padded copy is stored: ParaView's XDMF readers load them as 2-component arrays (the legacy reader
pads z = 0). Data items reference ``<file name>:/frames/<k>/<field>``, the same path in the linked
and the consolidated form of the file, relative to the .xdmf file's folder.
"""

from __future__ import annotations

import os
import pathlib
import xml.etree.ElementTree as ET

import numpy as np

from .files import atomic_replace
from .reader import RunFile, RunFileError

__all__ = ["write_xdmf", "write_xdmf_ranks"]

XINCLUDE = "http://www.w3.org/2001/XInclude"
IDS_XPOINTER = "xpointer(/Xdmf/Domain/DataItem[@Name='point_ids'])"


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


def _point_ids(domain: ET.Element, n_max: int) -> None:
    """``point_ids`` = 0 .. n_max-1 (Format XML), once per file, as the first child of
    ``domain``: the connectivity every Polyvertex topology takes its first n entries of."""
    if n_max <= 0:
        return
    ids = ET.SubElement(
        domain,
        "DataItem",
        Name="point_ids",
        Dimensions=str(n_max),
        NumberType="Int",
        Precision="8" if n_max > 2**31 - 1 else "4",
        Format="XML",
    )
    ids.text = " ".join(map(str, range(n_max)))


def _connectivity(topology: ET.Element, n: int, inline: bool = False) -> None:
    """Polyvertex connectivity 0 .. n-1: a HyperSlab (start 0, stride 1, count n) of the
    domain's ``point_ids``, included by XPointer. Its own HyperSlab in every grid: an XDMF3
    reader releases an item after the first grid that uses it, so a shared connectivity item
    gives the later frames 0 cells; an include nested in an included item crashes ParaView's
    legacy XDMF reader. ``inline``: the n ids as text instead (per-rank sets: the legacy
    XDMF2 reader corrupts memory on an included HyperSlab inside a spatial collection)."""
    if inline:
        ids = ET.SubElement(
            topology, "DataItem", Dimensions=str(n), NumberType="Int", Precision="4", Format="XML"
        )
        ids.text = " ".join(map(str, range(n)))
        return
    slab = ET.SubElement(topology, "DataItem", ItemType="HyperSlab", Dimensions=str(n))
    start_stride_count = ET.SubElement(slab, "DataItem", Dimensions="3 1", Format="XML")
    start_stride_count.text = f"0 1 {n}"
    ET.SubElement(slab, "xi:include", xpointer=IDS_XPOINTER)


def _frame_grid(
    parent: ET.Element,
    fields: dict,
    name: str,
    ref: str,
    t: float | None = None,
    inline_ids: bool = False,
):
    """One Uniform Polyvertex grid for frame ``name`` (``fields``: dataset name -> (shape,
    dtype), data under ``ref``), with its time ``t`` [s] where given. Its n points are n cells:
    the connectivity 0 .. n-1 comes from the domain's ``point_ids`` (without one ParaView's
    XDMF3 readers, its default, make 0 cells and its Points view shows nothing)."""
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
    if n > 0:
        _connectivity(topo, n, inline_ids)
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
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(b'<?xml version="1.0" encoding="utf-8"?>\n')
        fh.write(b'<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n')
        fh.write(ET.tostring(root, encoding="unicode").encode("utf-8"))
        fh.write(b"\n")
    atomic_replace(tmp, out, fsync=fsync)
    return out


def _series(domain: ET.Element) -> ET.Element:
    return ET.SubElement(
        domain, "Grid", Name="frames", GridType="Collection", CollectionType="Temporal"
    )


def write_xdmf_ranks(paths, out: os.PathLike | str, *, fsync: bool = True) -> pathlib.Path:
    """One XDMF over the per-rank run files ``paths`` (same folder as ``out``, the same frames
    in each): a temporal collection whose every frame is a spatial collection of the ranks'
    point clouds (ranks with no particle in a frame are left out)."""
    out = pathlib.Path(out)
    paths = [pathlib.Path(p) for p in paths]
    root = ET.Element("Xdmf", {"xmlns:xi": XINCLUDE, "Version": "3.0"})
    domain = ET.SubElement(root, "Domain")
    files = []
    try:
        for p in paths:
            files.append(RunFile(p))
        names = files[0].frames()
        times = files[0].times()
        for rf in files[1:]:
            if sorted(rf.frames()) != sorted(names):
                raise RunFileError(rf.path, f"frames differ from {paths[0]}'s")
        parts = [[rf.frame_fields(name) for rf in files] for name in names]
    finally:
        for rf in files:
            rf.close()
    series = _series(domain)
    for name, t, step_fields in zip(names, times, parts, strict=True):
        step = ET.SubElement(
            series, "Grid", Name=f"frame_{name}", GridType="Collection", CollectionType="Spatial"
        )
        ET.SubElement(step, "Time", Value=repr(float(t)))
        for fields, p in zip(step_fields, paths, strict=True):
            if fields["x"][0][0] == 0:
                continue
            ref = f"{p.name}:/frames/{name}"
            grid = _frame_grid(step, fields, name, ref, inline_ids=True)
            grid.set("Name", f"{p.stem}_{name}")
    return _write(root, out, fsync)


def write_xdmf(h5_path: os.PathLike | str, *, fsync: bool = True) -> pathlib.Path:
    """Write ``<stem>.xdmf`` for the run file ``h5_path`` atomically; returns its path."""
    h5_path = pathlib.Path(h5_path)
    out = h5_path.with_suffix(".xdmf")
    root = ET.Element("Xdmf", {"xmlns:xi": XINCLUDE, "Version": "3.0"})
    domain = ET.SubElement(root, "Domain")
    with RunFile(h5_path) as rf:
        frames = [(name, t, rf.frame_fields(name)) for name, t in zip(rf.frames(), rf.times())]
    counts = [fields["x"][0][0] for _, _, fields in frames if "x" in fields]
    _point_ids(domain, max(counts, default=0))
    series = _series(domain)
    for name, t, fields in frames:
        _frame_grid(series, fields, name, f"{h5_path.name}:/frames/{name}", t)
    return _write(root, out, fsync)
