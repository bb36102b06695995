"""torchsph.integrate: the midpoint half drift and kick-drift-kick on small analytic cases."""

from __future__ import annotations

import torch

from torchsph.integrate import half_drift, kick, kick_drift_kick
from torchsph.state import FLUID, WALL, ParticleState


def _state(n=4):
    kind = torch.tensor([FLUID, FLUID, WALL, FLUID][:n], dtype=torch.int8)
    x = torch.arange(2 * n, dtype=torch.float64).reshape(n, 2)
    v = torch.ones(n, 2, dtype=torch.float64)
    return ParticleState(
        x=x, v=v, p=torch.zeros(n, dtype=torch.float64), rho=torch.ones(n, dtype=torch.float64),
        m=torch.ones(n, dtype=torch.float64), kind=kind, id=torch.arange(n),
    )  # fmt: skip


def test_half_drift_moves_the_fluid_only():
    s = _state()
    out = half_drift(s, 0.2)
    fl = s.kind == FLUID
    assert torch.equal(out.x[fl], s.x[fl] + 0.1)
    assert torch.equal(out.x[~fl], s.x[~fl])


def test_kick_drift_kick_constant_acceleration_is_exact():
    """a = const: x_{n+1} = x_n + dt v_n + dt^2/2 a, v_{n+1} = v_n + dt a (walls at v_wall)."""
    s = _state()
    a = torch.tensor([0.0, -9.81], dtype=torch.float64).expand_as(s.v)
    s = s.with_extra(dv_dt=a, v_wall=torch.zeros_like(s.v))
    dt = 0.01

    def drift(st, v_half):
        return st.replace(x=st.x + dt * v_half, v=v_half), None

    def rates(st, pairs):
        return {"dv_dt": a, "p": st.p, "rho": st.rho}

    out, r = kick_drift_kick(s, dt, drift=drift, rates=rates)
    fl = (s.kind == FLUID)[:, None]
    v_half = torch.where(fl, s.v + 0.5 * dt * a, 0.0)
    assert torch.allclose(out.x, s.x + dt * v_half, rtol=0, atol=1e-15)
    assert torch.allclose(out.v, torch.where(fl, s.v + dt * a, 0.0), rtol=0, atol=1e-15)
    assert r["dv_dt"] is a
    assert torch.equal(kick(s, s.v, a, dt), torch.where(fl, s.v + 0.5 * dt * a, 0.0))


def test_closing_drift_fixed_and_moving_walls():
    """Midpoint: fluid x^{n+1/2} + dt/2 v; walls stay (ISPH) or advance dt v (VMS); Euler: dt v."""
    import torch as th

    from torchsph.integrate import closing_drift
    from torchsph.state import FLUID, WALL, make_state

    x = th.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=th.float64)
    s = make_state(x, rho0=1.0, dx=0.1, kind=th.tensor([FLUID, WALL]))
    v = th.tensor([[2.0, 0.0], [0.0, 4.0]], dtype=th.float64)
    fixed = closing_drift(s, v, 0.1, midpoint=True, walls_move=False)
    moving = closing_drift(s, v, 0.1, midpoint=True, walls_move=True)
    euler = closing_drift(s, v, 0.1, midpoint=False, walls_move=True)
    assert th.allclose(fixed, th.tensor([[0.1, 0.0], [1.0, 0.0]], dtype=th.float64))
    assert th.allclose(moving, th.tensor([[0.1, 0.0], [1.0, 0.4]], dtype=th.float64))
    assert th.allclose(euler, th.tensor([[0.2, 0.0], [1.0, 0.4]], dtype=th.float64))
