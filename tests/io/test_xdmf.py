"""The XDMF sidecar opened by real readers: every frame has as many cells as points.

Always with the ``vtk`` wheel's XDMF reader (``vtkXdmfReader``, the XDMF2 library; the wheel has
no XDMF3 reader); with ParaView's ``pvpython`` when it is on PATH: its default readers
Xdmf3ReaderS / Xdmf3ReaderT (which make 0 cells from a Polyvertex topology without
connectivity) and its legacy XDMFReader. Serial (2-D, 3-D; the point count changing between
frames) and per-rank sets. Every vector field arrives with 3 components (ParaView's Glyph needs
them), 2-D ones with z = 0.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest
import torch

from torchsph.io import RunWriter
from torchsph.io.xdmf import point_ids_path, write_xdmf_ranks
from torchsph.state import WALL, make_state

CONFIG = "scene: dam_break\nsolver:\n  dt: 1.0e-4\n"
TIMES = (0.0, 0.05, 0.1)


def _state(n: int, dim: int, t: float, seed: int):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dim, generator=g, dtype=torch.float64)
    kind = (torch.arange(n) % 5 == 0).to(torch.int8) * WALL
    v = torch.randn(n, dim, generator=g, dtype=torch.float64)
    return make_state(x, rho0=1000.0, dx=0.01, kind=kind, v=v).replace(t=t)


def _serial(folder, dim: int):
    """A run file of three frames of 12, 40, 25 particles (a HyperSlab shorter than its base
    array by more than 2 corrupted the XDMF2 reader's memory); returns (xdmf, counts)."""
    counts = [12, 40, 25]
    with RunWriter(folder / f"serial{dim}.h5", config_yaml=CONFIG, fsync=False) as w:
        for k, t in enumerate(TIMES):
            s = _state(counts[k], dim, t, k)
            w.write_frame(s, extra_fields={"speed": s.v.norm(dim=1), "a": -s.v})
    return folder / f"serial{dim}.xdmf", counts


def _per_rank(folder, dim: int):
    """Two per-rank files (rank 1 owns every third particle) and their assembling XDMF."""
    writers = [
        RunWriter(
            folder / f"case{dim}.rank{r}.h5",
            config_yaml=CONFIG,
            metadata={"rank": r, "ranks": 2},
            fsync=False,
        )
        for r in range(2)
    ]
    counts = []
    for k, t in enumerate(TIMES):
        s = _state((30, 60, 45)[k], dim, t, k)
        mine = torch.arange(s.n) % 3 == 0
        for r, w in enumerate(writers):
            w.write_frame(s.select(~mine if r == 0 else mine))
        counts.append(s.n)
    paths = [w.close(xdmf=False) for w in writers]
    return write_xdmf_ranks(paths, folder / f"case{dim}.xdmf", fsync=False), counts


def _runs(folder):
    """(xdmf, dim, total points per frame) for serial and per-rank runs in 2-D and 3-D."""
    out = []
    for dim in (2, 3):
        for make in (_serial, _per_rank):
            xdmf, counts = make(folder, dim)
            out.append((xdmf, dim, counts))
    return out


def test_topology_has_connectivity_of_its_size(tmp_path):
    for xdmf, _, _ in _runs(tmp_path):
        ids_file = point_ids_path(xdmf)
        with h5py.File(ids_file, "r") as f:
            ids = f["point_ids"][()]
        np.testing.assert_array_equal(ids, np.arange(len(ids)))
        assert ids.dtype == np.int32
        topologies = list(ET.parse(xdmf).getroot().iter("Topology"))
        assert max(int(t.get("NumberOfElements")) for t in topologies) == len(ids)
        for topo in topologies:
            n = int(topo.get("NumberOfElements"))
            (slab,) = topo.findall("DataItem")
            assert slab.get("ItemType") == "HyperSlab" and slab.get("Dimensions") == str(n)
            start_stride_count, base = slab.findall("DataItem")
            assert start_stride_count.text.split() == ["0", "1", str(n)]
            assert base.text == f"{ids_file.name}:/point_ids"
            assert base.get("Dimensions") == str(len(ids)) and n <= len(ids)


VTK_PROBE = """
import json, sys
from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline as SDDP
from vtkmodules.vtkIOXdmf2 import vtkXdmfReader
def vectors(b):  # vector arrays: name -> [components, sum |x, y values|, max |z|]
    pd, out = b.GetPointData(), {}
    for i in range(pd.GetNumberOfArrays()):
        a = pd.GetArray(i)
        if a.GetName() in ("v", "a"):
            vals = [a.GetTuple(j) for j in range(a.GetNumberOfTuples())]
            out[a.GetName()] = [a.GetNumberOfComponents(),
                                sum(abs(c) for v in vals for c in v[:2]),
                                max((abs(v[2]) for v in vals if len(v) > 2), default=-1.0)]
    return out
out = []
for f in sys.argv[1:]:
    r = vtkXdmfReader(); r.SetFileName(f); r.UpdateInformation()
    steps = []
    for t in r.GetOutputInformation(0).Get(SDDP.TIME_STEPS()):
        r.UpdateTimeStep(t)
        d = r.GetOutputDataObject(0)
        if d.IsA("vtkCompositeDataSet"):
            it = d.NewIterator(); it.InitTraversal(); blocks = []
            while not it.IsDoneWithTraversal():
                blocks.append(it.GetCurrentDataObject()); it.GoToNextItem()
        else:
            blocks = [d]
        steps.append([t, [[b.GetNumberOfPoints(), b.GetNumberOfCells(), vectors(b)]
                          for b in blocks]])
    out.append({"file": f, "reader": "vtkXdmfReader", "steps": steps})
print("PROBE" + json.dumps(out))
"""


def _probe(cmd: list[str]) -> list[dict]:
    """Run a reader probe in its own process (the vtk wheel's HDF5 and h5py's cannot share
    one) and return its per-file, per-step [points, cells, vectors] blocks."""
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("PROBE")]
    assert lines, f"probe failed (rc {r.returncode}): {r.stderr[-2000:]}"
    return json.loads(lines[0][len("PROBE") :])


def _check(results: list[dict], runs: dict) -> None:
    """Every step of every file: the times written, cells = points > 0 in every block, the
    points summing to the particles written, and every vector (``v``; ``a`` in serial files)
    with 3 components, 2-D ones with z = 0 and the x, y data present."""
    assert len(results) % len(runs) == 0 and results
    for res in results:
        dim, counts = runs[res["file"]]
        np.testing.assert_allclose([t for t, _ in res["steps"]], TIMES, rtol=0, atol=1e-12)
        for (t, blocks), n in zip(res["steps"], counts, strict=True):
            where = (res["reader"], res["file"], t)
            assert sum(b[0] for b in blocks) == n, where
            for points, cells, vectors in blocks:
                assert cells == points > 0, where
                assert set(vectors) == ({"v", "a"} if "serial" in res["file"] else {"v"}), where
                for components, xy, z in vectors.values():
                    assert components == 3 and xy > 0, where
                    assert z == 0.0 if dim == 2 else z > 0, where


def test_vtk_xdmf_reader_cells_equal_points_every_frame(tmp_path):
    pytest.importorskip("vtkmodules.vtkIOXdmf2", reason="the vtk wheel (dev extra)")
    runs = {str(x.resolve()): (dim, counts) for x, dim, counts in _runs(tmp_path)}
    probe = tmp_path / "vtk_probe.py"
    probe.write_text(VTK_PROBE)
    _check(_probe([sys.executable, str(probe), *runs]), runs)


PROBE = """
import json, sys
from paraview import simple, servermanager as sm
def vectors(b):  # vector arrays: name -> [components, sum |x, y values|, max |z|]
    pd, out = b.GetPointData(), {}
    for i in range(pd.GetNumberOfArrays()):
        a = pd.GetArray(i)
        if a.GetName() in ("v", "a"):
            vals = [a.GetTuple(j) for j in range(a.GetNumberOfTuples())]
            out[a.GetName()] = [a.GetNumberOfComponents(),
                                sum(abs(c) for v in vals for c in v[:2]),
                                max((abs(v[2]) for v in vals if len(v) > 2), default=-1.0)]
    return out
out = []
for f in sys.argv[1:]:
    for name in ("Xdmf3ReaderS", "Xdmf3ReaderT", "XDMFReader"):
        if name == "XDMFReader":
            r = simple.XDMFReader(FileNames=[f])
        else:
            r = getattr(simple, name)(FileName=[f])
        steps = []
        for t in list(r.TimestepValues):
            r.UpdatePipeline(t)
            d = sm.Fetch(r)
            if d.IsA("vtkCompositeDataSet"):
                it = d.NewIterator(); it.InitTraversal(); blocks = []
                while not it.IsDoneWithTraversal():
                    blocks.append(it.GetCurrentDataObject()); it.GoToNextItem()
            else:
                blocks = [d]
            steps.append([t, [[b.GetNumberOfPoints(), b.GetNumberOfCells(), vectors(b)]
                              for b in blocks]])
        out.append({"file": f, "reader": name, "steps": steps})
        simple.Delete(r)
print("PROBE" + json.dumps(out))
"""


@pytest.mark.skipif(shutil.which("pvpython") is None, reason="ParaView's pvpython not on PATH")
def test_paraview_readers_cells_equal_points_every_frame(tmp_path):
    runs = {str(x.resolve()): (dim, counts) for x, dim, counts in _runs(tmp_path)}
    probe = tmp_path / "pv_probe.py"
    probe.write_text(PROBE)
    _check(_probe(["pvpython", "--force-offscreen-rendering", str(probe), *runs]), runs)
