"""Algorithms 3 and 4 and the behaviour laws (pheromone.laws), and the Fenwick trees behind
Algorithm 3 (pheromone.fenwick)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers_laws import (
    frontier_bruteforce,
    global_bruteforce,
    global_from_fenwick,
    neighbourhood,
    sector_bruteforce,
    steer_bruteforce,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from pheromone.errors import InvalidGrid
from pheromone.fenwick import Fenwick2D
from pheromone.grid import CENTRE
from pheromone.laws import LAWS, f_global, f_local, f_local_matlab, f_random, f_steer, pick_uniform
from pheromone.readings import READINGS, Reading, reading
from pheromone.tback import evolve_swarm
from pheromone.views import (
    FRONTIER_RADIUS,
    STEER_LATE,
    accessible_prefix,
    frontier_view,
    global_means_finite,
    sector_table,
    sector_view,
    steer_view,
)

PROPERTY = settings(max_examples=80, deadline=None, derandomize=True)
#: For the laws' properties, each example of which makes 2520 decisions.
LAW_PROPERTY = settings(max_examples=50, deadline=None, derandomize=True)

#: A grid of uniforms that hits every k-th of c candidates exactly N / c times for c = 1..9.
N_UNIFORM = 2520
U_GRID = (np.arange(N_UNIFORM) + 0.5) / N_UNIFORM
INF = np.inf


def choose_many(law, p_local: np.ndarray, p_global: np.ndarray | None) -> np.ndarray:
    """How often the kernel ``law`` picks each of the 9 cells over the grid of uniforms."""
    loc = np.array(p_local, dtype=np.float64).ravel()
    glob = np.full(9, INF) if p_global is None else np.array(p_global, dtype=np.float64).ravel()
    picks = [law(loc, glob, float(u)) for u in U_GRID]
    np.testing.assert_array_equal(loc, np.ravel(p_local))  # inputs untouched
    return np.bincount(np.array(picks, dtype=np.int64), minlength=9)


def assert_uniform_over(counts: np.ndarray, cells: set[int]) -> None:
    assert set(np.flatnonzero(counts)) == cells
    assert all(counts[c] == N_UNIFORM // len(cells) for c in cells), counts


# --- Fenwick2D against numpy cumsum ----------------------------------------------------------


def prefix_reference(dense: np.ndarray) -> np.ndarray:
    """``(B, m + 1, n + 1)`` inclusive prefix sums with a leading zero row/column for index -1."""
    b, m, n = dense.shape
    out = np.zeros((b, m + 1, n + 1))
    out[:, 1:, 1:] = dense.cumsum(axis=1).cumsum(axis=2)
    return out


def assert_fenwick_matches(fen: Fenwick2D, dense: np.ndarray, exact: bool) -> None:
    """Every prefix, row band and column band of every map, including the empty ones (-1)."""
    batch, m, n = dense.shape
    ref = prefix_reference(dense)
    got = np.array([[[fen.prefix(b, i, j) for j in range(-1, n)] for i in range(-1, m)]
                    for b in range(batch)], dtype=np.float64)
    rows = np.array([[fen.row_prefix(b, i) for i in range(-1, m)] for b in range(batch)],
                    dtype=np.float64)
    cols = np.array([[fen.col_prefix(b, j) for j in range(-1, n)] for b in range(batch)],
                    dtype=np.float64)
    check = np.testing.assert_array_equal if exact else np.testing.assert_allclose
    check(got, ref)
    check(rows, ref[:, :, n])
    check(cols, ref[:, m, :])
    check(np.asarray(fen.total, dtype=np.float64), dense.sum(axis=(1, 2)))


@st.composite
def deposits(draw):
    batch = draw(st.integers(1, 4))
    m = draw(st.integers(1, 20))
    n = draw(st.integers(1, 20))
    count = draw(st.integers(0, 60))
    b = draw(st.lists(st.integers(0, batch - 1), min_size=count, max_size=count))
    i = draw(st.lists(st.integers(0, m - 1), min_size=count, max_size=count))
    j = draw(st.lists(st.integers(0, n - 1), min_size=count, max_size=count))
    v = draw(st.lists(st.integers(0, 9), min_size=count, max_size=count))
    return (batch, m, n, np.array(b, np.int64), np.array(i, np.int64), np.array(j, np.int64),
            np.array(v, np.float64))


@PROPERTY
@given(deposits(), st.booleans(), st.sampled_from([np.float64, np.int32]))
def test_fenwick_add_matches_cumsum(dep, one_by_one, dtype):
    batch, m, n, b, i, j, v = dep
    fen = Fenwick2D(batch, m, n, dtype=dtype)
    dense = np.zeros((batch, m, n))
    np.add.at(dense, (b, i, j), v)
    if one_by_one:
        for k in range(len(b)):
            fen.add(int(b[k]), int(i[k]), int(j[k]), float(v[k]))
    else:
        fen.add(b, i, j, v)  # one call, with repeated cells
    assert_fenwick_matches(fen, dense, exact=True)


def test_fenwick_repeated_adds_at_one_cell_add_up_and_maps_stay_independent():
    fen = Fenwick2D(3, 5, 4)
    fen.add(np.array([1, 1, 1, 1]), np.array([2, 2, 2, 2]), np.array([3, 3, 3, 3]))
    fen.add(np.array([2]), np.array([0]), np.array([0]), 2.5)
    dense = np.zeros((3, 5, 4))
    dense[1, 2, 3] = 4.0
    dense[2, 0, 0] = 2.5
    assert_fenwick_matches(fen, dense, exact=True)
    np.testing.assert_array_equal(fen.total, [0.0, 4.0, 2.5])


@PROPERTY
@given(
    batch=st.integers(1, 4),
    m=st.integers(1, 30),
    n=st.integers(1, 30),
    seed=st.integers(0, 2**32 - 1),
)
def test_fenwick_reset_matches_cumsum_and_touches_one_map(batch, m, n, seed):
    rng = np.random.default_rng(seed)
    dense = rng.exponential(size=(batch, m, n)) * (rng.random((batch, m, n)) < 0.6)
    fen = Fenwick2D(batch, m, n)
    # Stale deposits everywhere, then rebuild every map but the last from its dense copy.
    fen.add(np.arange(batch), np.zeros(batch, np.int64), np.zeros(batch, np.int64), 7.0)
    expected = dense.copy()
    expected[-1] = 0.0
    expected[-1, 0, 0] = 7.0
    for b in range(batch - 1):
        fen.reset(b, dense[b])
    assert_fenwick_matches(fen, expected, exact=False)
    # Reset then add is the same as adding onto the dense map.
    fen.reset(batch - 1, dense[batch - 1])
    fen.add(np.array([batch - 1]), np.array([m - 1]), np.array([n - 1]), 1.0)
    expected[-1] = dense[-1]
    expected[-1, m - 1, n - 1] += 1.0
    assert_fenwick_matches(fen, expected, exact=False)


@pytest.mark.parametrize("dtype", [np.float64, np.int32])
def test_fenwick_reset_with_integer_values_is_exact(dtype):
    dense = np.arange(6 * 7, dtype=np.float64).reshape(1, 6, 7)
    fen = Fenwick2D(1, 6, 7, dtype=dtype)
    fen.reset(0, dense[0])
    assert_fenwick_matches(fen, dense, exact=True)
    # The same trees as 42 deposits.
    other = Fenwick2D(1, 6, 7, dtype=dtype)
    ii, jj = np.nonzero(dense[0])
    other.add(np.zeros(ii.size, np.int64), ii, jj, dense[0, ii, jj])
    np.testing.assert_array_equal(other.tree, fen.tree)
    np.testing.assert_array_equal(other.rows, fen.rows)
    np.testing.assert_array_equal(other.cols, fen.cols)


# --- Algorithm 3: global_from_fenwick against the direct computation -------------------------


def test_global_bruteforce_hand_example_at_the_centre():
    """5 x 5 map, +inf border, interior 1..9 row-major; robot at grid cell (2, 2)."""
    p = np.full((5, 5), INF)
    p[1:4, 1:4] = np.arange(1, 10).reshape(3, 3)
    expected = np.array(
        [
            [12 / 9, 21 / 15, 16 / 9],
            [27 / 15, INF, 33 / 15],
            [24 / 9, 39 / 15, 28 / 9],
        ]
    )
    np.testing.assert_allclose(global_bruteforce(p, 2, 2), expected)
    assert_fenwick_agrees(p[None], np.array([2]), np.array([2]))


def test_global_bruteforce_hand_example_next_to_a_corner():
    """Same map, robot at (1, 1): the inaccessible neighbours are +inf, the rest averages over
    regions that include row 1 / column 1, inf cells counted as zeros (45 = 1 + ... + 9)."""
    p = np.full((5, 5), INF)
    p[1:4, 1:4] = np.arange(1, 10).reshape(3, 3)
    expected = np.array(
        [
            [INF, INF, INF],
            [INF, INF, 45 / 20],
            [INF, 45 / 20, 45 / 16],
        ]
    )
    np.testing.assert_allclose(global_bruteforce(p, 1, 1), expected)
    assert_fenwick_agrees(p[None], np.array([1]), np.array([1]))


def assert_fenwick_agrees(maps: np.ndarray, i: np.ndarray, j: np.ndarray,
                          b: np.ndarray | None = None, via_reset: bool = False) -> None:
    batch, m, n = maps.shape
    b = np.arange(len(i)) if b is None else b
    fen = Fenwick2D(batch, m, n)
    finite = np.where(np.isinf(maps), 0.0, maps)
    if via_reset:
        for k in range(batch):
            fen.reset(k, finite[k])
    else:
        bb, ii, jj = np.nonzero(finite)
        fen.add(bb, ii, jj, finite[bb, ii, jj])
    p_local = np.stack([neighbourhood(maps[b[k]], int(i[k]), int(j[k])) for k in range(len(i))])
    got = global_from_fenwick(fen, b, i, j, p_local)
    want = np.stack([global_bruteforce(maps[b[k]], int(i[k]), int(j[k])) for k in range(len(i))])
    assert got.shape == (len(i), 3, 3)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)],
                               rtol=1e-9, atol=1e-9)
    # One robot at a time (scalars in, 3x3 out) gives the same.
    for k in range(len(i)):
        one = global_from_fenwick(fen, int(b[k]), int(i[k]), int(j[k]), p_local[k])
        assert one.shape == (3, 3)
        np.testing.assert_array_equal(one, got[k])


def axis_position(size: int):
    """Any cell on one axis, with the border, the cells next to it and the corners favoured."""
    return st.one_of(st.sampled_from([0, 1, size - 2, size - 1]), st.integers(0, size - 1))


@st.composite
def maps_and_robots(draw):
    m = draw(st.integers(3, 30))
    n = draw(st.integers(3, 30))
    batch = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**32 - 1))
    inf_share = draw(st.sampled_from([0.0, 0.1, 0.4, 0.9]))
    integer = draw(st.booleans())
    rng = np.random.default_rng(seed)
    maps = rng.integers(0, 6, (batch, m, n)).astype(float) if integer \
        else rng.exponential(3.0, (batch, m, n))
    maps[rng.random((batch, m, n)) < inf_share] = INF
    maps[:, [0, -1], :] = INF
    maps[:, :, [0, -1]] = INF
    robots = draw(st.integers(1, 4))
    b = np.array(draw(st.lists(st.integers(0, batch - 1), min_size=robots, max_size=robots)))
    i = np.array([draw(axis_position(m)) for _ in range(robots)])
    j = np.array([draw(axis_position(n)) for _ in range(robots)])
    return maps, b, i, j


@PROPERTY
@given(maps_and_robots(), st.booleans())
def test_global_from_fenwick_matches_bruteforce(case, via_reset):
    maps, b, i, j = case
    assert_fenwick_agrees(maps, i, j, b=b, via_reset=via_reset)


@PROPERTY
@given(maps_and_robots())
def test_global_from_integer_fenwick_trees_matches_bruteforce(case):
    """The simulator keeps deposit counts in int32 trees; the means are the same."""
    maps, b, i, j = case
    counts = np.where(np.isinf(maps), INF, np.floor(np.where(np.isinf(maps), 0, maps)))
    batch, m, n = maps.shape
    fen = Fenwick2D(batch, m, n, dtype=np.int32)
    finite = np.where(np.isinf(counts), 0.0, counts)
    for k in range(batch):
        fen.reset(k, finite[k])
    p_local = np.stack([neighbourhood(counts[b[k]], int(i[k]), int(j[k])) for k in range(len(i))])
    got = global_from_fenwick(fen, b, i, j, p_local)
    want = np.stack([global_bruteforce(counts[b[k]], int(i[k]), int(j[k])) for k in range(len(i))])
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-12)


@PROPERTY
@given(maps_and_robots())
def test_global_bruteforce_shape_and_inf_pattern(case):
    maps, b, i, j = case
    for k in range(len(b)):
        p = maps[b[k]]
        g = global_bruteforce(p, int(i[k]), int(j[k]))
        local = neighbourhood(p, int(i[k]), int(j[k]))
        assert g.shape == (3, 3)
        assert np.isinf(g[1, 1])
        # Step 4: +inf exactly at the inaccessible neighbours (and the centre); every other
        # entry is a mean of non-negative finite values.
        expect_inf = np.isinf(local)
        expect_inf[1, 1] = True
        np.testing.assert_array_equal(np.isinf(g), expect_inf)
        assert np.all(g[~expect_inf] >= 0)


def test_neighbourhood_is_inf_beyond_the_edge():
    p = np.arange(12, dtype=float).reshape(3, 4)
    np.testing.assert_array_equal(
        neighbourhood(p, 0, 0), [[INF, INF, INF], [INF, 0, 1], [INF, 4, 5]]
    )
    np.testing.assert_array_equal(neighbourhood(p, 1, 2), p[0:3, 1:4])
    np.testing.assert_array_equal(
        neighbourhood(p, 2, 3), [[6, 7, INF], [10, 11, INF], [INF, INF, INF]]
    )


# --- Algorithm 4 and the other laws ----------------------------------------------------------


def test_f_global_chooses_only_zero_cells_uniformly_whatever_p_global_says():
    p_local = np.array([[0.0, 3.0, INF], [2.0, 1.0, 0.0], [0.0, INF, 5.0]])
    # P_global's least is elsewhere (index 1): Algorithm 4 must ignore it while zeros exist.
    p_global = np.array([[9.0, 0.1, INF], [9.0, INF, 9.0], [9.0, INF, 9.0]])
    counts = choose_many(f_global, p_local, p_global)
    assert_uniform_over(counts, {0, 5, 6})


def test_f_global_without_zeros_follows_the_least_mean_of_p_global():
    p_local = np.array([[4.0, 3.0, INF], [2.0, 1.0, 6.0], [1.0, INF, 5.0]])
    p_global = np.array([[0.7, 0.5, INF], [0.5, INF, 0.9], [0.6, INF, 0.5]])
    counts = choose_many(f_global, p_local, p_global)
    assert_uniform_over(counts, {1, 3, 8})


def test_f_global_with_a_single_least_direction_always_takes_it():
    p_local = np.full((3, 3), 2.0)
    p_global = np.array([[0.7, 0.6, 0.9], [0.8, INF, 0.9], [0.3, 0.4, 0.5]])
    assert_uniform_over(choose_many(f_global, p_local, p_global), {6})


def test_f_global_never_picks_an_inf_cell_and_stays_when_boxed_in():
    p_local = np.array([[INF, INF, INF], [INF, 3.0, INF], [INF, INF, INF]])
    p_global = np.full((3, 3), INF)
    assert_uniform_over(choose_many(f_global, p_local, p_global), {CENTRE})


def local_and_global(draw):
    values = st.sampled_from([0.0, 0.0, 1.0, 2.0, 2.0, 3.5, INF])
    local = np.array(draw(st.lists(values, min_size=9, max_size=9)))
    local[CENTRE] = draw(st.sampled_from([0.0, 1.0, 4.0]))  # the robot's own cell is accessible
    means = st.sampled_from([0.25, 0.5, 0.5, 1.0, 3.0])
    glob = np.array(draw(st.lists(means, min_size=9, max_size=9)))
    glob[np.isinf(local)] = INF  # step 4 of Algorithm 3
    glob[CENTRE] = INF
    return local.reshape(3, 3), glob.reshape(3, 3)


@LAW_PROPERTY
@given(st.data())
def test_f_global_candidate_sets(data):
    local, glob = local_and_global(data.draw)
    counts = choose_many(f_global, local, glob)
    flat_local, flat_glob = local.ravel(), glob.ravel()
    zeros = set(np.flatnonzero(flat_local == 0))
    if zeros:
        expected = zeros
    else:
        finite = np.isfinite(flat_glob)
        least = flat_glob[finite].min() if finite.any() else None
        expected = {CENTRE} if least is None else set(np.flatnonzero(flat_glob == least))
    assert_uniform_over(counts, expected)
    chosen = np.flatnonzero(counts)
    assert np.all(np.isfinite(flat_local[chosen]))


@LAW_PROPERTY
@given(st.data())
def test_f_local_chooses_the_argmin_including_the_centre_with_uniform_ties(data):
    local, _ = local_and_global(data.draw)
    counts = choose_many(f_local, local, None)
    flat = local.ravel()
    assert_uniform_over(counts, set(np.flatnonzero(flat == flat.min())))


def test_f_local_stays_when_the_centre_is_the_least():
    local = np.array([[5.0, 4.0, INF], [3.0, 1.0, 2.0], [INF, 7.0, 9.0]])
    assert_uniform_over(choose_many(f_local, local, None), {CENTRE})


@LAW_PROPERTY
@given(st.data())
def test_f_random_never_stays_and_never_picks_inf(data):
    local, _ = local_and_global(data.draw)
    counts = choose_many(f_random, local, None)
    flat = local.ravel()
    finite = set(np.flatnonzero(np.isfinite(flat))) - {CENTRE}
    assert_uniform_over(counts, finite or {CENTRE})


def random_batch(seed: int, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    local = rng.integers(0, 3, (size, 3, 3)).astype(float)
    local[rng.random((size, 3, 3)) < 0.2] = INF
    local[:, 1, 1] = 1.0
    glob = rng.integers(1, 4, (size, 3, 3)).astype(float)
    glob[np.isinf(local)] = INF
    glob[:, 1, 1] = INF
    return local, glob, rng.random(size)


@pytest.mark.parametrize(("name", "kernel"), [("local", f_local), ("global", f_global),
                                              ("random", f_random)])
def test_law_choose_runs_the_kernel_row_by_row_on_a_batch(name, kernel):
    local, glob, u = random_batch(7, 64)
    law = LAWS[name]
    batch = law.choose(local, glob, u)
    assert batch.shape == (64,)
    single = [kernel(local[k].ravel().copy(), glob[k].ravel().copy(), float(u[k]))
              for k in range(64)]
    np.testing.assert_array_equal(batch, single)
    # One robot: a 3x3 (or 9 values) and a float give an int.
    one = law.choose(local[3], glob[3], float(u[3]))
    assert isinstance(one, int) and one == single[3]
    assert law.choose(local[3].ravel(), glob[3].ravel(), float(u[3])) == single[3]


def test_law_choose_without_p_global():
    local, _, u = random_batch(3, 16)
    np.testing.assert_array_equal(
        LAWS["local"].choose(local, None, u),
        [f_local(local[k].ravel().copy(), np.full(9, INF), float(u[k])) for k in range(16)],
    )


@pytest.mark.parametrize("cells", [[4], [0, 8], [1, 2, 3], [0, 1, 2, 3, 5, 6, 7, 8],
                                   list(range(9))])
def test_pick_uniform_maps_u_onto_the_kth_candidate(cells):
    k = len(cells)
    row = np.zeros(9, dtype=bool)
    row[cells] = True
    mids = (np.arange(k) + 0.5) / k
    u = np.concatenate([[0.0], mids, [np.nextafter(1.0, 0.0)]])
    got = [pick_uniform(row, float(x)) for x in u]
    assert got == [cells[0], *cells, cells[-1]]
    # Monotone and onto over a fine grid of u, each candidate equally often.
    sweep = np.array([pick_uniform(row, float(x)) for x in U_GRID])
    assert np.all(np.diff(sweep) >= 0)
    assert_uniform_over(np.bincount(sweep, minlength=9), set(cells))


def test_pick_uniform_without_candidates_stays_in_the_centre():
    none = np.zeros(9, dtype=bool)
    assert [pick_uniform(none, u) for u in (0.0, 0.5, 0.99)] == [CENTRE] * 3


def test_law_registry():
    assert set(LAWS) == {"local", "global", "random", "global-finite", "frontier", "steer",
                         "sector"}
    assert LAWS["global"].needs_global
    assert not LAWS["local"].needs_global and not LAWS["random"].needs_global
    assert LAWS["local"].visits_nodes and LAWS["global"].visits_nodes
    assert not LAWS["random"].visits_nodes
    for name, law in LAWS.items():
        assert law.name == name
    assert len({law.code for law in LAWS.values()}) == len(LAWS)
    assert all(LAWS[x].needs_global for x in ("global-finite", "frontier", "steer", "sector"))


# --- Laws and views beyond the paper, and the matlab reading of f_local -----------------------


@LAW_PROPERTY
@given(st.data())
def test_f_local_matlab_takes_a_random_zero_else_the_first_least_in_column_major_order(data):
    loc = np.array(data.draw(st.lists(st.sampled_from([0.0, 1.0, 2.0, 3.0, INF]), min_size=9,
                                      max_size=9)))
    counts = choose_many(f_local_matlab, loc, None)
    if (loc == 0).any():
        assert_uniform_over(counts, set(np.flatnonzero(loc == 0)))
    else:
        column_major = loc.reshape(3, 3).T.ravel()  # Matlab's P_local(:)
        first = int(np.argmin(column_major))
        assert_uniform_over(counts, {(first % 3) * 3 + first // 3})


def test_f_local_matlab_breaks_ties_toward_the_west_column_first():
    loc = np.array([5.0, 2.0, 2.0, 2.0, 9.0, 5.0, 2.0, 5.0, 5.0])  # least at k = 1, 2, 3, 6
    assert set(np.flatnonzero(choose_many(f_local_matlab, loc, None))) == {3}  # (0, -1)


def accessible_maps(case):
    """The property maps with the robots moved onto accessible cells (where robots stand)."""
    maps, b, i, j = case
    keep = [k for k in range(len(b)) if np.isfinite(maps[b[k], i[k], j[k]])]
    return maps, b[keep], i[keep], j[keep]


@PROPERTY
@given(maps_and_robots())
def test_global_means_finite_matches_bruteforce_over_finite_cells(case):
    maps, b, i, j = accessible_maps(case)
    batch, m, n = maps.shape
    fen = Fenwick2D(batch, m, n)
    for k in range(batch):
        fen.reset(k, np.where(np.isinf(maps[k]), 0.0, maps[k]))
    for k in range(len(b)):
        x, a, c = int(b[k]), int(i[k]), int(j[k])
        loc = neighbourhood(maps[x], a, c).ravel()
        out = np.empty(9)
        global_means_finite(fen.tree[x], fen.rows[x], fen.cols[x], fen.total[x],
                            accessible_prefix(np.isfinite(maps[x])), a, c, loc, out)
        want = global_bruteforce(maps[x], a, c, finite_only=True).ravel()
        np.testing.assert_array_equal(np.isinf(out), np.isinf(want))
        np.testing.assert_allclose(out[np.isfinite(out)], want[np.isfinite(want)], rtol=1e-9)


def test_global_means_finite_leaves_the_border_out_of_the_corner_regions():
    """5 x 5, interior 1..9, robot at (1, 1): as printed the south-east quadrant averages 45
    over 16 cells (7 of them border); over the AOI's cells only, 45 over 9."""
    p = np.full((5, 5), INF)
    p[1:4, 1:4] = np.arange(1, 10).reshape(3, 3)
    np.testing.assert_allclose(global_bruteforce(p, 1, 1)[2, 2], 45 / 16)
    np.testing.assert_allclose(global_bruteforce(p, 1, 1, finite_only=True)[2, 2], 45 / 9)


def visited_maps(case, zero_share: float):
    """Each robot's map of a generated case, every AOI cell visited once more and a share
    ``zero_share`` of them never (pheromone 0), with the robot's cell: (map, i, j)."""
    maps, b, i, j = accessible_maps(case)
    rng = np.random.default_rng(int(maps.size))
    for k in range(len(b)):
        p = maps[b[k]].copy()
        p[np.isfinite(p)] += 1.0
        p[np.isfinite(p) & (rng.random(p.shape) < zero_share)] = 0.0
        yield p, int(i[k]), int(j[k])


@PROPERTY
@given(maps_and_robots(), st.sampled_from([0.0, 0.05, 0.5]))
def test_frontier_view_matches_a_direct_search(case, zero_share):
    for p, a, c in visited_maps(case, zero_share):
        m, n = p.shape
        loc = neighbourhood(p, a, c).ravel()
        out = np.full(9, -1.0)
        found = frontier_view(np.isfinite(p), np.arange(m * n, dtype=np.int32),
                              np.where(np.isfinite(p), p, 0.0).reshape(1, -1), 0, a, c, loc, out)
        want = frontier_bruteforce(p, a, c, FRONTIER_RADIUS)
        assert found == (want is not None)
        if found:
            np.testing.assert_array_equal(out, want)


def test_frontier_heads_for_the_nearest_unvisited_cell_one_ring_at_a_time():
    p = np.ones((12, 12))
    p[[0, -1], :] = INF
    p[:, [0, -1]] = INF
    p[9, 2] = 0.0  # four rings south-west of (5, 6)
    view = frontier_bruteforce(p, 5, 6, FRONTIER_RADIUS)
    assert view is not None
    counts = choose_many(f_global, neighbourhood(p, 5, 6).ravel(), view)
    assert set(np.flatnonzero(counts)) == {6}  # (+1, -1): the one neighbour three rings off
    assert frontier_bruteforce(np.where(p == 0, 1.0, p), 5, 6, FRONTIER_RADIUS) is None


OPEN_WATER = (True, np.zeros(1, dtype=np.int32), np.full(1, -1, dtype=np.int16))
"""Water paths on open water (``pheromone.waterpaths``): the ways of steer's plain reference."""


@PROPERTY
@given(maps_and_robots(), st.sampled_from([0.0, 0.05, 0.5]),
       st.sampled_from([INF, 0.0, 3.0, 30.0]))
def test_steer_view_matches_its_plain_reference(case, zero_share, left):
    for p, a, c in visited_maps(case, zero_share):
        m, n = p.shape
        nodes = np.argwhere(np.isfinite(p))[[0, -1]].astype(np.int64)
        loc = neighbourhood(p, a, c).ravel()
        out = np.full(9, -1.0)
        found = steer_view(np.isfinite(p), np.arange(m * n, dtype=np.int32),
                           np.where(np.isfinite(p), p, 0.0).reshape(1, -1), 0, a, c, left,
                           nodes, *OPEN_WATER, bool((loc == 0).any()), loc, out)
        want = steer_bruteforce(p, a, c, left, nodes, FRONTIER_RADIUS)
        assert found == (want is not None)
        if found:
            np.testing.assert_array_equal(out, want)
            assert np.isinf(out[CENTRE]) and np.all(np.isinf(out[np.isinf(loc)]))


@PROPERTY
@given(maps_and_robots(), st.sampled_from([0.0, 0.05, 0.5]), st.sampled_from([1, 3, 7]))
def test_sector_view_matches_its_plain_reference(case, zero_share, fleet):
    for p, a, c in visited_maps(case, zero_share):
        m, n = p.shape
        sectors = sector_table(np.isfinite(p), (a, c), fleet)
        loc = neighbourhood(p, a, c).ravel()
        for own in range(fleet):
            out = np.full(9, -1.0)
            found = sector_view(np.isfinite(p), np.arange(m * n, dtype=np.int32),
                                np.where(np.isfinite(p), p, 0.0).reshape(1, -1), 0, a, c,
                                sectors, own, bool((loc == 0).any()), loc, out)
            want = sector_bruteforce(p, a, c, sectors, own, FRONTIER_RADIUS)
            assert found == (want is not None)
            if found:
                np.testing.assert_array_equal(out, want)
                assert np.all(np.isinf(out[np.isinf(loc)]))
                assert np.isinf(out[CENTRE]) or loc[CENTRE] == 0  # stays only on a free cell


def test_sectors_split_any_aoi_into_equal_counts_by_bearing():
    accessible = np.ones((41, 31), dtype=bool)
    accessible[[0, -1], :] = accessible[:, [0, -1]] = False
    accessible[5:20, 3:12] = False  # an island, so the AOI is no rectangle
    cells = int(accessible.sum())
    for fleet in (1, 2, 7, 10):
        table = sector_table(accessible, (20, 15), fleet)
        assert np.all(table[~accessible] == -1)
        counts = np.bincount(table[accessible], minlength=fleet)
        assert counts.size == fleet and counts.max() - counts.min() <= 1
        assert counts.sum() == cells
        # each sector is one wedge: its bearings from the centre follow the previous one's
        a, b = np.nonzero(accessible)
        angle, own = np.arctan2(b - 15, a - 20), table[a, b]
        for k in range(1, fleet):
            assert angle[own == k - 1].max() <= angle[own == k].min()
    np.testing.assert_array_equal(sector_table(accessible, (20, 15), 7),
                                  sector_table(accessible.copy(), (20, 15), 7))
    with pytest.raises(ValueError, match="at least one robot"):
        sector_table(accessible, (20, 15), 0)


def test_sector_takes_its_own_free_cells_first_then_heads_for_its_sector_then_patrols():
    p = open_box(16)
    sectors = np.where(np.isfinite(p), 0, -1)
    sectors[:, 8:][np.isfinite(p[:, 8:])] = 1  # sector 1: the east half
    p[7, 6:9] = 1.0  # the robot at (7, 7); its east neighbours (k 2, 5, 8) in sector 1
    view = sector_bruteforce(p, 7, 7, sectors, 1, FRONTIER_RADIUS)
    assert view is not None
    assert_uniform_over(choose_many(f_steer, neighbourhood(p, 7, 7).ravel(), view), {2, 8})
    # Sector 1 visited near the robot: it heads east to the nearest own free cells, not
    # to the free cells of sector 0 beside it.
    p[:, 8:12][np.isfinite(p[:, 8:12])] = 1.0
    view = sector_bruteforce(p, 7, 7, sectors, 1, FRONTIER_RADIUS)
    assert view is not None
    assert set(np.flatnonzero(choose_many(f_steer, neighbourhood(p, 7, 7).ravel(), view))) <= {
        2, 5, 8}
    # Its whole sector visited: frontier, free cells of any sector.
    p[:, 8:][np.isfinite(p[:, 8:])] = 1.0
    view = sector_bruteforce(p, 7, 7, sectors, 1, FRONTIER_RADIUS)
    assert view is not None
    assert_uniform_over(choose_many(f_steer, neighbourhood(p, 7, 7).ravel(), view), {0, 1, 6, 7})
    # Every cell visited: a patrol, to the least visited neighbour (never staying put).
    p[np.isfinite(p)] = 3.0
    p[6, 8] = p[8, 6] = 2.0
    p[7, 7] = 1.0
    view = sector_bruteforce(p, 7, 7, sectors, 1, FRONTIER_RADIUS)
    assert view is not None
    assert_uniform_over(choose_many(f_steer, neighbourhood(p, 7, 7).ravel(), view), {2, 6})


def open_box(size: int) -> np.ndarray:
    p = np.zeros((size, size))
    p[[0, -1], :] = INF
    p[:, [0, -1]] = INF
    return p


def test_steer_takes_a_free_cell_and_ends_its_search_at_a_node():
    p = open_box(12)
    p[5, 2:6] = 1.0  # it came east along row 5 to (5, 5)
    node = np.array([[5, 8]])
    free = steer_bruteforce(p, 5, 5, INF, node, FRONTIER_RADIUS)
    assert free is not None
    assert set(np.flatnonzero(np.isfinite(free))) == {0, 1, 2, 5, 6, 7, 8}
    # Two steps left: only the free cells from which the node is at most two steps away.
    late = steer_bruteforce(p, 5, 5, 2.0, node, FRONTIER_RADIUS)
    assert late is not None
    assert set(np.flatnonzero(late < STEER_LATE)) == {2, 5, 8}
    assert late[0] == STEER_LATE + 4 and late[3] == INF  # (4, 4) four steps off; (5, 4) covered
    counts = choose_many(f_steer, neighbourhood(p, 5, 5).ravel(), late)
    assert_uniform_over(counts, {2, 5, 8})
    # No free cell in time: the free ones nearest the node, never a covered one.
    p[4:7, 6] = 1.0
    boxed = steer_bruteforce(p, 5, 5, 0.0, node, FRONTIER_RADIUS)
    assert boxed is not None
    assert_uniform_over(choose_many(f_steer, neighbourhood(p, 5, 5).ravel(), boxed), {1, 7})


def test_steer_without_free_neighbours_heads_for_the_nearest_free_cell():
    p = np.ones((12, 12))
    p[[0, -1], :] = INF
    p[:, [0, -1]] = INF
    p[9, 2:9] = 0.0  # a free row four rings south of (5, 5)
    nodes = np.array([[1, 1]])
    view = steer_bruteforce(p, 5, 5, INF, nodes, FRONTIER_RADIUS)
    assert view is not None
    # (+1, -1), (+1, 0), (+1, +1) are all three rings off, the rest farther.
    assert set(np.flatnonzero(choose_many(f_steer, neighbourhood(p, 5, 5).ravel(), view))) <= {
        6, 7, 8}
    assert steer_bruteforce(np.where(p == 0, 1.0, p), 5, 5, INF, nodes,
                            FRONTIER_RADIUS) is None


def test_swarm_t_back_starts_from_the_swarm_best_and_steps_by_delta_t():
    hist_t = np.array([100.0, 300.0, 200.0, 400.0])
    hist_g = np.array([0.9, 0.5, 0.8, 0.1])
    # The last 3 reports: the best gain 0.8 was at t_back 200; own gain rose, so k stays +1.
    assert evolve_swarm(hist_t, hist_g, 4, 3, 150.0, 1.0, 0.2, 0.3, 50.0) == (250.0, 1.0)
    # Own gain dropped: k flips; the floor is Delta_t.
    assert evolve_swarm(hist_t, hist_g, 4, 3, 150.0, 1.0, 0.3, 0.2, 50.0) == (150.0, -1.0)
    assert evolve_swarm(hist_t, hist_g, 1, 3, 50.0, -1.0, 0.0, 0.0, 50.0) == (50.0, -1.0)


def test_readings_compose_and_unknown_names_are_refused():
    rd = reading("matlab+t_back-cycle")
    assert rd.matlab_ties and rd.cycle and not rd.printed and not rd.deposit_left
    assert reading("normative") == Reading()
    assert all(isinstance(reading(name), Reading) for name in READINGS)
    for bad in ("", "matlab+", "Matlab", "matlab+nope"):
        with pytest.raises(InvalidGrid, match="reading="):
            reading(bad)
