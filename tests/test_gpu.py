"""CUDA paths against the CPU float64 reference (run with -m gpu on a machine with a GPU)."""

import pytest
import torch

from torchsph.cli import compose
from torchsph.neighbours import NeighbourSearch
from torchsph.simulation import Simulation

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def test_neighbour_pairs_equal_on_cuda():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(5000, 3, generator=g, dtype=torch.float64)
    search = NeighbourSearch(
        support=0.06, lo=[0, 0, 0], hi=[1, 1, 1], periodic=[True, False, False]
    )
    a = search.build(x, sort=False)
    b = search.build(x.cuda(), sort=False)
    pa = set(zip(a.i.tolist(), a.j.tolist()))
    pb = set(zip(b.i.cpu().tolist(), b.j.cpu().tolist()))
    assert pa == pb


@pytest.mark.parametrize("scheme", ["wcsph", "isph", "vms"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_dam_break_steps_match_cpu(scheme, dtype):
    from torchsph.schemes import available

    if scheme not in available():
        pytest.skip(f"{scheme} not available")
    out = {}
    for dev in ("cpu", "cuda"):
        sim = Simulation.from_config(
            compose(
                [
                    "scene=dam_break",
                    "scene.dx=0.02",
                    f"scheme={scheme}",
                    f"runtime.device={dev}",
                    f"runtime.dtype={dtype if dev == 'cuda' else 'float64'}",
                ]
            )
        )
        s = sim.initial_state()
        for _ in range(20):
            s = sim(s, 2e-4)
        out[dev] = s.sorted_by_id().to("cpu", torch.float64)
    tol = 1e-9 if dtype == "float64" else 1e-3
    assert torch.allclose(out["cpu"].x, out["cuda"].x, atol=tol * 1.0, rtol=0)
    scale = out["cpu"].p.abs().max()
    assert (out["cpu"].p - out["cuda"].p).abs().max() <= 50 * tol * scale
