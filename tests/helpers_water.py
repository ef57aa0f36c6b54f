"""The paths-by-water rule (docs/SPEC.md "Simulation semantics" 9) written out plainly for
tests: one heapq Dijkstra per node, the water distance of every node by its definition, and
the descent of the target's own field; independent of pheromone.waterpaths' single field."""

from __future__ import annotations

import heapq

import numpy as np
from shapely.geometry import Polygon

from pheromone.grid import grid_from_polygon
from pheromone.waterpaths import DIAG, ORTH, UNREACHABLE
from sim.batch import World

NEIGHBOURS = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if a or b]


def node_field(accessible: np.ndarray, node: tuple[int, int]) -> np.ndarray:
    """One node's shortest 8-connected path lengths over water (ORTH / DIAG steps)."""
    dist = np.full(accessible.shape, UNREACHABLE, dtype=np.int64)
    dist[node] = 0
    heap = [(0, node)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for a, b in NEIGHBOURS:
            c = (i + a, j + b)
            nd = d + (DIAG if a and b else ORTH)
            if accessible[c] and nd < dist[c]:
                dist[c] = nd
                heapq.heappush(heap, (nd, c))
    return dist


def node_fields(accessible: np.ndarray, nodes) -> list[np.ndarray]:
    return [node_field(accessible, (int(c[0]), int(c[1]))) for c in nodes]


def normative_way(i, j, ti, tj):
    """The cells that (sign dx, sign dy) steps enter from (i, j) to (ti, tj)."""
    while (i, j) != (ti, tj):
        i, j = i + int(np.sign(ti - i)), j + int(np.sign(tj - j))
        yield i, j


def is_clear(accessible, i, j, ti, tj) -> bool:
    return all(accessible[c] for c in normative_way(i, j, ti, tj))


def reference_nearest(accessible, nodes, fields, i, j) -> int:
    """The least water distance (squared, in field units): Euclidean where the way is clear,
    the node's own shortest path elsewhere; the lower index among equals; -1 if none."""
    best = None
    for k, (ti, tj) in enumerate(nodes):
        if is_clear(accessible, i, j, ti, tj):
            sq = ((int(ti) - i) ** 2 + (int(tj) - j) ** 2) * ORTH * ORTH
        elif fields[k][i, j] < UNREACHABLE:
            sq = int(fields[k][i, j]) ** 2
        else:
            continue
        if best is None or sq < best[0]:
            best = (sq, k)
    return -1 if best is None else best[1]


def reference_step(accessible, nodes, fields, i, j, t) -> tuple[int, int]:
    """(sign dx, sign dy) where the way to node t is clear, else the first neighbour (row-major)
    on a shortest path of t's own field."""
    ti, tj = (int(v) for v in nodes[t])
    if is_clear(accessible, i, j, ti, tj):
        return i + int(np.sign(ti - i)), j + int(np.sign(tj - j))
    options = [(fields[t][i + a, j + b] + (DIAG if a and b else ORTH), (i + a, j + b))
               for a, b in NEIGHBOURS if accessible[i + a, j + b]]
    return min(options, key=lambda o: o[0])[1]


def reference_way(accessible, nodes, fields, i, j, t) -> int:
    """The steps of :func:`reference_step` from (i, j) to node t."""
    steps = 0
    while (i, j) != tuple(int(v) for v in nodes[t]):
        i, j = reference_step(accessible, nodes, fields, i, j, t)
        steps += 1
    return steps


def island_world() -> World:
    """16 x 12 cells, an island between the start (west) and both nodes (east, north-east):
    no node's normative way from the start is water."""
    aoi = Polygon([(0, 0), (16, 0), (16, 12), (0, 12)], [[(5, 2), (9, 2), (9, 10), (5, 10)]])
    return World(grid=grid_from_polygon(aoi, 1.0, margin_m=1.0),
                 node_cells=np.array([[13, 6], [11, 12]]), start=(2, 6))


ISLAND_BETWEEN = {
    "mission": "island-between", "cell_m": 10.0, "law": "global",
    "aoi": [[0, 0], [1000, 0], [1000, 1000], [0, 1000]],
    "aoi_holes": [[[350, 150], [650, 150], [650, 850], [350, 850]]],
    "nodes": [{"id": "n1", "x_m": 850.0, "y_m": 500.0}],
}
"""A 1 km square with an island between a start at (150, 500) m and the only node."""
