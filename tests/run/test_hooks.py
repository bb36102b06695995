"""The neighbourhood's explicit hooks (a distributed Domain subscribes instead of patching)."""

from __future__ import annotations

import torch

from torchsph.distributed.domain import Domain
from torchsph.kernels import make_kernel
from torchsph.neighbourhood import Neighbourhood
from torchsph.neighbours import NeighbourSearch
from torchsph.state import make_state


def _nb():
    kernel = make_kernel("quintic_spline", 2, 0.13)
    search = NeighbourSearch(support=kernel.support, lo=[0.0, 0.0], hi=[1.0, 1.0], skin=0.02)
    return Neighbourhood(search, kernel)


def _state():
    g = torch.arange(0.05, 0.95, 0.1, dtype=torch.float64)
    x = torch.cartesian_prod(g, g).flip(0)  # reverse cell order: a rebuild reorders
    return make_state(x, rho0=1000.0, dx=0.1)


class Recorder:
    def __init__(self):
        self.calls = []

    def before_update(self, state):
        self.calls.append("before")
        return state

    def after_update(self, state):
        self.calls.append(("after", state.n))

    def on_rebuild(self, n, order):
        self.calls.append(("rebuild", n, None if order is None else order.numel()))


def test_hooks_see_every_update_and_rebuild():
    nb, rec = _nb(), Recorder()
    nb.subscribe(rec)
    nb.subscribe(rec)  # once only
    s, pairs = nb.update(_state())
    assert rec.calls == ["before", ("rebuild", 81, 81), ("after", 81)]
    rec.calls.clear()
    nb.update(s)  # cached geometry at the same positions: hooks still called, no rebuild
    assert rec.calls == ["before", ("after", 81)]
    rec.calls.clear()
    nb.invalidate()
    nb.update(s.replace(x=s.x.clone()))
    assert rec.calls == ["before", ("rebuild", 81, 81), ("after", 81)]


def test_before_update_may_replace_the_state():
    nb = _nb()

    class Shift(Recorder):
        def before_update(self, state):
            return state.replace(p=state.p + 1.0)

    nb.subscribe(Shift())
    s, _ = nb.update(_state())
    assert torch.equal(s.p, torch.ones_like(s.p))


def test_domain_subscribes_without_patching():
    nb = _nb()
    d = Domain(nb.search, halo_width=0.3)
    d.world = 2  # decomposition geometry only: no collectives used
    d.attach(nb)
    d.attach(nb)
    assert "update" not in vars(nb) and "rebuild" not in vars(nb)
    assert not any(k.startswith("_domain") for k in vars(nb))
    assert d.neighbours is nb
    s, _ = nb.update(_state())  # no plan yet: the domain leaves the rows alone
    assert d.canon is None and s.n == 81
