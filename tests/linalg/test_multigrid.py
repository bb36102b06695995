"""Background-cell multigrid: symmetry, transfer operators, MG-PCG on the manufactured
Poisson problem (error and iteration growth vs Jacobi-PCG), float32, 3D, fragments."""

from __future__ import annotations

import math

import pytest
import torch

from torchsph.kernels import WendlandC2
from torchsph.linalg import (
    BackgroundCellMultigrid,
    JacobiPreconditioner,
    ParticleLaplacian,
    cg,
    gmres,
    make_solver,
)
from torchsph.neighbours import NeighbourSearch
from torchsph.operators import pair_geometry


def manufactured(n_side, dim=2, dtype=torch.float64, disorder=0.0, periodic=False):
    """Unit square/cube, lattice fluid, 3 wall-dummy layers on the Neumann sides (inactive),
    3 Dirichlet layers above the top holding p = cos(pi x) [cos(pi y)] cos(pi z_top / 2)."""
    dx = 1.0 / n_side
    nw = 3
    ax = [(torch.arange(-nw, n_side + nw, dtype=dtype) + 0.5) * dx] * dim
    x = torch.stack([g.reshape(-1) for g in torch.meshgrid(*ax, indexing="ij")], 1)
    lateral = ((x[:, :-1] > 0) & (x[:, :-1] < 1)).all(1)
    x = x[(x[:, -1] < 1) | lateral]
    fluid = ((x > 0) & (x < 1)).all(1)
    dirichlet = (x[:, -1] > 1) & ((x[:, :-1] > 0) & (x[:, :-1] < 1)).all(1)
    if disorder:
        g = torch.Generator().manual_seed(0)
        jit = (torch.rand(x.shape, generator=g, dtype=dtype) * 2 - 1) * disorder * dx
        x = torch.where(fluid[:, None], x + jit, x)
    k = WendlandC2(dim, 1.2 * dx)
    ns = NeighbourSearch(support=k.support, lo=[-nw * dx] * dim, hi=[1 + nw * dx] * dim)
    nl = ns.build(x)
    x, fluid, dirichlet = x[nl.order], fluid[nl.order], dirichlet[nl.order]
    pairs = pair_geometry(x, nl, k)
    V = torch.full((x.shape[0],), dx**dim, dtype=dtype)
    pex = torch.cos(0.5 * math.pi * x[:, -1])
    for a in range(dim - 1):
        pex = pex * torch.cos(math.pi * x[:, a])
    f = ((dim - 1) + 0.25) * math.pi**2 * pex
    A = ParticleLaplacian.from_pairs(pairs, V, dirichlet=dirichlet, active=fluid | dirichlet)
    b = A.rhs(f, pex)
    return A, b, nl, x, pex


@pytest.fixture(scope="module")
def prob2d():
    return manufactured(40)


def sym_defect(M, n, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, dtype=dtype, generator=g)
    y = torch.randn(n, dtype=dtype, generator=g)
    return float(
        (torch.dot(M(x), y) - torch.dot(x, M(y))).abs()
        / (torch.linalg.norm(x) * torch.linalg.norm(y))
    )


# ---------------------------------------------------------------------------- structure
def test_vcycle_symmetric_and_positive(prob2d):
    A, b, nl, x, _ = prob2d
    for kw in (
        {},
        {"cycle": "W"},
        {"prolongation": "constant"},
        {"pre_sweeps": 1, "post_sweeps": 1},
        {"coarse_solver": "jacobi", "coarse_size": 50},
    ):
        M = BackgroundCellMultigrid(A, nl.grid, x, **{"coarse_size": 200, **kw})
        assert len(M.levels) >= 3, kw
        assert sym_defect(M, A.n) < 1e-12, kw
        g = torch.Generator().manual_seed(1)
        v = torch.randn(A.n, dtype=torch.float64, generator=g)
        assert float(torch.dot(v, M(v))) > 0
    # unequal sweeps: not symmetric (flagged), fine for GMRES
    M = BackgroundCellMultigrid(A, nl.grid, x, pre_sweeps=1, post_sweeps=3)
    assert not M.symmetric and sym_defect(M, A.n) > 1e-8
    res = gmres(A, b, M=M, rtol=1e-8)
    assert res.converged and res.iterations < 20


def test_vcycle_symmetric_3d():
    A, b, nl, x, _ = manufactured(10, dim=3)
    M = BackgroundCellMultigrid(A, nl.grid, x, coarse_size=20)
    assert len(M.levels) >= 3
    assert sym_defect(M, A.n) < 1e-12


def test_transfer_operators(prob2d):
    A, b, nl, x, _ = prob2d
    M = BackgroundCellMultigrid(A, nl.grid, x, coarse_size=50)
    for lev in M.levels[:-1]:
        P = lev.P.to_dense()
        assert torch.allclose(P.sum(1), torch.ones(P.shape[0], dtype=P.dtype))  # constants
        assert torch.allclose(lev.R.to_dense(), P.T)
        assert float(P.min()) >= 0
    for lev, nxt in zip(M.levels[:-1], M.levels[1:]):
        Ac = lev.P.to_dense().T @ lev.A.to_dense() @ lev.P.to_dense()
        assert torch.allclose(nxt.A.to_dense(), Ac, atol=1e-12 * Ac.abs().max())
    # level 1 = the neighbour-search cells holding an unknown
    cells = torch.unique(nl.grid.cell[A.index])
    assert M.levels[1].n == cells.numel()


def test_hat_prolongation_interpolates_linear_fields():
    """Bilinear P from cell centres reproduces a linear field at every fine point whose
    corners are all kept (interior), to round-off; on a periodic axis the wrapped corners
    are the cells across the seam, and every row sums to 1."""
    from torchsph.linalg.transfer import ell_to_csr, hat_ell

    g = torch.Generator().manual_seed(3)
    shape, n = (7, 5), 400
    u = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([7.0, 5.0])
    coords = u.floor().to(torch.int64)
    offset = u - coords - 0.5
    dof = torch.arange(35)
    centres = torch.stack([(dof % 7) + 0.5, (dof // 7) + 0.5], 1).to(torch.float64)
    f = 0.3 + 1.7 * centres[:, 0] - 0.9 * centres[:, 1]
    for periodic in ((False, False), (True, False)):
        col, w, corner = hat_ell(coords, offset, shape, periodic, dof)
        P = ell_to_csr(col, w, 35).to_dense()
        assert torch.allclose(P.sum(1), torch.ones(n, dtype=torch.float64), atol=1e-15)
        lo, hi = torch.tensor([0.5, 0.5]), torch.tensor([6.5, 4.5])
        interior = ((u > lo) & (u < hi)).all(1)
        exact = 0.3 + 1.7 * u[:, 0] - 0.9 * u[:, 1]
        err = (P @ f - exact)[interior].abs().max()
        assert float(err) < 1e-13
        assert bool(((corner >= -1) & (corner <= 1)).all())
    # periodic in x: a point near x = 0 takes weight from the last column of cells
    edge = (u[:, 0] < 0.5) & (u[:, 1] > 0.5) & (u[:, 1] < 4.5)
    assert bool(edge.any())
    last = (dof % 7) == 6
    assert bool((P[edge][:, last].sum(1) > 0).all())


# ---------------------------------------------------------------------------- MG-PCG
def test_mgpcg_manufactured_error_and_iteration_growth():
    its_mg, its_j, errs = [], [], []
    for n_side in (32, 64):
        A, b, nl, x, pex = manufactured(n_side)
        M = BackgroundCellMultigrid(A, nl.grid, x)
        res = cg(A, b, M=M, rtol=1e-8, maxiter=100)
        assert res.converged
        rj = cg(A, b, M=JacobiPreconditioner(A.diagonal()), rtol=1e-8, maxiter=5000)
        assert rj.converged
        # same discrete solution, and discretisation-level error vs the analytic one
        assert float((res.x - rj.x).abs().max()) < 1e-6
        err = float((A.scatter(res.x, pex) - pex)[A.index].abs().max())
        errs.append(err)
        its_mg.append(res.iterations)
        its_j.append(rj.iterations)
    assert max(errs) < 0.1, errs  # Morris at h = 1.2 dx: a few per cent (not consistent)
    assert its_mg[1] <= 1.3 * its_mg[0] and its_mg[1] <= 12, its_mg
    assert its_j[1] >= 1.6 * its_j[0], its_j


def test_mgpcg_disordered_and_warm_start():
    A, b, nl, x, pex = manufactured(40, disorder=0.2)
    M = BackgroundCellMultigrid(A, nl.grid, x)
    res = cg(A, b, M=M, rtol=1e-8)
    assert res.converged and res.iterations <= 12
    res2 = cg(A, b, x0=res.x + 1e-6 * torch.randn_like(res.x), M=M, rtol=1e-8)
    assert res2.converged and res2.iterations < res.iterations


def test_mgpcg_3d():
    A, b, nl, x, pex = manufactured(14, dim=3)
    M = BackgroundCellMultigrid(A, nl.grid, x, coarse_size=100)
    res = cg(A, b, M=M, rtol=1e-8)
    assert res.converged and res.iterations <= 12
    err = float((A.scatter(res.x, pex) - pex)[A.index].abs().max())
    assert err < 0.25  # coarse 3D lattice (14 per side)


def test_float32_cycle_inside_float64_cg(prob2d):
    """A float32 V-cycle (cycle_dtype) preconditioning float64 CG: the hierarchy is stored in
    float32, z comes back in float64, CG reaches rtol 1e-10 (float64 residuals) in the
    iterations of the float64 cycle (+1), and the cycle differs from the float64 one by
    float32 round-off only."""
    A, b, nl, x, _ = prob2d
    M64 = BackgroundCellMultigrid(A, nl.grid, x)
    M32 = BackgroundCellMultigrid(A, nl.grid, x, cycle_dtype="float32")
    assert M32.levels[1].A.values().dtype == torch.float32
    assert M32.levels[0].P.values().dtype == torch.float32
    r = torch.randn(A.n, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    z64, z32 = M64(r), M32(r)
    assert z32.dtype == torch.float64
    assert float((z32 - z64).norm() / z64.norm()) < 1e-5
    r64 = cg(A, b, M=M64, rtol=1e-10)
    r32 = cg(A, b, M=M32, rtol=1e-10)
    assert r32.converged and r32.iterations <= r64.iterations + 1
    true = float(torch.linalg.vector_norm(b - A.apply(r32.x)) / torch.linalg.vector_norm(b))
    assert true < 2e-10


def test_float32_path():
    A, b, nl, x, pex = manufactured(32, dtype=torch.float32)
    M = BackgroundCellMultigrid(A, nl.grid, x)
    assert M.levels[1].A.values().dtype == torch.float32
    res = cg(A, b, M=M, rtol=1e-4)  # float32 residual floor ~1e-6..1e-5 relative
    assert res.converged and res.x.dtype == torch.float32
    err = float((A.scatter(res.x, pex) - pex)[A.index].abs().max())
    assert err < 0.1
    # an impossible tolerance in float32 ends as not-converged, never hangs
    res = cg(A, b, M=M, rtol=1e-12, maxiter=60)
    assert not res.converged


def test_fragmented_islands_and_solver_config():
    """Many small Dirichlet islands plus an isolated droplet; via make_solver (mgcg)."""
    n = 48
    A0, _, nl, x, _ = manufactured(n)
    V = torch.full((x.shape[0],), (1.0 / n) ** 2, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    centres = torch.rand(25, 2, generator=g, dtype=torch.float64) * 0.8 + 0.1
    rad = (0.5 + 3.5 * torch.rand(25, generator=g, dtype=torch.float64)) / n
    d2 = ((x[:, None, :] - centres[None]) ** 2).sum(-1)
    drops = (d2 < rad**2).any(1)
    body = (x[:, 1] > 0) & (x[:, 1] < 0.3) & (x[:, 0] > 0) & (x[:, 0] < 1)
    fluid = body | (drops & (x > 0).all(1) & (x < 1).all(1))
    # free surface: fluid particles with a non-fluid neighbour inside the domain
    nbr_missing = torch.zeros(x.shape[0], dtype=torch.bool)
    inside = (x[:, 0] > 0) & (x[:, 0] < 1) & (x[:, 1] > 0)
    nbr_missing[nl.i[fluid[nl.i] & ~fluid[nl.j] & inside[nl.j]]] = True
    dirichlet = fluid & nbr_missing
    # a droplet with no free surface marked (nothing else near it): must be pinned
    c0 = torch.tensor([0.5, 0.8], dtype=torch.float64)
    r2 = ((x - c0) ** 2).sum(1)
    fluid = fluid & (r2 > (8.0 / n) ** 2)
    dirichlet = dirichlet & fluid
    fluid = fluid | (r2 < (3.0 / n) ** 2)
    from torchsph.kernels import WendlandC2 as W
    from torchsph.operators import morris_weights
    from torchsph.operators import pair_geometry as pg

    pairs = pg(x, nl, W(2, 1.2 / n))
    A = ParticleLaplacian(
        pairs.i, pairs.j, morris_weights(V, pairs), V, dirichlet=dirichlet, active=fluid
    )
    assert A.n_isolated >= 1
    f = torch.ones(x.shape[0], dtype=torch.float64)
    b = A.rhs(f)
    solver = make_solver({"method": "cg", "preconditioner": "multigrid"})
    res = solver.solve(A, b, grid=nl.grid, x=x)
    assert res.converged and res.iterations <= 20 and not res.info.get("fallback")
    rj = make_solver({"preconditioner": "jacobi", "maxiter": 5000}).solve(A, b)
    assert rj.converged and float((res.x - rj.x).abs().max()) < 1e-6 * float(rj.x.abs().max())


def test_csr_matmul_matches_dense_and_does_not_leak():
    """csr_matmul = dense product (1e-12), and 30 Galerkin-sized products at 1e4 rows grow the
    peak RSS by < 150 MB (torch's CSR @ CSR leaked ~40 MB per product here, never freed)."""
    import resource

    from torchsph.linalg.multigrid import csr_matmul

    def rand_csr(n, m, per_row, seed):
        g = torch.Generator().manual_seed(seed)
        rows = torch.arange(n).repeat_interleave(per_row)
        cols = torch.randint(0, m, (n * per_row,), generator=g)
        vals = torch.rand(n * per_row, generator=g, dtype=torch.float64)
        coo = torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, (n, m))
        return coo.coalesce().to_sparse_csr()

    A, P = rand_csr(300, 300, 7, 0), rand_csr(300, 60, 4, 1)
    C = csr_matmul(A, P)
    assert torch.allclose(C.to_dense(), A.to_dense() @ P.to_dense(), rtol=0, atol=1e-12)
    n = 10_000
    A, P = rand_csr(n, n, 20, 2), rand_csr(n, 2500, 4, 3)
    csr_matmul(A, P)  # warm-up
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for _ in range(30):
        csr_matmul(A, P)
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 150, grown_mb
