"""ParticleState: functional updates, reordering, dtype/device conversion and its checks."""

from __future__ import annotations

import pytest
import torch

from torchsph.state import FLUID, WALL, ParticleState, make_state


def _state(n=6, dim=2, dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, dim, generator=g, dtype=dtype)
    kind = torch.tensor([FLUID, WALL] * (n // 2))
    return make_state(x, rho0=1000.0, dx=0.1, kind=kind, id_offset=10)


def test_make_state_masses_and_ids():
    s = _state(dim=3)
    assert s.n == 6 and s.dim == 3
    assert torch.allclose(s.m, torch.full((6,), 1000.0 * 0.1**3, dtype=torch.float64))
    assert torch.allclose(s.volume, torch.full((6,), 0.1**3, dtype=torch.float64))
    assert s.id.tolist() == list(range(10, 16))
    assert s.fluid.sum() == 3 and s.wall.sum() == 3
    s.check()


def test_replace_and_with_extra_leave_the_original():
    s = _state()
    s2 = s.replace(t=1.5).with_extra(dv_dt=torch.ones_like(s.x))
    assert s.t == 0.0 and "dv_dt" not in s.extra
    assert s2.t == 1.5 and s2.extra["dv_dt"].shape == s.x.shape
    assert s2.x is s.x  # no copies


def test_permute_sorted_by_id_round_trip():
    s = _state().with_extra(q=torch.arange(6.0, dtype=torch.float64))
    order = torch.tensor([3, 1, 5, 0, 2, 4])
    p = s.permute(order)
    assert p.id.tolist() == [13, 11, 15, 10, 12, 14]
    assert torch.equal(p.extra["q"], order.to(torch.float64))
    back = p.sorted_by_id()
    for k, v in s.tensors().items():
        assert torch.equal(back.tensors()[k], v), k


def test_select_and_to_keep_int_fields():
    s = _state()
    f = s.select(s.fluid)
    assert f.n == 3 and bool((f.kind == FLUID).all())
    s32 = s.to(dtype=torch.float32)
    assert s32.x.dtype == torch.float32 and s32.kind.dtype == torch.int8
    assert s32.id.dtype == torch.int64


@pytest.mark.parametrize(
    "change,words",
    [
        (lambda s: s.replace(x=s.x[:, :1]), "shape (N, 2) or (N, 3)"),
        (lambda s: s.replace(p=s.p[:-1]), "state.p has 5 rows"),
        (lambda s: s.replace(rho=s.rho.to(torch.float32)), "dtype"),
        (lambda s: s.replace(v=s.v[:, :1]), "state.v shape"),
    ],
)
def test_check_names_the_inconsistent_field(change, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        change(_state()).check()


def test_state_is_a_dataclass_of_tensors_only():
    assert set(ParticleState.__dataclass_fields__) == {
        "x",
        "v",
        "p",
        "rho",
        "m",
        "kind",
        "id",
        "t",
        "extra",
    }
