"""Paths by water: the VISIT state's motion (Section 5.1, Table 1 (1)-(2)) over any AOI.

A robot heads for the communication node nearest by water and follows a shortest path there,
one 8-connected step at a time (docs/SPEC.md "Simulation semantics" 5 and 9). Shared by the
batch simulator's kernel and the robot agent's FSM through :mod:`pheromone.fsm`.

The rule, exactly:

- The *normative way* from cell c to cell t is the cells that repeated (sign dx, sign dy)
  steps enter from c to t: diagonal steps until one coordinate matches, then straight ones.
  The way is *clear* (:func:`clear_way`) when every one of those cells is accessible: this
  is what "the straight line to the node is water" means on the grid. A suffix of a clear way
  is clear, so a robot that takes the normative step along a clear way keeps a clear way.
- The *water field* of the nodes (:func:`water_paths`): ``dist[c]`` the length of the
  shortest 8-connected path over accessible cells from c to its nearest node, orthogonal
  steps :data:`ORTH`, diagonal steps :data:`DIAG` (integers whose ratio is within 4e-5 of
  sqrt 2, so sums are exact and ties are the same in every process), and ``label[c]`` that
  node, the lowest index among equals. Unreachable cells: :data:`UNREACHABLE` and -1.
- The *water distance* from c to node k: the Euclidean distance where the way to k is
  clear, else the length of the shortest path over water, ``D_k(c) / ORTH`` cells.
  :func:`nearest_by_water` returns the node of the least water distance, ties to the lower
  index. Only clear nodes and ``label[c]`` can be nearest (any other node k has
  ``D_k(c) >= dist[c]``), so one field serves every node.
- The step toward the target t (:func:`visit_step`): the normative step where the way to t
  is clear; else the neighbour on a shortest path to t: among the accessible neighbours
  labelled t, the least ``dist + step``, ties to the first in the row-major order of
  ``P_local`` (eq. 36). Along a shortest path to its label a cell keeps the label, so a robot
  whose target is its cell's label always finds one; a robot put anywhere else re-targets
  (:func:`on_course`, in :func:`pheromone.fsm.transition`).

On a grid whose AOI cells fill a rectangle (the paper's setting) every way is clear: the
water distance is the Euclidean one and every step is (sign dx, sign dy), the normative
semantics unchanged; :func:`water_paths` then builds no field (``open_water``).

Stable names: :data:`ORTH`, :data:`DIAG`, :data:`UNREACHABLE`, :class:`WaterPaths`,
:func:`water_paths`, :func:`clear_way`, :func:`nearest_by_water`, :func:`visit_step`,
:func:`on_course`, :func:`way_steps`. The kernels take the field as three arguments
``open_water, dist, label`` (:meth:`WaterPaths.kernel_args`): flat int32 and int16 arrays
over the grid's cells, ``a * n + b``; ``accessible`` is the grid's (its edge cells are never
accessible: Algorithm 1's border).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pheromone._jit import kernel_no_alloc
from pheromone.errors import InvalidGrid

ORTH = 70
"""Length of an orthogonal step in the water field's units (one cell)."""
DIAG = 99
"""Length of a diagonal step (99 / 70 = 1.414286, sqrt 2 = 1.414214)."""
UNREACHABLE = np.iinfo(np.int32).max
"""``dist`` of a cell from which no node is reachable by water."""

_NO_DIST = np.zeros(1, dtype=np.int32)
_NO_LABEL = np.full(1, -1, dtype=np.int16)
for _a in (_NO_DIST, _NO_LABEL):
    _a.setflags(write=False)


@dataclass(frozen=True, eq=False)
class WaterPaths:
    """The water field of a grid's nodes (module docstring): ``dist`` and ``label`` over the
    grid's flat cells, or none at all where ``open_water`` (every way is clear)."""

    shape: tuple[int, int]
    open_water: bool
    dist: np.ndarray
    label: np.ndarray

    def kernel_args(self) -> tuple[bool, np.ndarray, np.ndarray]:
        """``(open_water, dist, label)``, the kernels' arguments."""
        return self.open_water, self.dist, self.label

    def reachable(self, i: int, j: int, accessible: np.ndarray) -> bool:
        """True if some node is reachable by water from the accessible cell (i, j)."""
        if not accessible[i, j]:
            return False
        return self.open_water or bool(self.label[i * self.shape[1] + j] >= 0)

    def node_bodies(self, nodes: np.ndarray) -> np.ndarray:
        """For each node, the lowest index of a node joined to it by water (its body of
        water): two label regions that touch (8-connected) join their nodes, and every
        reachable cell lies in its label's region, connected to its node."""
        count = len(nodes)
        body = np.arange(count)
        if self.open_water:
            return np.zeros(count, dtype=np.int64)
        label = self.label.reshape(self.shape)
        m, n = self.shape
        pairs = []
        for a, b in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each neighbour pair once
            x = label[:m - a, max(0, -b):n - max(0, b)]
            y = label[a:, max(0, b):n - max(0, -b)]
            touch = (x >= 0) & (y >= 0) & (x != y)
            pairs.append(np.stack([x[touch], y[touch]], axis=1))
        edges = np.unique(np.concatenate(pairs).astype(np.int64), axis=0)

        def root(k: int) -> int:
            while body[k] != k:
                k = body[k]
            return k

        for u, v in edges:
            ru, rv = root(u), root(v)
            body[max(ru, rv)] = min(ru, rv)
        return np.array([root(k) for k in range(count)], dtype=np.int64)


def water_paths(accessible: np.ndarray, nodes: np.ndarray) -> WaterPaths:
    """The water field of ``nodes`` (``(K, 2)`` cells) over ``accessible`` (module
    docstring); none where the AOI's cells fill a rectangle.

    A multi-source Dijkstra in numpy, one band of distances at a time: every cell whose
    tentative distance lies within one orthogonal step of the least is final (a step adds at
    least :data:`ORTH`), so a band relaxes its cells' 8 neighbours at once, comparing
    ``(dist, label)`` in that order. Memory: the result's 6 bytes a cell (int32 and int16)
    and the wave front's; time about linear in the reachable cells."""
    accessible = np.asarray(accessible, dtype=np.bool_)
    nodes = np.asarray(nodes, dtype=np.int64).reshape(-1, 2)
    m, n = accessible.shape
    if nodes.shape[0] < 1 or nodes.shape[0] > np.iinfo(np.int16).max:
        raise InvalidGrid("nodes", nodes.shape[0], "a water field needs 1 to 32767 nodes")
    for i, j in nodes:
        if not (0 <= i < m and 0 <= j < n and accessible[i, j]):
            raise InvalidGrid("nodes", (int(i), int(j)), "outside the area of interest")
    if accessible[0].any() or accessible[-1].any() or accessible[:, 0].any() \
            or accessible[:, -1].any():
        raise InvalidGrid("accessible", accessible.shape, "the grid's edge cells must lie "
                          "outside the area of interest (Algorithm 1's border)")
    rows, cols = np.flatnonzero(accessible.any(axis=1)), np.flatnonzero(accessible.any(axis=0))
    if accessible[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].all():
        return WaterPaths((m, n), True, _NO_DIST, _NO_LABEL)
    free = accessible.ravel()
    dist = np.full(m * n, UNREACHABLE, dtype=np.int32)
    label = np.full(m * n, -1, dtype=np.int16)
    sources = nodes[:, 0] * n + nodes[:, 1]
    for k in range(nodes.shape[0] - 1, -1, -1):  # nodes sharing a cell: the lowest index
        dist[sources[k]], label[sources[k]] = 0, k
    steps = [(a * n + b, DIAG if a and b else ORTH) for a in (-1, 0, 1) for b in (-1, 0, 1)
             if a or b]
    pool = np.unique(sources)
    while pool.size:
        d = dist[pool]
        final = d < d.min() + ORTH
        band = np.unique(pool[final])
        reached = [pool[~final]]
        band_dist, band_label = dist[band], label[band]
        for offset, length in steps:
            nb = band + offset  # distinct within one offset: plain stores, no ufunc.at
            ok = free[nb]
            nb, cand, cand_label = nb[ok], band_dist[ok] + length, band_label[ok]
            old = dist[nb]
            better = (cand < old) | ((cand == old) & (cand_label < label[nb]))
            nb = nb[better]
            dist[nb], label[nb] = cand[better], cand_label[better]
            reached.append(nb)
        pool = np.concatenate(reached)
    for a in (dist, label):
        a.setflags(write=False)
    return WaterPaths((m, n), False, dist, label)


@kernel_no_alloc
def clear_way(i, j, ti, tj, accessible):
    """True if every cell of the normative way from (i, j) to (ti, tj) is accessible: the
    cells entered by (sign dx, sign dy) steps (module docstring)."""
    a, b = i, j
    while a != ti or b != tj:
        a += 1 if ti > a else (-1 if ti < a else 0)
        b += 1 if tj > b else (-1 if tj < b else 0)
        if not accessible[a, b]:
            return False
    return True


@kernel_no_alloc
def nearest_by_water(i, j, nodes, accessible, open_water, dist, label):
    """Index of the node (rows of ``nodes``, cells) nearest (i, j) by water, ties to the
    lower index; -1 if none is reachable. Where every way is clear, the node nearest in
    Euclidean distance (docs/SPEC.md "Simulation semantics" 5)."""
    best, best_sq = -1, 0  # squared water distance, in (field units)^2: exact integers
    for k in range(nodes.shape[0]):
        if open_water or clear_way(i, j, nodes[k, 0], nodes[k, 1], accessible):
            sq = ((nodes[k, 0] - i) ** 2 + (nodes[k, 1] - j) ** 2) * (ORTH * ORTH)
            if best < 0 or sq < best_sq:
                best, best_sq = k, sq
    if not open_water:
        c = i * accessible.shape[1] + j
        k = label[c]
        if k >= 0 and not clear_way(i, j, nodes[k, 0], nodes[k, 1], accessible):
            sq = np.int64(dist[c]) * np.int64(dist[c])
            if best < 0 or sq < best_sq or (sq == best_sq and k < best):
                best = k
    return best


@kernel_no_alloc
def on_course(i, j, t, nodes, accessible, open_water, dist, label):
    """True if :func:`visit_step` leads from (i, j) to node ``t``: its way is clear or it is
    the cell's label (a robot that took its target by :func:`nearest_by_water` and follows
    :func:`visit_step` always is)."""
    return (open_water or label[i * accessible.shape[1] + j] == t
            or clear_way(i, j, nodes[t, 0], nodes[t, 1], accessible))


@kernel_no_alloc
def visit_step(i, j, t, nodes, accessible, open_water, dist, label):
    """One 8-connected step from (i, j) toward node ``t``: (sign dx, sign dy) where its way
    is clear, else the next cell of a shortest path over water (module docstring); staying
    put only off course (:func:`on_course`)."""
    ti, tj = nodes[t, 0], nodes[t, 1]
    if open_water or clear_way(i, j, ti, tj, accessible):
        return (i + (1 if ti > i else (-1 if ti < i else 0)),
                j + (1 if tj > j else (-1 if tj < j else 0)))
    n = accessible.shape[1]
    best_i, best_j, best = i, j, -1
    for k in range(9):
        a, b = i + k // 3 - 1, j + k % 3 - 1
        c = a * n + b
        if k != 4 and accessible[a, b] and label[c] == t:
            length = np.int64(dist[c]) + (DIAG if a != i and b != j else ORTH)
            if best < 0 or length < best:
                best_i, best_j, best = a, b, length
    return best_i, best_j


@kernel_no_alloc
def way_steps(i, j, t, nodes, accessible, open_water, dist, label):
    """The number of :func:`visit_step` steps from (i, j) to node ``t`` (on course): the
    Chebyshev distance once the way is clear. -1 if they never reach it."""
    steps = 0
    a, b = i, j
    ti, tj = nodes[t, 0], nodes[t, 1]
    while not (open_water or clear_way(a, b, ti, tj, accessible)):
        na, nb = visit_step(a, b, t, nodes, accessible, open_water, dist, label)
        if na == a and nb == b:
            return -1
        a, b = na, nb
        steps += 1
    return steps + max(abs(ti - a), abs(tj - b))
