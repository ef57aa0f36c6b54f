"""Paths by water (pheromone.waterpaths) against the rule written out plainly: one Dijkstra per
node with heapq, the water distance of each node, the descent of each node's own field."""

from __future__ import annotations

import numpy as np
import pytest
from helpers_water import node_fields, reference_nearest, reference_step, reference_way

from pheromone.errors import InvalidGrid
from pheromone.grid import rectangle_grid
from pheromone.waterpaths import (
    UNREACHABLE,
    clear_way,
    nearest_by_water,
    on_course,
    visit_step,
    water_paths,
    way_steps,
)


def water_world(seed: int, m: int = 24, n: int = 20, count: int = 3):
    """A grid with random islands (and a bay cut into its edge) and random nodes on water."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((m, n), dtype=bool)
    acc[1:-1, 1:-1] = True
    for _ in range(5):
        a, b = rng.integers(2, m - 4), rng.integers(2, n - 4)
        acc[a:a + rng.integers(1, 6), b:b + rng.integers(1, 6)] = False
    acc[m // 2:, 1:n // 3] = False  # a headland
    cells = np.argwhere(acc)
    nodes = cells[rng.choice(len(cells), size=count, replace=False)]
    return acc, nodes


@pytest.mark.parametrize("seed", range(6))
def test_one_field_and_its_labels_give_every_nodes_nearest_and_step(seed):
    acc, nodes = water_world(seed)
    water = water_paths(acc, nodes)
    assert not water.open_water
    fields = node_fields(acc, nodes)
    stack = np.stack(fields)
    least = stack.min(axis=0)
    np.testing.assert_array_equal(water.dist.reshape(acc.shape), np.minimum(least, UNREACHABLE))
    label = np.where(least < UNREACHABLE, stack.argmin(axis=0), -1)
    np.testing.assert_array_equal(water.label.reshape(acc.shape), label)
    args = water.kernel_args()
    for i, j in np.argwhere(acc):
        near = nearest_by_water(i, j, nodes, acc, *args)
        assert near == reference_nearest(acc, nodes, fields, i, j)
        if near < 0:
            continue
        # from anywhere, the robot reaches its nearest node by the rule's steps
        a, b, steps = i, j, 0
        while (a, b) != tuple(nodes[near]):
            assert on_course(a, b, near, nodes, acc, *args)
            nxt = visit_step(a, b, near, nodes, acc, *args)
            assert nxt == reference_step(acc, nodes, fields, a, b, near)
            assert acc[nxt] and max(abs(nxt[0] - a), abs(nxt[1] - b)) == 1
            a, b = nxt
            steps += 1
        assert way_steps(i, j, near, nodes, acc, *args) == steps == reference_way(
            acc, nodes, fields, i, j, near)


def test_open_water_is_the_normative_rule():
    grid = rectangle_grid(12, 10)
    nodes = np.array([[3, 3], [9, 3], [3, 8], [9, 8]])
    water = water_paths(grid.accessible, nodes)
    assert water.open_water and water.dist.size == 1
    for i, j in np.argwhere(grid.accessible):
        d2 = ((nodes - [i, j]) ** 2).sum(axis=1)
        near = nearest_by_water(i, j, nodes, grid.accessible, *water.kernel_args())
        assert near == int(np.argmin(d2))  # the first of equals
        ti, tj = nodes[near]
        assert visit_step(i, j, near, nodes, grid.accessible, *water.kernel_args()) == (
            i + np.sign(ti - i), j + np.sign(tj - j))
        assert way_steps(i, j, near, nodes, grid.accessible, *water.kernel_args()) == max(
            abs(ti - i), abs(tj - j))


def test_the_way_is_clear_only_where_every_cell_of_the_normative_way_is_water():
    acc = np.zeros((9, 9), dtype=bool)
    acc[1:-1, 1:-1] = True
    acc[3, 3] = False  # on the diagonal from (1, 1) to (6, 4), not on the segment between centres
    assert not clear_way(1, 1, 6, 4, acc)
    assert clear_way(1, 1, 6, 2, acc) and clear_way(6, 4, 4, 4, acc)
    nodes = np.array([[6, 4]])
    water = water_paths(acc, nodes)
    assert visit_step(1, 1, 0, nodes, acc, *water.kernel_args()) == (2, 1)  # around (3, 3)


def test_a_cell_cut_off_from_every_node_has_no_nearest_node():
    acc = np.zeros((10, 8), dtype=bool)
    acc[1:-1, 1:-1] = True
    acc[5, :] = False  # a causeway: two bodies of water
    nodes = np.array([[2, 2], [7, 6]])
    water = water_paths(acc, nodes)
    assert list(water.node_bodies(nodes)) == [0, 1]
    one = water_paths(acc, nodes[:1])
    assert not one.reachable(7, 3, acc) and one.reachable(2, 6, acc)
    assert nearest_by_water(7, 3, nodes[:1], acc, *one.kernel_args()) == -1
    joined = acc.copy()
    joined[5, 3] = True
    assert list(water_paths(joined, nodes).node_bodies(nodes)) == [0, 0]


def test_a_field_refuses_nodes_on_land_and_grids_without_a_border():
    acc = np.zeros((6, 6), dtype=bool)
    acc[1:-1, 1:-1] = True
    acc[2, 2] = False
    with pytest.raises(InvalidGrid, match="outside the area of interest"):
        water_paths(acc, np.array([[2, 2]]))
    edge = acc.copy()
    edge[0, 3] = True
    with pytest.raises(InvalidGrid, match="edge cells"):
        water_paths(edge, np.array([[1, 1]]))
