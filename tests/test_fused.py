"""Fused WCSPH kernels (torchsph.fused) against the operator forms, run eagerly: the padded
table reproduces the CSR list, and the rates agree to round-off in every composed variant."""

import pytest
import torch

from torchsph.fused import FusedRates, ell_table
from torchsph.simulation import Simulation

from .conftest import tol


def _moving_state(scene, scheme=None, steps=20, dtype="float64"):
    from torchsph.cli import compose

    scene = dict(scene)
    over = [f"scene={scene.pop('name')}", f"runtime.dtype={dtype}"]
    over += [f"scene.{k}={v}" for k, v in scene.items()]
    over += [f"scheme.{k}={v}" for k, v in (scheme or {}).items()]
    sim = Simulation.from_config(compose(over))
    s = sim.initial_state()
    for _ in range(steps):
        s = sim(s, sim.stable_dt(s))
    s, pairs = sim.neighbours.update(s)
    return sim, s, pairs


def _rel(a, b, scale=0.0):
    """max |a - b| over max(max |b|, scale): a state near equilibrium has dv_dt << g, and the
    pressure force it cancels (~ g) is the size of the summed terms."""
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / b.abs().max().clamp(min=max(scale, 1e-300)))


def test_ell_table_holds_the_csr_rows():
    sim, s, _ = _moving_state({"name": "dam_break", "dx": 0.02}, steps=5)
    nl = sim.neighbours.nl
    J = ell_table(nl)
    count = nl.row_ptr[1:] - nl.row_ptr[:-1]
    assert J.shape == (s.n, int(count.max()))
    k = torch.arange(J.shape[1])[None, :]
    real = k < count[:, None]
    # real entries are the CSR row in order, padding is the row itself
    assert torch.equal(J[real], nl.j)
    rows = torch.arange(s.n)[:, None].expand_as(J)
    assert torch.equal(J[~real], rows[~real])
    assert ell_table(nl) is J  # cached on the list


VARIANTS = [
    ({"name": "dam_break", "dx": 0.02}, {}),  # Antuono delta-SPH, Morris viscosity, walls
    ({"name": "dam_break", "dx": 0.02}, {"delta_form": "molteni", "no_slip": "false"}),
    ({"name": "dam_break", "dx": 0.02, "nu": 0.0}, {"artificial_viscosity": 0.05, "delta": 0.0}),
    ({"name": "taylor_green", "dx": 0.05}, {"shifting": 0.0}),  # periodic minimum image
    ({"name": "hydrostatic", "dim": 3, "dx": 0.05, "H": 0.2, "W": 0.2}, {}),  # 3D walls
    ({"name": "couette"}, {}),  # a moving wall (v_wall), periodic along it
    ({"name": "taylor_green", "dx": 0.05}, {"shifting": 0.0, "p_background": 50.0}),
]


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize(
    "scene,scheme",
    VARIANTS,
    ids=["antuono", "molteni-slip", "alpha", "periodic", "3d", "moving-wall", "background-p"],
)
def test_fused_rates_match_operator_forms(scene, scheme, dtype):
    sim, s, pairs = _moving_state(scene, scheme, steps=15, dtype=dtype)
    sch = sim.scheme
    ref_a = sch.acceleration(s, pairs)
    ref_d = sch.density_rate(s, pairs, s.v)
    sch._fused = FusedRates(compiled=False)
    out_a = sch.acceleration_fused(s)
    out_d = sch.density_rate_fused(s, s.v)
    eps = tol(s.dtype, f64=1e-12, f32=2e-5)
    # the size of the terms that cancel in the sums: gravity or a pressure term |p| / (rho h)
    # for the acceleration, rho |v| / h for the density rate
    g = float(torch.linalg.vector_norm(sch.gravity))
    p_term = float((ref_a["p"].abs().max() + sch.p_background) / (sch.rho0 * sch.h))
    v_term = float(s.v.abs().max() * sch.rho0 / sch.h)
    assert _rel(out_a["dv_dt"], ref_a["dv_dt"], scale=max(g, p_term)) < eps
    for key in ("p", "rho"):
        assert _rel(out_a[key], ref_a[key]) < eps, key
    assert _rel(out_d, ref_d, scale=v_term) < eps
    assert float(ref_a["dv_dt"].abs().max()) > 0  # a moving state, not a trivial one
