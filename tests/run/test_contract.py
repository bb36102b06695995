"""Every registered scheme satisfies the scheme contract (torchsph.schemes.base), and the run
layer asks the contract only."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest
import torch

from torchsph.cli import compose
from torchsph.io.checkpoint import load_checkpoint, save_checkpoint
from torchsph.schemes.base import Contract, Scheme, SolveRecord
from torchsph.schemes.registry import SCHEMES
from torchsph.simulation import Simulation

SMALL = [
    "scene=hydrostatic",
    "scene.dx=0.05",
    "runtime.dtype=float64",
    "runtime.threads=1",
    "output.progress=false",
]
RUN = Path(__file__).resolve().parents[2] / "torchsph" / "run"


# a scheme that runs one scene only gets that scene, small
SCENE_OF = {"stokes": ["scene=convection", "scene.dx=0.125"]}


def _sim(name: str) -> Simulation:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Simulation.from_config(compose([*SMALL, *SCENE_OF.get(name, []), f"scheme={name}"]))


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_scheme_declares_a_valid_contract(name):
    sim = _sim(name)
    scheme = sim.scheme
    assert isinstance(scheme, Scheme)
    c = scheme.contract
    assert isinstance(c, Contract)
    assert c.name == name
    assert c.distributed in ("halo", "collective")
    assert isinstance(c.halo_depth, int) and c.halo_depth >= 1
    assert all(isinstance(f, str) for f in (*c.reads, *c.writes, *c.start_fields))
    assert {"x", "v"} <= c.writes | c.reads
    # the contract refuses what the run loop could not handle
    with pytest.raises(ValueError):
        Contract(name=name, distributed="mpi")
    with pytest.raises(ValueError):
        Contract(name=name, halo_depth=0)


@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_a_step_reports_its_solves_and_start_fields(name):
    sim = _sim(name)
    c = sim.scheme.contract
    s0 = sim.initial_state()
    s1 = sim(s0, sim.stable_dt(s0))
    assert s1.t > s0.t and s1.n == s0.n
    assert all(f in s1.extra for f in c.start_fields)
    rec = sim.scheme.last_solve
    assert rec is None or isinstance(rec, SolveRecord)
    if c.implicit:  # an implicit step solves: numeric statistics for /solver
        assert isinstance(rec, SolveRecord) and rec
        assert rec.columns() and all(not isinstance(v, str) for v in rec.columns().values())
    else:
        assert not rec


@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_checkpoint_state_round_trip_continues_bitwise(name, tmp_path):
    a = _sim(name)
    state, _ = a.run(a.initial_state(), n_steps=3, check_every=0)
    saved = a.scheme.checkpoint_state()
    assert isinstance(saved, dict)
    path = save_checkpoint(tmp_path / "ck.pt", a.checkpoint_payload(state, step=3, schedule={}))
    payload = load_checkpoint(path)  # weights_only: the scheme's scalars are plain values
    b = _sim(name)
    restored, step0, _ = b.restore(payload)
    assert step0 == 3 and _same(b.scheme.checkpoint_state(), saved)
    ref, _ = a.run(state, n_steps=2, step0=3, check_every=0)
    out, info = b.run(restored, n_steps=2, step0=step0, check_every=0)
    assert info.total_steps == 5 and info.steps == 2
    ref, out = ref.sorted_by_id(), out.sorted_by_id()
    for k in ("x", "v", "p", "rho"):
        assert torch.equal(getattr(ref, k), getattr(out, k)), k
    assert _same(a.scheme.checkpoint_state(), b.scheme.checkpoint_state())


def test_run_layer_asks_the_contract_only():
    """No scheme-name branches, attribute probes or attributes patched onto the scheme."""
    for path in sorted(RUN.glob("*.py")):
        src = path.read_text()
        assert not re.search(r"scheme\.name\b", src), path
        assert not re.search(r"(getattr|hasattr)\(\s*[\w.]*scheme\b", src), path
        assert not re.search(r"scheme\.\w+\s*=[^=]", src), path
        assert "last_stats" not in src, path


@pytest.mark.parametrize(
    "name,extra", [("wcsph", []), ("isph", ["scheme.surface_extrapolation=lagged"]), ("vms", [])]
)
def test_a_step_writes_only_declared_extras(name, extra):
    """The extras a step adds are in ``contract.writes``; those it needs first in
    ``start_fields`` (and so in ``reads``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = Simulation.from_config(compose([*SMALL, f"scheme={name}", *extra]))
    c = sim.scheme.contract
    assert set(c.start_fields) <= c.reads
    s = sim.initial_state()
    for _ in range(2):
        s = sim(s, sim.stable_dt(s))
    assert set(s.extra) <= c.writes | set(sim.scene.state.extra), (set(s.extra), c.writes)
