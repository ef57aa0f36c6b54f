"""Deposit (eq. 19-20), deltas and Algorithm 2 with delta semantics (pheromone.maps)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pheromone.errors import InvalidDelta
from pheromone.grid import rectangle_grid
from pheromone.maps import Delta, NetworkMap, delta_since_sync, deposit, merge

PROPERTY = settings(max_examples=100, deadline=None, derandomize=True)

GRID = rectangle_grid(6, 5)  # 8 x 7 with a +inf border
INTERIOR = np.flatnonzero(GRID.accessible.ravel())


def snapshot(net: NetworkMap) -> tuple[np.ndarray, int]:
    return net.pheromone.copy(), net.version


#: Deposit weights whose sums are exact in binary floating point, in any order.
DYADIC = st.sampled_from([1.0, 2.0, 0.5, 0.25, 3.0])


@st.composite
def delta_sets(draw, weights=DYADIC):
    """A list of valid deltas on GRID's interior, each with its identity."""
    count = draw(st.integers(0, 6))
    out = []
    for k in range(count):
        cells = draw(st.lists(st.sampled_from(list(INTERIOR)), max_size=12))
        out.append((f"r{k % 3}", k, Delta.from_cells(np.array(cells, np.int64), draw(weights))))
    return out


def apply_all(order, deltas) -> NetworkMap:
    net = NetworkMap(GRID.initial_map())
    for k in order:
        robot, seq, d = deltas[k]
        assert net.apply(robot, seq, d)
    return net


# --- deposit and the Delta type --------------------------------------------------------------


def test_deposit_adds_k_and_marks_the_trace():
    p = GRID.initial_map()
    trace = np.zeros(GRID.shape, dtype=bool)
    deposit(p, trace, (2, 3))
    deposit(p, trace, (2, 3), k=0.5)
    deposit(p, trace, (4, 1), k=2.0)
    assert p[2, 3] == 1.5 and p[4, 1] == 2.0
    assert np.count_nonzero(p[np.isfinite(p)]) == 2
    assert set(zip(*np.nonzero(trace), strict=True)) == {(2, 3), (4, 1)}


def test_delta_from_cells_adds_repeats_and_sorts():
    d = Delta.from_cells(np.array([17, 9, 17, 17, 10]), weight=0.5)
    np.testing.assert_array_equal(d.cells, [9, 10, 17])
    np.testing.assert_array_equal(d.values, [0.5, 0.5, 1.5])
    assert len(d) == 3 and d.total() == 2.5
    d.validate(GRID.size, GRID.accessible)
    empty = Delta.empty()
    assert len(empty) == 0 and empty.total() == 0.0
    empty.validate(GRID.size, GRID.accessible)
    assert len(Delta.from_cells(np.array([], dtype=np.int64))) == 0


def test_delta_add_to_is_in_place():
    p = GRID.initial_map()
    Delta(np.array([9, 10]), np.array([1.0, 2.5])).add_to(p)
    assert p.ravel()[9] == 1.0 and p.ravel()[10] == 2.5
    assert p.sum(where=np.isfinite(p)) == 3.5


@pytest.mark.parametrize(
    ("cells", "values", "reason"),
    [
        ([9, 10], [1.0, np.nan], "finite"),
        ([9, 10], [np.inf, 1.0], "finite"),
        ([9], [-np.inf], "finite"),
        ([9, 10], [1.0, -0.5], "negative"),
        ([9, 10], [1.0], "1-D"),
        ([[9, 10]], [[1.0, 1.0]], "1-D"),
        ([-1], [1.0], "out of range"),
        ([GRID.size], [1.0], "out of range"),
        ([10, 9], [1.0, 1.0], "sorted"),
        ([9, 9], [1.0, 1.0], "unique"),
        ([0], [1.0], "outside the area"),  # a border corner
        ([9, GRID.size - 1], [1.0, 1.0], "outside the area"),
    ],
)
def test_validate_rejects_and_a_rejected_delta_changes_nothing(cells, values, reason):
    d = Delta(np.array(cells, dtype=np.int64), np.array(values, dtype=np.float64))
    with pytest.raises(InvalidDelta) as err:
        d.validate(GRID.size, GRID.accessible)
    assert reason in err.value.reason
    net = NetworkMap(GRID.initial_map())
    assert net.apply("r0", 0, Delta.from_cells(np.array([9, 9, 11])))
    before, version = snapshot(net)
    with pytest.raises(InvalidDelta):
        net.apply("r1", 0, d)
    np.testing.assert_array_equal(net.pheromone, before)
    assert net.version == version
    assert not net.has("r1", 0)
    # The identity was not burnt: a good delta under it is still applied.
    assert net.apply("r1", 0, Delta.from_cells(np.array([12])))
    assert net.pheromone.ravel()[12] == 1.0


def test_validate_without_an_aoi_only_checks_the_range():
    Delta(np.array([0]), np.array([1.0])).validate(GRID.size)


def test_validate_rejects_non_integer_cells():
    d = Delta(np.array([9.5, 10.0]), np.array([1.0, 1.0]))
    with pytest.raises(InvalidDelta):
        d.validate(GRID.size, GRID.accessible)


# --- NetworkMap: exactly once, in any order --------------------------------------------------


def test_apply_is_idempotent_under_an_identity():
    net = NetworkMap(GRID.initial_map())
    d = Delta.from_cells(np.array([9, 10, 10]))
    assert net.apply("r0", 1, d)
    before, version = snapshot(net)
    assert not net.apply("r0", 1, d)
    assert not net.apply("r0", 1, Delta.from_cells(np.array([16])))  # same identity, other body
    np.testing.assert_array_equal(net.pheromone, before)
    assert net.version == version == 1
    assert net.has("r0", 1) and not net.has("r0", 2) and not net.has("r1", 1)
    # Another sequence number or robot is another delta.
    assert net.apply("r0", 2, d) and net.apply("r1", 1, d)
    assert net.version == 3
    assert net.pheromone.ravel()[10] == 6.0


def test_network_map_copies_its_initial_map():
    initial = GRID.initial_map()
    net = NetworkMap(initial)
    net.apply("r", 0, Delta.from_cells(np.array([9])))
    assert initial.ravel()[9] == 0.0


@PROPERTY
@given(delta_sets(), st.randoms(use_true_random=False))
def test_apply_is_commutative(deltas, rnd):
    order = list(range(len(deltas)))
    rnd.shuffle(order)
    forward = apply_all(range(len(deltas)), deltas)
    shuffled = apply_all(order, deltas)
    # Weights are dyadic and small, so float sums are exact in any order.
    np.testing.assert_array_equal(forward.pheromone, shuffled.pheromone)
    assert forward.version == shuffled.version == len(deltas)
    # Replaying everything (a resend storm) changes nothing.
    before = shuffled.pheromone.copy()
    for robot, seq, d in reversed(deltas):
        assert not shuffled.apply(robot, seq, d)
    np.testing.assert_array_equal(shuffled.pheromone, before)


@PROPERTY
@given(delta_sets(weights=st.floats(0.01, 100.0)), st.permutations(range(6)))
def test_apply_order_changes_only_rounding_for_any_weights(deltas, perm):
    order = [k for k in perm if k < len(deltas)]
    forward = apply_all(range(len(deltas)), deltas)
    shuffled = apply_all(order, deltas)
    np.testing.assert_allclose(forward.pheromone, shuffled.pheromone, rtol=1e-12)


@PROPERTY
@given(delta_sets())
def test_delta_sum_equals_sequential_application(deltas):
    bodies = [d for _, _, d in deltas]
    total = Delta.sum(bodies)
    total.validate(GRID.size, GRID.accessible)  # unique, sorted, finite, in the AOI
    one = GRID.initial_map()
    total.add_to(one)
    many = GRID.initial_map()
    for d in bodies:
        d.add_to(many)
    np.testing.assert_array_equal(one, many)
    assert total.total() == sum(d.total() for d in bodies)


def test_delta_sum_of_nothing_is_empty():
    assert len(Delta.sum([])) == 0


# --- Algorithm 2 with delta semantics --------------------------------------------------------


def test_delta_since_sync_is_what_the_robot_added():
    base = GRID.initial_map()
    base.ravel()[[9, 10]] = [3.0, 1.0]
    robot = base.copy()
    trace = np.zeros(GRID.shape, dtype=bool)
    for cell in [(1, 2), (1, 2), (3, 3)]:
        deposit(robot, trace, cell)
    d = delta_since_sync(robot, base)
    np.testing.assert_array_equal(d.cells, np.sort([GRID.flat(1, 2), GRID.flat(3, 3)]))
    np.testing.assert_array_equal(d.values, [2.0, 1.0])
    d.validate(GRID.size, GRID.accessible)
    assert len(delta_since_sync(base, base)) == 0


@PROPERTY
@given(
    seed=st.integers(0, 2**32 - 1),
    steps=st.integers(0, 80),
    others=st.integers(0, 80),
    k=st.sampled_from([1.0, 0.5, 2.0]),
)
def test_algorithm_2_with_deltas_does_not_double_count(seed, steps, others, k):
    """Download P_net, deposit, meanwhile others upload, merge: the network gains exactly the
    robot's deposits (the printed P_net + P_r .* M_trace would re-add what was downloaded)."""
    rng = np.random.default_rng(seed)
    net = NetworkMap(GRID.initial_map())
    net.apply("old", 0, Delta.from_cells(rng.choice(INTERIOR, 40)))  # history before the sync
    robot = net.pheromone.copy()
    base = robot.copy()
    trace = np.zeros(GRID.shape, dtype=bool)
    walked = rng.choice(INTERIOR, steps)
    for c in walked:
        deposit(robot, trace, tuple(int(v) for v in GRID.unflat(c)), k)
    net.apply("other", 0, Delta.from_cells(rng.choice(INTERIOR, others)))  # meanwhile
    before = net.pheromone.copy()

    merged, delta = merge(before, robot, base)
    expected = before.copy()
    np.add.at(expected.ravel(), walked, k)
    np.testing.assert_array_equal(merged, expected)
    assert delta.total() == pytest.approx(k * steps)
    np.testing.assert_array_equal(before, net.pheromone)  # merge does not write its input
    # The same through the node: apply the uploaded delta under the robot's identity.
    assert net.apply("robot", 1, delta)
    np.testing.assert_array_equal(net.pheromone, merged)
    finite = np.isfinite(before)
    assert net.pheromone[finite].sum() - before[finite].sum() == pytest.approx(k * steps)
    # Algorithm 2 as printed adds the robot's whole value, re-adding the downloaded base.
    printed = before + np.where(trace, robot, 0.0)
    assert np.array_equal(printed, merged) == (not np.any(base[trace] > 0))


def test_two_robots_sync_cycle_sums_every_deposit_once():
    net = NetworkMap(GRID.initial_map())
    robots = {name: net.pheromone.copy() for name in ("a", "b")}
    bases = {name: net.pheromone.copy() for name in ("a", "b")}
    paths = {"a": [(1, 1), (1, 2), (2, 2)], "b": [(2, 2), (3, 3)]}
    expected = GRID.initial_map()
    for rounds in range(3):
        for name, path in paths.items():
            trace = np.zeros(GRID.shape, dtype=bool)
            for cell in path:
                deposit(robots[name], trace, cell)
                expected[cell] += 1.0
            _, delta = merge(net.pheromone, robots[name], bases[name])
            assert net.apply(name, rounds, delta)
            assert not net.apply(name, rounds, delta)  # a resend
            robots[name] = net.pheromone.copy()
            bases[name] = net.pheromone.copy()
    np.testing.assert_array_equal(net.pheromone, expected)
    assert net.pheromone[2, 2] == 6.0
