"""Background-cell geometric multigrid (the report's preconditioner; NUMERICS.md §6).

Hierarchy:

* level 0 = the unknown particles, operator A_0 = the fine particle operator (an SPD
  V-weighted Laplacian, e.g. :class:`~torchsph.linalg.poisson.ParticleLaplacian`);
* level 1 = the neighbour-search cells (``nl.grid``; each particle's cell is read from
  ``grid.cell``, the sort the search already made is reused);
* level l + 1 = level l's cells coarsened by 2 per axis, until a level holds at most
  ``coarse_size`` unknowns or ``max_levels`` levels exist.

Transfer operators. Prolongation P_l (n_l x n_{l+1}) interpolates from cell centres:
``"bilinear"`` (multilinear in 3D: the 2^d cell centres around each fine point, hat
weights) or ``"constant"`` (the point's own cell; piecewise-constant aggregation, kept for
comparison: NUMERICS §6 found it weak). A cell is a coarse unknown only when it holds at
least one fine unknown (cell mask: cells with only wall dummies, Dirichlet particles or
nothing are dropped); weights to dropped or out-of-grid cells are removed and each row of P
renormalised to sum 1, so constants are interpolated exactly (what Neumann regions need)
and a point's own cell (weight >= 2^-d) is always kept. Restriction is R = P^T. The fine
operator is V-weighted (A = V (-lap)), so R r = P^T r is the volume-weighted restriction
sum_i P_ic V_i r_i of the unweighted residual: P = R^T in the V inner product.

Coarse operators are Galerkin, A_{l+1} = R A_l P (sparse CSR products; symmetric when A_0
is). Boundary conditions enter through A_0 only: Dirichlet (free-surface) rows/columns are
already eliminated there, walls (homogeneous Neumann by truncation) simply have no
couplings, so no coarse-level masks beyond "has an unknown" are needed.

Smoother: damped Jacobi x <- x + omega D^-1 (b - A x), ``pre_sweeps`` before and
``post_sweeps`` after the coarse correction (equal counts -> the cycle is a symmetric
operator and may precondition CG; unequal ones are allowed for (F)GMRES). Coarsest level:
dense Cholesky (``coarse_solver="cholesky"``, up to ``max_dense`` unknowns) or
``coarse_sweeps`` Jacobi sweeps from zero (also symmetric). Cycles: V (gamma = 1) or W
(gamma = 2). The preconditioner is the cycle applied to r from a zero initial guess, i.e.
a fixed linear SPD operator z = B r.

No Python loops over particles or cells: loops run over levels, axes and the 2^d
interpolation corners. Device and dtype follow the fine operator.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from dataclasses import dataclass

import torch

from .preconditioners import Preconditioner

PROLONGATIONS = ("bilinear", "constant")
COARSE_SOLVERS = ("cholesky", "jacobi")
CYCLES = ("V", "W")


# ---------------------------------------------------------------------------- sparse helpers
def make_csr(crow, col, val, shape, index_dtype=torch.int32) -> torch.Tensor:
    if index_dtype == torch.int32 and max(shape) < 2**31 and val.numel() < 2**31:
        crow, col = crow.to(torch.int32), col.to(torch.int32)
    else:
        crow, col = crow.to(torch.int64), col.to(torch.int64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(crow, col, val, shape, check_invariants=False)


def csr_from_coo(row, col, val, shape, *, index_dtype=torch.int32, coalesce=False):
    """CSR matrix from COO triplets (sorted by row, then column; duplicates summed if
    ``coalesce``)."""
    n_rows, n_cols = shape
    key = row.to(torch.int64) * n_cols + col.to(torch.int64)
    key, perm = torch.sort(key)
    val = val[perm]
    if coalesce and key.numel():
        uniq, inv = torch.unique_consecutive(key, return_inverse=True)
        val = torch.zeros(uniq.numel(), device=val.device, dtype=val.dtype).index_add_(0, inv, val)
        key = uniq
    r = torch.div(key, n_cols, rounding_mode="floor")
    c = key - r * n_cols
    crow = torch.zeros(n_rows + 1, device=val.device, dtype=torch.int64)
    crow[1:] = torch.cumsum(torch.bincount(r, minlength=n_rows), 0)
    return make_csr(crow, c, val, shape, index_dtype)


def csr_rows(A: torch.Tensor) -> torch.Tensor:
    """Row index of every stored entry of a CSR matrix (int64)."""
    crow = A.crow_indices().to(torch.int64)
    counts = crow[1:] - crow[:-1]
    return torch.repeat_interleave(torch.arange(A.shape[0], device=crow.device), counts)


def csr_diagonal(A: torch.Tensor) -> torch.Tensor:
    """Diagonal of a square CSR matrix (n,)."""
    rows = csr_rows(A)
    cols = A.col_indices().to(torch.int64)
    vals = A.values()
    on = rows == cols
    d = torch.zeros(A.shape[0], device=vals.device, dtype=vals.dtype)
    return d.index_add_(0, rows[on], vals[on])


def csr_transpose(A: torch.Tensor, *, index_dtype=torch.int32) -> torch.Tensor:
    """Transpose of a CSR matrix, as CSR."""
    rows = csr_rows(A)
    cols = A.col_indices().to(torch.int64)
    return csr_from_coo(cols, rows, A.values(), (A.shape[1], A.shape[0]), index_dtype=index_dtype)


def csr_matmul(A: torch.Tensor, B: torch.Tensor, *, index_dtype=torch.int32) -> torch.Tensor:
    """Sparse product A @ B (CSR x CSR -> CSR), computed in COO by ``torch.sparse.mm``.

    The direct CSR @ CSR product leaks memory on the CPU build (torch 2.13: about 85 MB per
    product at 2e4 rows, never freed; a dx = 0.0025 m ISPH dam break was OOM-killed at 19 GB
    after 3500 multigrid set-ups); the COO product does not (tests/linalg/test_multigrid.py)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if A.layout == torch.sparse_csr and A.device.type == "cpu":
            C = torch.sparse.mm(A.to_sparse_coo(), B.to_sparse_coo()).coalesce()
        else:
            C = A @ B
    if C.layout != torch.sparse_csr:
        C = C.to_sparse_csr()
    return make_csr(C.crow_indices(), C.col_indices(), C.values(), tuple(C.shape), index_dtype)


def _col(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Broadcast a per-row vector v (n,) against x (n,) or (n, k)."""
    return v if x.dim() == 1 else v.reshape(-1, *([1] * (x.dim() - 1)))


def spmv(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """A @ x for a CSR matrix and x of shape (n,) or (n, k)."""
    if x.dim() <= 2:
        return A @ x
    return (A @ x.reshape(x.shape[0], -1)).reshape(A.shape[0], *x.shape[1:])


# ---------------------------------------------------------------------------- prolongation
def _hat_corners(coords, offset, shp, st, periodic, dof_of_cell):
    """Coarse unknowns and unnormalised multilinear hat weights of the 2^d coarse cells around
    each fine point: ``w = prod_k (|t_k| if the corner steps along k else 1 - |t_k|)``, with
    ``t = clamp(offset, -0.5, 0.5)`` and the step towards the side of ``t``; periodic axes wrap,
    corners outside the grid or on dropped cells get unknown -1 and weight 0.

    Args: coords, offset (n, d) as in :func:`hat_prolongation`; shp, st (d,) int64 coarse
    grid shape and linear strides. Returns col (n, 2^d) int64, w (n, 2^d).
    """
    d = coords.shape[1]
    dev = coords.device
    t = offset.clamp(-0.5, 0.5)
    step = torch.where(t >= 0, 1, -1).to(torch.int64)  # neighbour side per axis
    w_nb = t.abs()
    w_own = 1.0 - w_nb
    per = torch.tensor(periodic, device=dev)
    corners = list(itertools.product((0, 1), repeat=d))
    cols, wts = [], []
    for corner in corners:
        sel = torch.tensor(corner, device=dev, dtype=torch.int64)
        c = coords + sel * step
        c = torch.where(per, torch.remainder(c, shp), c)
        valid = ((c >= 0) & (c < shp)).all(-1)
        lin = (c.clamp(min=0) * st).sum(-1).clamp(max=dof_of_cell.numel() - 1)
        dof = torch.where(valid, dof_of_cell[lin], torch.full_like(lin, -1))
        w = torch.where(sel.bool(), w_nb, w_own).prod(-1)
        w = torch.where(dof >= 0, w, torch.zeros_like(w))
        cols.append(dof)
        wts.append(w)
    return torch.stack(cols, 1), torch.stack(wts, 1)


def hat_prolongation(
    coords: torch.Tensor,
    offset: torch.Tensor,
    shape: tuple[int, ...],
    periodic: tuple[bool, ...],
    dof_of_cell: torch.Tensor,
    n_coarse: int,
    *,
    kind: str = "bilinear",
    index_dtype=torch.int32,
) -> torch.Tensor:
    """Prolongation from coarse-cell centres to fine points, as CSR (n_fine x n_coarse).

    Args:
        coords: (n, d) int64 coarse cell of each fine point (its own cell).
        offset: (n, d) position relative to that cell's centre, in coarse cell widths,
            in [-0.5, 0.5] (clamped).
        shape, periodic: the coarse grid.
        dof_of_cell: (prod(shape),) coarse unknown index per cell, -1 for dropped cells.
        n_coarse: number of coarse unknowns.
        kind: "bilinear" (multilinear hat weights, 2^d corners) or "constant".
    """
    n = coords.shape[0]
    dev = coords.device
    dtype = offset.dtype
    shp = torch.tensor(shape, device=dev, dtype=torch.int64)
    strides = [1]
    for s in shape[:-1]:
        strides.append(strides[-1] * s)
    st = torch.tensor(strides, device=dev, dtype=torch.int64)
    if kind == "constant":
        lin = (coords * st).sum(-1)
        dof = dof_of_cell[lin]
        if bool((dof < 0).any()):
            raise RuntimeError("constant prolongation: a fine point's own cell was dropped")
        crow = torch.arange(n + 1, device=dev, dtype=torch.int64)
        return make_csr(
            crow, dof, torch.ones(n, device=dev, dtype=dtype), (n, n_coarse), index_dtype
        )
    if kind != "bilinear":
        raise ValueError(f"prolongation must be one of {PROLONGATIONS}, got {kind!r}")
    col, w = _hat_corners(coords, offset, shp, st, periodic, dof_of_cell)
    s = w.sum(1, keepdim=True)
    if bool((s <= 0).any()):
        raise RuntimeError("bilinear prolongation: a fine point has no kept coarse cell")
    w = w / s
    # sort each row's corners by column (dropped ones last), no global sort
    col = torch.where(w > 0, col, torch.full_like(col, n_coarse))
    col, perm = torch.sort(col, dim=1)
    w = torch.gather(w, 1, perm)
    valid = col < n_coarse
    if bool(((col[:, 1:] == col[:, :-1]) & valid[:, 1:]).any()):
        # corners of one point on the same (periodic) cell: sum them
        row = torch.arange(n, device=dev).unsqueeze(1).expand_as(col)
        return csr_from_coo(
            row[valid],
            col[valid],
            w[valid],
            (n, n_coarse),
            index_dtype=index_dtype,
            coalesce=True,
        )
    crow = torch.zeros(n + 1, device=dev, dtype=torch.int64)
    crow[1:] = torch.cumsum(valid.sum(1), 0)
    return make_csr(crow, col[valid], w[valid], (n, n_coarse), index_dtype)


def _coarsen_shape(shape):
    return tuple((s + 1) // 2 for s in shape)


# ---------------------------------------------------------------------------- levels
@dataclass
class Level:
    """One level: operator A (CSR, n x n), omega / diag(A), and the prolongation P from
    the next coarser level (n x n_coarse; None on the coarsest) with R = P^T."""

    A: torch.Tensor
    dinv: torch.Tensor
    n: int
    shape: tuple[int, ...] | None = None
    P: torch.Tensor | None = None
    R: torch.Tensor | None = None

    @property
    def nnz(self) -> int:
        return int(self.A.values().numel())


def _check_options(
    prolongation, coarse_solver, cycle, omega, pre_sweeps, post_sweeps, max_levels, coarse_size
) -> None:
    """ValueError naming the multigrid option and what is allowed."""
    if prolongation not in PROLONGATIONS:
        raise ValueError(f"prolongation must be one of {PROLONGATIONS}, got {prolongation!r}")
    if coarse_solver not in COARSE_SOLVERS:
        raise ValueError(f"coarse_solver must be one of {COARSE_SOLVERS}, got {coarse_solver!r}")
    if cycle not in CYCLES:
        raise ValueError(f"cycle must be one of {CYCLES}, got {cycle!r}")
    if not 0 < omega <= 1.0:
        raise ValueError(f"omega must be in (0, 1], got {omega}")
    if pre_sweeps < 0 or post_sweeps < 0 or pre_sweeps + post_sweeps < 1:
        raise ValueError(
            f"need pre_sweeps, post_sweeps >= 0 and at least one sweep in all, got "
            f"{pre_sweeps}, {post_sweeps}"
        )
    if int(max_levels) < 2:
        raise ValueError(f"max_levels must be >= 2 (particles + cells), got {max_levels}")
    if int(coarse_size) < 1:
        raise ValueError(f"coarse_size must be >= 1, got {coarse_size}")


class BackgroundCellMultigrid(Preconditioner):
    """Geometric multigrid preconditioner on the neighbour-search cell grid.

    Args:
        op: the fine operator: an object with ``to_csr()`` (SPD CSR over the unknowns) and
            ``index`` ((n,) particle index of each unknown in the sorted particle order),
            e.g. :class:`~torchsph.linalg.poisson.ParticleLaplacian`; or a CSR tensor with
            ``index`` given.
        grid: the :class:`~torchsph.neighbours.CellGrid` of the neighbour list the operator
            was built on (level 1).
        x: (N, d) particle positions [m] in the sorted order (for the bilinear weights; may
            have moved within the Verlet skin since the build).
        index: (n,) unknown -> particle index, when ``op`` is a bare CSR tensor.
        max_levels: most levels, particles included (>= 2).
        coarse_size: stop coarsening once a level has at most this many unknowns.
        pre_sweeps, post_sweeps: damped-Jacobi sweeps before / after the coarse correction
            (equal for a symmetric cycle, as CG needs).
        omega: Jacobi damping (0 < omega <= 1; 0.8 default, 2/3 classic).
        cycle: "V" or "W".
        prolongation: "bilinear" or "constant".
        coarse_solver: "cholesky" (dense, up to ``max_dense`` unknowns, else Jacobi) or
            "jacobi" (``coarse_sweeps`` sweeps from zero).
        coarse_sweeps: Jacobi sweeps on the coarsest level when it is not factorised.
        max_dense: largest coarsest level factorised densely.

    Attributes:
        levels: list of :class:`Level`, 0 = particles.
        setup_seconds: wall time of the hierarchy set-up.
        symmetric: pre_sweeps == post_sweeps (the cycle is then a symmetric operator).
    """

    def __init__(
        self,
        op,
        grid,
        x: torch.Tensor,
        *,
        index: torch.Tensor | None = None,
        max_levels: int = 10,
        coarse_size: int = 1000,
        pre_sweeps: int = 2,
        post_sweeps: int = 2,
        omega: float = 0.8,
        cycle: str = "V",
        prolongation: str = "bilinear",
        coarse_solver: str = "cholesky",
        coarse_sweeps: int = 50,
        max_dense: int = 5000,
    ):
        t0 = time.perf_counter()
        _check_options(
            prolongation,
            coarse_solver,
            cycle,
            omega,
            pre_sweeps,
            post_sweeps,
            max_levels,
            coarse_size,
        )
        self.pre_sweeps, self.post_sweeps = int(pre_sweeps), int(post_sweeps)
        self.omega = float(omega)
        self.cycle = cycle
        self.gamma = 1 if cycle == "V" else 2
        self.prolongation = prolongation
        self.coarse_sweeps = int(coarse_sweeps)
        self.symmetric = self.pre_sweeps == self.post_sweeps

        if isinstance(op, torch.Tensor):
            A0 = op if op.layout == torch.sparse_csr else op.to_sparse_csr()
            if index is None:
                raise ValueError("BackgroundCellMultigrid: pass index= with a bare CSR operator")
        else:
            A0 = op.to_csr()
            index = op.index if index is None else index
        n0 = A0.shape[0]
        if index.numel() != n0:
            raise ValueError(f"index has {index.numel()} entries, the operator {n0} rows")
        self.dim = grid.dim
        diag0 = op.diagonal() if hasattr(op, "diagonal") else csr_diagonal(A0)
        levels = [Level(A=A0, dinv=self._dinv(diag0), n=n0)]
        if n0 > 0:
            self._coarsen(levels, grid, x, index, max_levels, coarse_size)
        self.levels = levels
        self._factor_coarsest(coarse_solver, max_dense)
        self.setup_seconds = time.perf_counter() - t0

    def _coarsen(self, levels, grid, x, index, max_levels: int, coarse_size: int) -> None:
        """Append the cell levels to ``levels``: particles -> neighbour-search cells, then
        cells coarsened by 2 per axis, Galerkin R A P on each (P: hat or constant weights)."""
        A0 = levels[0].A
        dev, dtype = A0.values().device, A0.values().dtype
        cell = grid.cell[index]
        coords = grid.coords(cell)
        u = (x[index].to(dtype) - grid.lo.to(dtype)) / grid.cell_size.to(dtype)
        offset = u - coords.to(dtype) - 0.5
        shape = tuple(grid.shape)
        periodic = tuple(grid.periodic)
        while len(levels) < max_levels and levels[-1].n > coarse_size:
            kept = torch.bincount(self._lin(coords, shape), minlength=math.prod(shape)) > 0
            n_c = int(kept.sum())
            if n_c >= levels[-1].n:  # no reduction (tiny problem): stop
                break
            dof = torch.full((math.prod(shape),), -1, device=dev, dtype=torch.int64)
            dof[kept] = torch.arange(n_c, device=dev)
            P = hat_prolongation(coords, offset, shape, periodic, dof, n_c, kind=self.prolongation)
            R = csr_transpose(P)
            Ac = csr_matmul(R, csr_matmul(levels[-1].A, P))
            levels[-1].P, levels[-1].R = P, R
            levels.append(Level(A=Ac, dinv=self._dinv(csr_diagonal(Ac)), n=n_c, shape=shape))
            # ---- next: this level's kept cells become the fine points
            cells = torch.nonzero(kept).flatten()
            coords = self._coords(cells, shape)
            new_shape = _coarsen_shape(shape)
            periodic = tuple(p and s % 2 == 0 for p, s in zip(periodic, shape))
            offset = (
                (coords.to(dtype) + 0.5) / 2.0
                - torch.div(coords, 2, rounding_mode="floor").to(dtype)
                - 0.5
            )
            coords = torch.div(coords, 2, rounding_mode="floor")
            shape = new_shape

    def _factor_coarsest(self, coarse_solver: str, max_dense: int) -> None:
        """Dense Cholesky of the coarsest level (a symmetric pseudo-inverse if it is
        singular), or Jacobi sweeps above ``max_dense`` unknowns."""
        Lc = self.levels[-1]
        dtype = Lc.A.values().dtype
        self._chol = None
        self.coarse_solver = coarse_solver
        if coarse_solver == "cholesky" and 0 < Lc.n <= max_dense:
            dense = Lc.A.to_dense()
            dense = 0.5 * (dense + dense.T)
            L, info = torch.linalg.cholesky_ex(dense.to(torch.float64))
            if int(info) == 0:
                self._chol = L.to(dtype)
            else:
                # singular / indefinite coarse matrix: symmetric pseudo-inverse instead
                evals, evecs = torch.linalg.eigh(dense.to(torch.float64))
                cut = evals.abs().max() * 1e-12
                inv = torch.where(evals > cut, 1.0 / evals, torch.zeros_like(evals))
                self._pinv = ((evecs * inv) @ evecs.T).to(dtype)
                self.coarse_solver = "pinv"
        elif coarse_solver == "cholesky":
            self.coarse_solver = "jacobi"

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _dinv(diag):
        safe = torch.where(diag > 0, diag, torch.ones_like(diag))
        return torch.where(diag > 0, 1.0 / safe, torch.zeros_like(diag))

    @staticmethod
    def _lin(coords, shape):
        s, st = 1, []
        for n in shape:
            st.append(s)
            s *= n
        return (coords * torch.tensor(st, device=coords.device)).sum(-1)

    @staticmethod
    def _coords(lin, shape):
        out, s = [], 1
        for n in shape:
            out.append((lin // s) % n)
            s *= n
        return torch.stack(out, -1)

    # ------------------------------------------------------------------ cycle
    def _smooth(self, lev: Level, b, x, sweeps):
        w = self.omega
        dinv = _col(lev.dinv, b)
        for _ in range(sweeps):
            if x is None:
                x = w * dinv * b
            else:
                x = x + w * dinv * (b - spmv(lev.A, x))
        return x

    def _coarse(self, b):
        lev = self.levels[-1]
        if self._chol is not None:
            bb = b if b.dim() == 2 else b[:, None]
            z = torch.cholesky_solve(bb, self._chol)
            return z if b.dim() == 2 else z[:, 0]
        if self.coarse_solver == "pinv":
            return self._pinv @ b
        return self._smooth(lev, b, None, self.coarse_sweeps)

    def _cycle(self, l: int, b):
        if l == len(self.levels) - 1:
            return self._coarse(b)
        lev = self.levels[l]
        x = self._smooth(lev, b, None, self.pre_sweeps)
        for _ in range(self.gamma):
            r = b if x is None else b - spmv(lev.A, x)
            e = self._cycle(l + 1, spmv(lev.R, r))
            x = spmv(lev.P, e) if x is None else x + spmv(lev.P, e)
        return self._smooth(lev, b, x, self.post_sweeps)

    def __call__(self, r: torch.Tensor) -> torch.Tensor:
        """One cycle from a zero initial guess: z = B r (r: (n,) or (n, k))."""
        if self.levels[0].n == 0:
            return torch.zeros_like(r)
        return self._cycle(0, r)

    # ------------------------------------------------------------------ stats
    def info(self) -> dict:
        """Level sizes, non-zeros, complexities and set-up time."""
        nnz = [lev.nnz for lev in self.levels]
        ns = [lev.n for lev in self.levels]
        return {
            "levels": len(self.levels),
            "sizes": ns,
            "nnz": nnz,
            "operator_complexity": sum(nnz) / max(nnz[0], 1),
            "grid_complexity": sum(ns) / max(ns[0], 1),
            "coarse_solver": self.coarse_solver,
            "cycle": self.cycle,
            "sweeps": (self.pre_sweeps, self.post_sweeps),
            "omega": self.omega,
            "prolongation": self.prolongation,
            "setup_seconds": self.setup_seconds,
        }

    def __repr__(self) -> str:
        i = self.info()
        return (
            f"BackgroundCellMultigrid(levels={i['sizes']}, {self.cycle}({self.pre_sweeps},"
            f"{self.post_sweeps}), omega={self.omega}, {self.prolongation}, "
            f"coarse={self.coarse_solver}, setup={self.setup_seconds:.3f}s)"
        )
