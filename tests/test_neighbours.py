import pytest
import torch

from torchsph.neighbours import NeighbourOverflow, NeighbourSearch, brute_force_pairs


def _pairs_of(nl):
    return set(zip(nl.i.tolist(), nl.j.tolist()))


CASES = [
    (2, None, "random"),
    (2, [True, False], "random"),
    (2, [True, True], "lattice"),
    (3, None, "random"),
    (3, [True, False, True], "random"),
    (3, [True, True, True], "lattice"),
]


@pytest.mark.parametrize("dim,periodic,layout", CASES)
def test_pairs_equal_brute_force(dim, periodic, layout):
    gen = torch.Generator().manual_seed(1)
    if layout == "random":
        x = torch.rand(600 if dim == 2 else 400, dim, generator=gen, dtype=torch.float64)
    else:  # lattice points on cell faces: spacing divides the cell size
        n = 20 if dim == 2 else 8
        ax = torch.arange(n, dtype=torch.float64) / n
        x = torch.stack(torch.meshgrid(*([ax] * dim), indexing="ij"), -1).reshape(-1, dim)
    search = NeighbourSearch(
        support=0.2, lo=[0] * dim, hi=[1] * dim, periodic=periodic, skin=0.05, max_candidates=7000
    )
    nl = search.build(x)
    xs = x[nl.order]
    period = search.period("cpu", torch.float64) if periodic else None
    assert _pairs_of(nl) == brute_force_pairs(xs, 0.25, period)
    # CSR: sorted by i, row pointer consistent
    assert bool((nl.i[1:] >= nl.i[:-1]).all())
    assert torch.equal(nl.row_ptr[1:] - nl.row_ptr[:-1], torch.bincount(nl.i, minlength=x.shape[0]))
    # unsorted build gives the same pairs in the original order
    nl2 = search.build(x, sort=False)
    assert _pairs_of(nl2) == brute_force_pairs(x, 0.25, period)


def test_points_exactly_on_cell_faces_and_cutoff():
    # cell size 0.25; points on faces and pairs exactly at the cutoff distance (excluded)
    x = torch.tensor(
        [[0.25, 0.25], [0.5, 0.25], [0.25, 0.5], [0.0, 0.0], [0.7499, 0.25]], dtype=torch.float64
    )
    search = NeighbourSearch(support=0.25, lo=[0, 0], hi=[1, 1])
    nl = search.build(x)
    xs = x[nl.order]
    assert _pairs_of(nl) == brute_force_pairs(xs, 0.25)


def test_verlet_skin_rebuild_decision_and_overflow():
    x = torch.rand(200, 2, dtype=torch.float64) * 0.8 + 0.1
    search = NeighbourSearch(support=0.1, lo=[0, 0], hi=[1, 1], skin=0.02)
    nl = search.build(x)
    xs = x[nl.order]
    assert not search.needs_rebuild(nl, xs + 0.0099 / 2**0.5)
    assert search.needs_rebuild(nl, xs + 0.0101 / 2**0.5)
    # the reused list still contains every pair within the support after a sub-skin move
    moved = xs + (torch.rand_like(xs) - 0.5) * 0.0099
    assert brute_force_pairs(moved, 0.1) <= _pairs_of(nl)
    with pytest.raises(NeighbourOverflow, match="outside the domain"):
        search.build(torch.tensor([[0.5, 0.5], [1.2, 0.5]], dtype=torch.float64))
    assert search.overflow(torch.tensor([[0.5, 0.5], [1.2, 0.5]])).tolist() == [False, True]


def test_periodic_box_too_small_is_an_error():
    with pytest.raises(ValueError, match="at least 3"):
        NeighbourSearch(support=0.4, lo=[0, 0], hi=[1, 1], periodic=[True, True])


def test_pair_list_memory_is_bounded():
    # a 2D lattice at the default kernel (quintic, h = 1.3 dx) and skin (0.15 support)
    dx = 0.01
    ax = torch.arange(100, dtype=torch.float64) * dx
    x = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    search = NeighbourSearch(support=2.6 * dx, lo=[-0.05, -0.05], hi=[1.05, 1.05], skin=0.39 * dx)
    nl = search.build(x)
    per_particle = nl.nbytes() / x.shape[0]
    assert nl.n_pairs / x.shape[0] < 30
    assert per_particle < 600, per_particle


def test_open_top_keeps_pairs_exact():
    """Particles above an open upper face are clamped into the top cell layer: same pairs."""
    from torchsph.neighbours import NeighbourSearch, brute_force_pairs

    g = torch.Generator().manual_seed(3)
    x = torch.rand(400, 2, generator=g, dtype=torch.float64) * torch.tensor([1.0, 3.0])
    search = NeighbourSearch(support=0.1, lo=[0.0, 0.0], hi=[1.0, 1.0], open_hi=[False, True])
    nl = search.build(x, sort=False)
    got = set(zip(nl.i.tolist(), nl.j.tolist()))
    assert got == brute_force_pairs(x, search.cutoff)
    assert not bool(search.overflow(x).any())
    closed = NeighbourSearch(support=0.1, lo=[0.0, 0.0], hi=[1.0, 1.0])
    assert bool(closed.overflow(x).any())


@pytest.mark.parametrize("dx", [0.04, 0.035])
def test_scene_lengths_snap_to_the_lattice(dx):
    """A tank width that is not a multiple of dx is snapped (with a warning), so the walls
    still enclose the fluid inside the grid."""
    from torchsph.cli import compose
    from torchsph.simulation import Simulation

    with pytest.warns(UserWarning, match="snapped"):
        sim = Simulation.from_config(compose(["scene=hydrostatic", f"scene.dx={dx}"]))
    s = sim.initial_state()
    assert not bool(sim.neighbours.search.overflow(s.x).any())
    W = sim.scene.info["snapped"]["W"][1]
    fluid = s.x[s.kind == 0]
    assert abs(float(fluid[:, 0].max()) - (W - dx / 2)) < 1e-12
