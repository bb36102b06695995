"""Domain decomposition on the background cells of the neighbour-search grid.

Every rank owns an axis-aligned box of cells ``(lo, hi)`` (cell index ranges, ``lo <= c < hi``
per axis), so cuts lie on cell boundaries. :func:`bisect` builds the boxes: ``method="rcb"``
bisects recursively along the longest *occupied* axis of each box, splitting its particles in
proportion to the ranks on each side; ``method="slabs"`` makes all cuts along one axis (the
first level's choice). Each level needs only per-axis cell-count histograms of every open box
(one reduction per level when the particles are spread over ranks; no particle moves).

Positions x: (n, d) [m]; cell coordinates c: (n, d) int64; a box: ``(lo, hi)`` lists of d ints.
"""

from __future__ import annotations

import torch

Box = tuple[list[int], list[int]]


def cell_coords(search, x: torch.Tensor) -> torch.Tensor:
    """Cell coordinates (n, d) int64 of positions x (n, d) on ``search``'s grid (periodic
    axes wrapped), clamped into the grid: ``c_k = floor((x_k - lo_k) / h_k)``."""
    lo = torch.tensor(search.lo, device=x.device, dtype=x.dtype)
    size = torch.tensor(search.cell_size, device=x.device, dtype=x.dtype)
    c = torch.floor((search.wrap(x) - lo) / size).to(torch.int64)
    shape = torch.tensor(tuple(search.shape), device=x.device, dtype=torch.int64)
    return torch.minimum(c.clamp(min=0), shape - 1)


def owners(boxes: list[Box], c: torch.Tensor) -> torch.Tensor:
    """(n,) int64 rank whose box holds each cell coordinate of c (n, d); -1 for none."""
    own = torch.full((c.shape[0],), -1, dtype=torch.int64, device=c.device)
    for r, (blo, bhi) in enumerate(boxes):
        lo = torch.tensor(blo, device=c.device)
        hi = torch.tensor(bhi, device=c.device)
        inside = ((c >= lo) & (c < hi)).all(-1)
        own = torch.where(inside, torch.full_like(own, r), own)
    return own


def box_distance2(search, box: Box, x: torch.Tensor) -> torch.Tensor:
    """(n,) squared Euclidean distance [m^2] from positions x (n, d) to the cell box ``box``;
    minimum image on periodic axes (an axis the box spans entirely adds nothing), and no
    distance beyond a non-periodic grid end the box touches (the box extends to infinity)."""
    glo = torch.tensor(search.lo, device=x.device, dtype=x.dtype)
    size = torch.tensor(search.cell_size, device=x.device, dtype=x.dtype)
    shape, periodic = tuple(search.shape), tuple(search.periodic)
    xw = search.wrap(x)
    blo, bhi = box
    d2 = torch.zeros(x.shape[0], device=x.device, dtype=x.dtype)
    for k in range(search.dim):
        a = float(glo[k] + blo[k] * size[k])
        b = float(glo[k] + bhi[k] * size[k])
        xk = xw[:, k]
        if periodic[k]:
            if blo[k] == 0 and bhi[k] == shape[k]:
                continue
            L = search.hi[k] - search.lo[k]
            delta = xk - 0.5 * (a + b)
            delta = delta - L * torch.round(delta / L)
            dk = (delta.abs() - 0.5 * (b - a)).clamp(min=0.0)
        else:
            dk = torch.zeros_like(xk)
            if blo[k] > 0:
                dk = dk + (a - xk).clamp(min=0.0)
            if bhi[k] < shape[k]:
                dk = dk + (xk - b).clamp(min=0.0)
        d2 = d2 + dk * dk
    return d2


def level_histograms(c: torch.Tensor, level) -> torch.Tensor:
    """Concatenated int64 per-axis cell-count histograms of the cells c (n, d) inside each
    box ``(lo, hi, r0, r1)`` of ``level``: box 0 axis 0, box 0 axis 1, ..., box 1 axis 0, ..."""
    hs = []
    for lo, hi, _, _ in level:
        lo_t = torch.tensor(lo, device=c.device)
        hi_t = torch.tensor(hi, device=c.device)
        cin = c[((c >= lo_t) & (c < hi_t)).all(-1)]
        for k in range(len(lo)):
            hs.append(torch.bincount(cin[:, k] - lo[k], minlength=hi[k] - lo[k]))
    return torch.cat(hs).to(torch.int64)


def occupied_extents(hk: list[torch.Tensor], lo, hi, cell_size) -> list[float]:
    """Per-axis length [m] of the occupied cell span of a box from its histograms ``hk``
    (the whole box when empty); -1 for an axis under two cells wide (cannot be cut)."""
    ext = []
    for k in range(len(lo)):
        nz = torch.nonzero(hk[k]).flatten()
        span = (int(nz[-1]) - int(nz[0]) + 1) if nz.numel() else hi[k] - lo[k]
        ok = hi[k] - lo[k] >= 2
        ext.append(span * cell_size[k] if ok else -1.0)
    return ext


def balanced_cut(h: torch.Tensor, nl: int, parts: int) -> int:
    """Cells left of the cut of an axis with histogram h (n,) so that the left side holds
    about ``nl / parts`` of the particles (the cell boundary whose cumulative count is closest
    to that target; cells in that ratio when the box is empty; n when n < 2)."""
    n = int(h.numel())
    total = int(h.sum())
    if n < 2:
        return n  # nothing to split: the left part takes the box
    if total == 0:
        return max(1, min(n - 1, round(n * nl / parts)))
    target = total * nl / parts
    cs = torch.cumsum(h, 0).to(torch.float64)
    j = int(torch.searchsorted(cs, torch.tensor([target], dtype=torch.float64)))
    # boundary after cell j or after cell j-1: whichever is closer to the target
    cands = [jj for jj in (j, j + 1) if 1 <= jj <= n - 1] or [max(1, min(n - 1, j))]
    return min(cands, key=lambda jj: abs(float(cs[jj - 1]) - target))


def bisect(c: torch.Tensor, *, shape, cell_size, parts: int, method: str = "rcb", reduce=None):
    """The ``parts`` boxes (list indexed by rank) of the grid ``shape`` from cell coordinates
    c (n, d). ``reduce``: sums a histogram tensor over ranks (None: c holds all particles).
    ``method``: "rcb" cuts each box along its longest occupied axis, "slabs" always along the
    axis the first level chose; each cut gives the left box ``(r1 - r0) // 2`` ranks."""
    d = len(shape)
    work = [([0] * d, list(shape), 0, parts)]
    done: dict[int, Box] = {}
    slab_axis = None
    while work:
        level = []
        for b in work:
            if b[3] - b[2] == 1:
                done[b[2]] = (b[0], b[1])
            else:
                level.append(b)
        if not level:
            break
        H = level_histograms(c, level)
        if reduce is not None:
            H = reduce(H)
        H = H.cpu()
        work = []
        o = 0
        for lo, hi, r0, r1 in level:
            hk = []
            for k in range(d):
                n = hi[k] - lo[k]
                hk.append(H[o : o + n])
                o += n
            ext = occupied_extents(hk, lo, hi, cell_size)
            if method == "slabs":
                if slab_axis is None:
                    slab_axis = max(range(d), key=lambda k: ext[k])
                axis = slab_axis
            else:
                axis = max(range(d), key=lambda k: ext[k])
            nl = (r1 - r0) // 2
            cut = balanced_cut(hk[axis], nl, r1 - r0)
            left_hi = list(hi)
            left_hi[axis] = lo[axis] + cut
            right_lo = list(lo)
            right_lo[axis] = lo[axis] + cut
            work.append((lo, left_hi, r0, r0 + nl))
            work.append((right_lo, hi, r0 + nl, r1))
    return [done[r] for r in range(parts)]
