"""VMS monolithic scheme: operator pairing, dense oracle, block solve, validation cases."""

import math

import numpy as np
import pytest
import torch

from torchsph.cli import compose
from torchsph.config import ConfigError
from torchsph.linalg.krylov import gmres
from torchsph.operators import correction_matrix, morris_weights
from torchsph.schemes.vms import (
    CONFIG_KEYS,
    RENAMED_KEYS,
    BlockPreconditioner,
    difference_divergence,
    element_length,
    stabilisation_beta,
    sum_gradient,
)
from torchsph.simulation import Simulation


def make(overrides):
    return Simulation.from_config(compose(["scheme=vms", "solver=mg_fgmres", *overrides]))


def dense_of(fn, n_in, shape_in):
    """Dense matrix of a linear map by columns (test oracle, tiny problems only)."""
    eye = torch.eye(n_in, dtype=torch.float64)
    return torch.stack([fn(eye[k].view(shape_in)).reshape(-1) for k in range(n_in)], dim=1)


# ---------------------------------------------------------------- constants
def test_element_length_and_beta():
    assert element_length([1.0, 1.0], 2) == pytest.approx(1.1283791670955126)
    assert element_length([1.0, 1.0, 1.0], 3) == pytest.approx(1.2407009817988)
    # Lobovsky numbers (NUMERICS 5.3): r_c = 6 mm -> h_e = 6.77 mm, beta = 1 - 9e-6
    he = element_length([0.006, 0.006], 2)
    assert he == pytest.approx(6.77e-3, rel=1e-3)
    b = stabilisation_beta(dt=1e-4, nu=1e-6, h_e=he)
    assert 1 - b == pytest.approx(8.7e-6, rel=0.02)
    assert stabilisation_beta(dt=1.0, nu=1.0, h_e=1.0) == pytest.approx(0.2)


# ---------------------------------------------------------------- D = -G^T
@pytest.mark.parametrize("corrected", [False, True])
def test_divergence_is_minus_gradient_transpose(corrected):
    """sum_i V_i q_i (D u)_i = -sum_i V_i u_i . (G q)_i on a disordered cloud with walls."""
    sim = make(["scene=hydrostatic", "scene.dx=0.06", "scene.disorder=0.2"])
    s, pairs = sim.neighbours.update(sim.initial_state())
    n, d = s.n, s.dim
    V = s.m / s.rho * (1 + 0.1 * torch.rand(n, dtype=torch.float64))  # unequal volumes
    L = correction_matrix(V, pairs)[0] if corrected else None
    G = dense_of(lambda p: sum_gradient(p, V, pairs, L), n, (n,))  # (n d, n)
    D = dense_of(lambda u: difference_divergence(u, V, pairs, L), n * d, (n, d))  # (n, n d)
    Vd = V.repeat_interleave(d)
    lhs = V[:, None] * D
    rhs = -(Vd[:, None] * G).T
    assert torch.allclose(lhs, rhs, atol=1e-12 * lhs.abs().max())


def test_block_operator_pairs_A21_with_A12():
    """Periodic box (no walls): A21 = -(1 - beta) V^-1 A12^T V on the pressure unknowns."""
    sim = make(["scene=taylor_green", "scene.dx=0.1", "scene.Re=1", "scheme.pairing=adjoint"])
    s, pairs = sim.neighbours.update(sim.initial_state())
    sysm = sim.scheme.system(s, pairs, dt=0.05)
    nf, d = sysm.nf, sysm.d
    A = sysm.to_dense().view(nf, d + 1, nf, d + 1)
    A12 = A[:, :d, :, d].reshape(nf * d, nf)
    A21 = A[:, d, :, :d].reshape(nf, nf * d)
    V = sysm.V[sysm.fidx]
    keep = ~sysm.dir_f  # the gauge row is the identity
    Vd = V.repeat_interleave(d)
    lhs = (V[:, None] * A21)[keep]
    rhs = (-(1 - sysm.beta) * (Vd[:, None] * A12).T)[keep]
    assert 0 < sysm.beta < 1
    assert torch.allclose(lhs, rhs, atol=1e-12 * rhs.abs().max())


# ---------------------------------------------------------------- dense oracle
def _oracle(sysm, pairs, kind):
    """The scaled block matrix assembled densely from the formulas (independent of the
    matrix-free code path): G, D, L over all particles, Adami closures as a matrix E."""
    N, d = pairs.n, pairs.dim
    V = sysm.V
    i, j = pairs.i, pairs.j
    inside = pairs.r_ij < 2.0 * pairs.h  # the kernel support
    i, j = i[inside], j[inside]
    gW = pairs.gradW_ij[inside]
    if sysm.L is not None:  # Bonet-Lok matrices (torchsph.operators.correction_matrix)
        gi = torch.einsum("pab,pb->pa", sysm.L[i], gW)
        gj = torch.einsum("pab,pb->pa", sysm.L[j], gW)
    else:
        gi = gj = gW
    a = morris_weights(V, pairs)[inside]
    # mirrored walls: p_w - p_i is a known constant, so the wall pairs leave the linear
    # pressure operators (G and L_p) entirely
    mirror = sysm.walls == "mirror"
    pm = (kind[j] == 0).to(V.dtype) if mirror else torch.ones_like(a)
    Gm = torch.zeros(N, d, N, dtype=V.dtype)
    for k in range(d):  # loops over d only
        if sysm.pairing == "adjoint":  # V_j (p_i L_i + p_j L_j) gradW_ij
            Gm[:, k, :].index_put_((i, i), V[j] * gi[:, k], accumulate=True)
            Gm[:, k, :].index_put_((i, j), V[j] * gj[:, k], accumulate=True)
        else:  # V_j (p_j - p_i) L_i gradW_ij
            Gm[:, k, :].index_put_((i, i), -pm * V[j] * gi[:, k], accumulate=True)
            Gm[:, k, :].index_put_((i, j), pm * V[j] * gi[:, k], accumulate=True)
    Dm = torch.zeros(N, N, d, dtype=V.dtype)
    for k in range(d):
        Dm[:, :, k].index_put_((i, j), V[j] * gi[:, k], accumulate=True)
        Dm[:, :, k].index_put_((i, i), -V[j] * gi[:, k], accumulate=True)
    Lm = torch.zeros(N, N, dtype=V.dtype)
    Lm.index_put_((i, i), a, accumulate=True)
    Lm.index_put_((i, j), -a, accumulate=True)
    Lp = torch.zeros(N, N, dtype=V.dtype)
    Lp.index_put_((i, i), pm * a, accumulate=True)
    Lp.index_put_((i, j), -pm * a, accumulate=True)
    fluid = kind == 0
    wall = ~fluid
    E = torch.zeros(N, N, dtype=V.dtype)
    wf = wall[pairs.i] & fluid[pairs.j]
    E.index_put_((pairs.i[wf], pairs.j[wf]), pairs.w_ij[wf], accumulate=True)
    S = E.sum(1, keepdim=True)
    E = torch.where(S > 0, E / torch.where(S > 0, S, torch.ones_like(S)), E)
    F = torch.zeros(N, sysm.nf, dtype=V.dtype)
    F[sysm.fidx, torch.arange(sysm.nf)] = 1.0
    unk = torch.diag((~sysm.dir_f).to(V.dtype))
    # pressure unknowns -> full pressure (linear part; mirrored walls: none)
    Pmap = (F if mirror else F + E @ F) @ unk
    Uv = F - E @ F  # no-slip ghost (linear part)
    Ud = F
    rows = sysm.fidx
    nf = sysm.nf
    b, dt, rho, nu, h = sysm.beta, sysm.dt, sysm.rho, sysm.nu, sysm.h
    ps = rho * h / dt
    A = torch.zeros(nf, d + 1, nf, d + 1, dtype=V.dtype)
    Lv = Lm[rows] @ Uv  # (nf, nf)
    for k in range(d):
        A[:, k, :, k] = torch.eye(nf, dtype=V.dtype) - (1 - b) * dt * nu * Lv
        A[:, k, :, d] = (dt / rho) * (Gm[rows, k, :] @ Pmap) * ps
        Dk = Dm[rows][:, :, k] @ Ud
        A[:, d, :, k] = (h / rho) * (1 - b) * rho * Dk
    A[:, d, :, d] = (h / rho) * (-b * dt * Lp[rows] @ Pmap) * ps
    dr = sysm.dir_f
    A[dr, d, :, :] = 0.0
    A[dr, d, dr, d] = 1.0
    return A.view(nf * (d + 1), nf * (d + 1))


@pytest.mark.parametrize(
    "nu, pairing, corr, walls",
    [
        (1e-6, "consistent", True, "adami"),
        (1.0, "consistent", True, "adami"),
        (1.0, "adjoint", False, "adami"),
        (1e-6, "consistent", True, "mirror"),
        (1.0, "consistent", True, "mirror"),
    ],
)
def test_matrix_free_operator_matches_dense_oracle_and_solve(nu, pairing, corr, walls):
    """Tiny tank (4 x 4 fluid + walls + free surface) at beta ~ 1 and beta ~ 0.2."""
    sim = make(
        [
            "scene=hydrostatic",
            "scene.dx=0.075",
            f"scene.nu={nu}",
            "scene.disorder=0.1",
            f"scheme.pairing={pairing}",
            f"scheme.kernel_correction={str(corr).lower()}",
            f"scheme.walls={walls}",
        ]
    )
    s, pairs = sim.neighbours.update(sim.initial_state())
    sysm = sim.scheme.system(s, pairs, dt=0.01)
    A_mf = sysm.to_dense()
    A_or = _oracle(sysm, pairs, s.kind)
    assert torch.allclose(A_mf, A_or, atol=1e-12 * A_or.abs().max()), (A_mf - A_or).abs().max()
    b = sysm.rhs(s.v)
    x_ref = torch.linalg.solve(A_or, b.reshape(-1)).view_as(b)
    M = BlockPreconditioner(
        sysm, pairs, sim.neighbours.nl.grid, s.x, schur="multigrid", velocity="multigrid"
    )
    res = gmres(sysm, b, M=M, rtol=1e-11, maxiter=200)
    assert res.converged
    assert torch.allclose(res.x, x_ref, atol=1e-8 * x_ref.abs().max())


# ---------------------------------------------------------------- validation
def run_to(sim, t_end, dt=None):
    """Step to t_end; returns (state, per-step FGMRES iterations)."""
    s = sim.initial_state()
    its = []
    while s.t < t_end - 1e-12:
        step = sim.stable_dt(s) if dt is None else dt
        s = sim(s, min(step, t_end - s.t))
        its.append(sim.scheme.last_stats["iterations"])
    return s, its


@pytest.mark.parametrize(
    "nu, beta_range, extra",
    [
        (0.0, (0.999, 1.0), []),
        (100.0, (0.0, 0.01), []),
        (0.0, (0.999, 1.0), ["scheme.walls=adami", "scheme.surface_extrapolation=lagged"]),
        (100.0, (0.0, 0.01), ["scheme.walls=adami"]),
    ],
)
def test_hydrostatic_tank_at_rest(nu, beta_range, extra):
    """beta ~ 1 (water) and beta ~ 0 (nu = 100 m^2/s), Adami and mirrored walls: p within 1%
    of rho g (H - z) over the whole fluid and |u| <= 1e-3 sqrt(g H) after 2 s (NUMERICS §7)."""
    sim = make(["scene=hydrostatic", "scene.dx=0.02", f"scene.nu={nu}", *extra])
    s, its = run_to(sim, 2.0)
    H, g = sim.scene.info["H"], 9.81
    f = s.kind == 0
    perr = float((s.p - sim.scene.analytic["p"](s.x))[f].abs().max() / (1000 * g * H))
    umax = float(s.v[f].norm(dim=1).max() / math.sqrt(g * H))
    beta = sim.scheme.last_stats["beta"]
    assert beta_range[0] <= beta <= beta_range[1], beta
    assert perr < 0.01, perr
    assert umax < 1e-3, umax
    assert max(its) <= 30


def test_step_tank_three_walls_in_one_support_at_rest():
    """Floor, riser and upper floor in one support near the step: still exactly at rest."""
    sim = make(["scene=step_tank", "scene.dx=0.02"])
    s, _ = run_to(sim, 1.0)
    f = s.kind == 0
    perr = float((s.p - sim.scene.analytic["p"](s.x))[f].abs().max() / (1000 * 9.81 * 0.3))
    assert perr < 0.01, perr
    assert float(s.v[f].norm(dim=1).max()) < 1e-3 * math.sqrt(9.81 * 0.3)


STARTUP = [("poiseuille", 0.1), ("poiseuille", 10.0), ("poiseuille", 1000.0)]
STARTUP += [("couette", 0.1), ("couette", 10.0), ("couette", 1000.0)]


@pytest.mark.parametrize("scene, visc", STARTUP)
def test_startup_flow_steady_profile(scene, visc):
    """Start-up Poiseuille / Couette at nu dt / dx^2 = 0.1, 10, 1000 (10 particles across):
    stable, the steady profile within 2% of the maximum speed, <= 30 FGMRES its per step."""
    dx, nu = 1e-4, 1e-6
    dt = visc * dx * dx / nu
    sim = make([f"scene={scene}", f"scene.dx={dx}", f"scene.nu={nu}"])
    t_end = 0.8 if visc < 1 else 40.0  # e^{-pi^2 nu t / L^2}: 4e-4 and 0 of the start-up mode
    s, its = run_to(sim, t_end, dt)
    f = s.kind == 0
    u_ref = sim.scene.info.get("u_max", sim.scene.info.get("V0"))
    err = float((s.v[f] - sim.scene.analytic["v"](s.x, s.t)[f]).abs().max() / u_ref)
    assert err < 0.02, err
    assert max(its) <= 30, its


@pytest.mark.parametrize("scene", ["poiseuille", "couette"])
def test_startup_transient_follows_series(scene):
    """At nu dt/dx^2 = 0.1 the start-up profile at t = 0.1 s (half developed) follows the
    series solution within 2% of the steady maximum speed."""
    dx, nu = 1e-4, 1e-6
    sim = make([f"scene={scene}", f"scene.dx={dx}"])
    s, _ = run_to(sim, 0.1, 0.1 * dx * dx / nu)
    f = s.kind == 0
    u_ref = sim.scene.info.get("u_max", sim.scene.info.get("V0"))
    err = float((s.v[f] - sim.scene.analytic["v"](s.x, s.t)[f]).abs().max() / u_ref)
    assert err < 0.02, err


def test_iterations_bounded_as_resolution_doubles():
    """Poiseuille at nu dt/dx^2 = 1000 (beta ~ 0.003) and 10: FGMRES iterations per step with
    the multigrid blocks stay <= 30 and grow by at most 3 from dx to dx/2."""
    counts = {}
    for visc in (10.0, 1000.0):
        for dx in (1e-4, 5e-5):
            sim = make(["scene=poiseuille", f"scene.dx={dx}"])
            _, its = run_to(sim, 3 * visc * dx * dx / 1e-6, visc * dx * dx / 1e-6)
            counts[(visc, dx)] = max(its)
    for visc in (10.0, 1000.0):
        assert counts[(visc, 5e-5)] <= 30 and counts[(visc, 1e-4)] <= 30, counts
        assert counts[(visc, 5e-5)] <= counts[(visc, 1e-4)] + 3, counts


def test_narrow_channel_both_walls_in_support_converges():
    """Poiseuille in a gap of 3 / 6 particle spacings (every particle sees both walls):
    pressure uniform, velocity error vs the parabola 12.5% -> 3.4% (second order)."""
    errs = []
    for n in (3, 6):
        dx = 7.5e-4 / n
        sim = make(["scene=narrow_channel", f"scene.n_across={n}", f"scene.dx={dx}"])
        s, its = run_to(sim, 5.0, 0.5)
        f = s.kind == 0
        um = sim.scene.info["u_max"]
        errs.append(float((s.v[f, 0] - sim.scene.analytic["v"](s.x)[f, 0]).abs().max() / um))
        assert float(s.p[f].max() - s.p[f].min()) < 1e-2 * 1000 * 2e-4 * 7.5e-4  # rho F gap
        assert max(its) <= 30
    assert errs[0] < 0.14 and errs[1] < 0.04, errs
    assert errs[0] / errs[1] > 3.0, errs


def _dam_break_history(scheme: str, t_end: float = 1.0, every: float = 0.02):
    """Coarse Lobovsky dam break (dx = 2 cm): (t, front, kinetic energy) every 20 ms and the
    per-step solver records."""
    sim = Simulation.from_config(
        compose(["scene=dam_break", f"scheme={scheme}", "scene.dx=0.02", "neighbours.skin=0.3"])
    )
    s = sim.initial_state()
    ts, rec, stats, k = np.arange(every, t_end + 1e-9, every), [], [], 0
    while s.t < t_end - 1e-12:
        s = sim(s, min(sim.stable_dt(s), ts[k] - s.t))
        stats.append(dict(sim.scheme.last_stats))
        if s.t >= ts[k] - 1e-12:
            f = s.kind == 0
            front = float(s.x[f & (s.x[:, 1] < 0.1), 0].max())
            rec.append((s.t, front, float(0.5 * (s.m[f] * (s.v[f] ** 2).sum(1)).sum())))
            k += 1
    return np.array(rec), stats


@pytest.mark.slow
def test_dam_break_coarse_agrees_with_isph():
    """Lobovsky geometry, dx = 2 cm, through the wall impact (t* = 2.44 at 0.43 s) and the
    run-up to t = 1 s (t* = 5.7): both schemes run through, every VMS solve converges in <= 30
    iterations; the surge front before the impact agrees with ISPH within 5% and the kinetic-
    energy history within 10% RMS of its peak (beta ~ 1 for water; measured 7.1%)."""
    v, sv = _dam_break_history("vms")
    i, _ = _dam_break_history("isph")
    assert all(st["converged"] for st in sv) and max(st["iterations"] for st in sv) <= 30
    before = v[:, 0] <= 0.4
    assert np.max(np.abs(v[before, 1] / i[before, 1] - 1)) < 0.05, (v[before, 1], i[before, 1])
    ke_rms = np.sqrt(np.mean((v[:, 2] - i[:, 2]) ** 2)) / max(v[:, 2].max(), i[:, 2].max())
    print(f"dam break VMS vs ISPH: KE history RMS difference {ke_rms:.3f} of the peak")
    assert ke_rms < 0.10, ke_rms


@pytest.mark.slow
def test_viscous_gravity_current_front_follows_huppert():
    """Huppert (1982): x_N = 1.411 (g A^3 t / (3 nu))^(1/5) within 5% once thin (aspect
    ratio < 0.22), at steps far above the explicit viscous limit 0.125 h^2 / nu. Shifting
    (A = 3) and the density-invariance source (density_relaxation = 0.5) keep the particle volume: without
    them the kernel sum compresses by 30-45% and the front lags the law by 14% at t = 27 s."""
    sim = make(
        [
            "scene=viscous_gravity_current",
            "scheme.force_factor=100",
            "scheme.dt_max=0.5",
            "scheme.shifting=3.0",
            "scheme.density_relaxation=0.5",
        ]
    )
    sc = sim.scene
    s = sim.initial_state()
    dts, its = [], []
    while True:
        dt = sim.stable_dt(s)
        s = sim(s, dt)
        dts.append(dt)
        its.append(sim.scheme.last_stats["iterations"])
        f = s.kind == 0
        x_n = 0.5 * (float(s.x[f, 0].max()) - float(s.x[f, 0].min())) + 0.5 * sc.dx
        h = float(s.x[f, 1].max()) + 0.5 * sc.dx
        if h / x_n < 0.22 or s.t > 300:
            break
    h_kernel = sim.neighbours.kernel.h
    assert h / x_n < 0.22
    assert sorted(dts)[len(dts) // 2] > 100 * 0.125 * h_kernel**2 / sc.nu  # median step
    assert max(its) <= 30
    assert abs(x_n / sc.info["front"](s.t) - 1) < 0.05, (s.t, x_n, sc.info["front"](s.t))


def test_float32_runs():
    """float32: the Poiseuille start-up at nu dt/dx^2 = 10 reaches the same steady profile
    (the FGMRES tolerance is floored at 50 eps)."""
    dx, nu = 1e-4, 1e-6
    sim = make(["scene=poiseuille", f"scene.dx={dx}", "runtime.dtype=float32"])
    s, its = run_to(sim, 2.0, 10 * dx * dx / nu)
    assert s.x.dtype == torch.float32
    f = s.kind == 0
    err = float((s.v[f] - sim.scene.analytic["v"](s.x, s.t)[f]).abs().max())
    assert err / sim.scene.info["u_max"] < 0.02
    assert max(its) <= 30


def test_gauge_leaves_no_point_source():
    """Periodic box (no free surface, p pinned at one particle): the solved step satisfies
    every continuity row up to one uniform constant, the pinned row included. Without the
    projection of the continuity rows onto zero V-weighted mean the pinned row absorbs the
    whole imbalance of the (non-conservative) corrected divergence: a point source that blew
    the Taylor-Green vortex up next to the gauge particle (error 0.77 at dx = 1/16)."""
    sim = make(["scene=taylor_green", "scene.dx=0.1", "scene.disorder=0.2"])
    s, pairs = sim.neighbours.update(sim.initial_state())
    sysm = sim.scheme.system(s, pairs, dt=0.02)
    b = sysm.rhs(s.v)
    X = torch.linalg.solve(sysm.to_dense(), b.reshape(-1)).view_as(b)
    d = sysm.d
    sysm.gauge = False  # raw rows, pinned row as a continuity row too
    pin = sysm.dir_f.clone()
    sysm.dir_f = torch.zeros_like(pin)
    r = (sysm.apply(X) - sysm.rhs(s.v))[:, d]
    spread = float((r - r.mean()).abs().max())
    assert spread < 1e-10 * float(b[:, d].abs().max()), spread
    # the imbalance itself is not small: the constant is what the pin would have taken
    assert float(r.abs().mean()) * sysm.nf > 1e3 * spread


def test_taylor_green_converges():
    """Re = 100 to t = 1 (shifting A = 1): relative L2 velocity error 0.076 / 0.017 at
    dx = 1/16, 1/32 (measured; before the gauge projection and the correction-matrix
    condition guard the run blew up: 0.77 / 1.15)."""
    errs = []
    for dx in (1 / 16, 1 / 32):
        sim = make(["scene=taylor_green", f"scene.dx={dx}"])
        s = sim.initial_state()
        while s.t < 1.0 - 1e-12:
            s = sim(s, min(sim.stable_dt(s), 1.0 - s.t))
        ve = sim.scene.analytic["v"](s.x, s.t)
        errs.append(
            float((s.v - ve).norm(dim=1).pow(2).mean().sqrt() / ve.norm(dim=1).pow(2).mean().sqrt())
        )
    print(f"vms taylor-green errors {errs}")
    assert errs[0] < 0.1 and errs[1] < 0.03, errs


def test_midpoint_keeps_a_low_viscosity_vortex_stable():
    """Taylor-Green Re = 1e3, dx = 0.05, CFL 0.25: with the system at x^n (the report's
    Euler positions) the vortex blows up at t = 0.31 s (stress suite: max |v| 7e3 U); at the
    midpoint configuration it runs to t = 1 (a transient to max |v| = 3.8 U at t ~ 0.3 s,
    then back to 1.06 U)."""
    sim = make(
        ["scene=taylor_green", "scene.dx=0.05", "scene.Re=1000", "scheme.time_integration=midpoint"]
    )
    s = sim.initial_state()
    vmax = 0.0
    while s.t < 1.0 - 1e-12:
        s = sim(s, min(sim.stable_dt(s), 1.0 - s.t))
        vmax = max(vmax, float(s.v.norm(dim=1).max()))
    assert vmax < 5.0 and float(s.v.norm(dim=1).max()) < 1.2, vmax


def _tg_error(sim, s) -> float:
    ve = sim.scene.analytic["v"](s.x, s.t)
    return float((s.v - ve).norm(dim=1).pow(2).mean().sqrt() / ve.norm(dim=1).pow(2).mean().sqrt())


@pytest.mark.parametrize(
    "ops, bound", [("standard", 0.06), ("corrected", 0.065), ("second_order", 0.11)]
)
def test_taylor_green_operator_sets(ops, bound):
    """scheme.operators in VMS: Re = 100, dx = 0.05, CFL step, t = 1; measured relative L2
    errors 0.054 / 0.056 / 0.099 (at the CFL step the backward-Euler time error dominates:
    with dt ~ dx^2 the benchmark work_precision --dt-rule quadratic measures the spatial
    order). The deferred consistent viscous Laplacian keeps the vortex stable (implicit, the
    Fatehi-Manzari operator made dt collapse within 20 steps); no fallback rows."""
    sim = make(["scene=taylor_green", "scene.dx=0.05", f"scheme.operators={ops}"])
    s, its = run_to(sim, 1.0)
    err = _tg_error(sim, s)
    print(f"vms taylor-green {ops}: {err:.4f}, {len(its)} steps")
    assert err < bound, err
    assert len(its) < 80  # the step did not collapse
    assert sim.scheme.last_stats["operator_fallback"] == 0


def test_operator_set_keys():
    with pytest.raises(ConfigError, match="scheme.operators"):
        make(["scene=taylor_green", "scene.dx=0.1", "scheme.operators=fourth"])
    with pytest.raises(ConfigError, match="no_slip"):
        make(["scene=poiseuille", "scheme.operators=corrected", "scheme.no_slip=false"])
    with pytest.raises(ConfigError, match="scheme.walls = mirror"):
        make(["scene=hydrostatic", "scheme.walls=mirror", "scheme.pairing=adjoint"])
    with pytest.raises(ConfigError, match="scheme.walls"):
        make(["scene=hydrostatic", "scheme.walls=ghost"])


def test_unanchored_fluid_gets_one_dirichlet_row():
    """The pinning is wired into the block system: with the surface marks removed, the tank's
    fluid is one component without a Dirichlet particle, and exactly one row (the smallest
    fluid id) becomes p = 0; the step's solve then converges."""
    sim = make(["scene=hydrostatic", "scene.dx=0.05"])
    s, pairs = sim.neighbours.update(sim.initial_state())
    vms = sim.scheme
    vms.dirichlet_mask = lambda state, pairs: torch.zeros_like(state.kind, dtype=torch.bool)
    sysm = vms.system(s, pairs, dt=1e-3)
    fluid = s.kind == 0
    assert int(sysm.dirichlet.sum()) == 1
    pinned = torch.nonzero(sysm.dirichlet).flatten()
    assert int(s.id[pinned]) == int(s.id[fluid].min())
    assert float(sysm.p_dir[pinned]) == 0.0
    _, X = vms.solve(s, pairs, 1e-3)
    assert vms.last_stats["converged"] and vms.last_stats["n_pinned"] == 1


@pytest.mark.parametrize("old, new", sorted(RENAMED_KEYS.items()))
def test_renamed_keys_are_refused_naming_the_new_key(old, new):
    """One spelling per setting across schemes: the old VMS names are refused with the new."""
    assert new in CONFIG_KEYS and old not in CONFIG_KEYS
    with pytest.raises(ConfigError, match=f"scheme.{old}: renamed to scheme.{new}"):
        make(["scene=hydrostatic", f"+scheme.{old}=0.5"])


def test_fs_method_is_refused_naming_surface_method():
    with pytest.raises(ConfigError, match="scheme.surface_method"):
        make(["scene=hydrostatic", "+scheme.fs_method=divergence"])
