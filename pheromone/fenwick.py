"""Prefix sums of a pheromone map under point deposits, for Algorithm 3.

Algorithm 3 averages P' over eight half-planes and quadrants anchored at the robot's cell.
A 2-D Fenwick (binary indexed) tree answers a quadrant sum in O(log m * log n) and takes a
deposit in the same time, so a decision never scans the map; row and column band sums come
from two 1-D Fenwick trees in O(log m) and O(log n).

The trees hold the finite part of the map (P' of Algorithm 3, step 1): deposits are never
made on +inf cells, so the trees start at zero. A tree is a ``(m + 1, n + 1)`` array with
row and column 0 unused (1-based Fenwick indexing).
"""

from __future__ import annotations

import numpy as np

from pheromone._jit import kernel, kernel_no_alloc


@kernel_no_alloc
def fen_add(tree, rows, cols, i, j, v):
    """Add ``v`` at 0-based cell (i, j) of one map's trees."""
    a = i + 1
    while a < tree.shape[0]:
        b = j + 1
        while b < tree.shape[1]:
            tree[a, b] += v
            b += b & -b
        rows[a] += v
        a += a & -a
    b = j + 1
    while b < cols.shape[0]:
        cols[b] += v
        b += b & -b


@kernel_no_alloc
def fen_prefix(tree, i, j):
    """Sum over rows 0..i and columns 0..j (0 where i or j is -1)."""
    s = 0
    a = i + 1
    while a > 0:
        b = j + 1
        while b > 0:
            s += tree[a, b]
            b -= b & -b
        a -= a & -a
    return s


@kernel_no_alloc
def fen_quad(tree, i, j):
    """The four prefix sums ``(q(i, j), q(i, j-1), q(i-1, j), q(i-1, j-1))`` (0-based, as
    :func:`fen_prefix`) in one walk: the index chains from i+1 and i (and from j+1 and j)
    meet, and from there on each node counts for both, so every node is read once."""
    s11 = s10 = s01 = s00 = tree[0, 0] * 0
    a1, a0 = i + 1, i
    while a1 > 0:
        if a1 == a0:
            c1, c0 = _row_pair(tree, a1, j)
            s11 += c1
            s10 += c0
            s01 += c1
            s00 += c0
            a1 -= a1 & -a1
            a0 = a1
        elif a1 > a0:
            c1, c0 = _row_pair(tree, a1, j)
            s11 += c1
            s10 += c0
            a1 -= a1 & -a1
        else:
            c1, c0 = _row_pair(tree, a0, j)
            s01 += c1
            s00 += c0
            a0 -= a0 & -a0
    while a0 > 0:  # i's chain outlived i+1's (i + 1 a power of two)
        c1, c0 = _row_pair(tree, a0, j)
        s01 += c1
        s00 += c0
        a0 -= a0 & -a0
    return s11, s10, s01, s00


@kernel_no_alloc
def _row_pair(tree, a, j):
    """Row ``a`` of the tree summed over the column chains of j+1 and of j, each node once."""
    b1, b0 = j + 1, j
    c1 = c0 = tree[a, 0] * 0
    while b1 > 0:
        if b1 == b0:
            v = tree[a, b1]
            c1 += v
            c0 += v
            b1 -= b1 & -b1
            b0 = b1
        elif b1 > b0:
            c1 += tree[a, b1]
            b1 -= b1 & -b1
        else:
            c0 += tree[a, b0]
            b0 -= b0 & -b0
    while b0 > 0:
        c0 += tree[a, b0]
        b0 -= b0 & -b0
    return c1, c0


@kernel_no_alloc
def fen_band_pair(band, i):
    """``(fen_band(band, i), fen_band(band, i - 1))`` in one walk, each node read once."""
    a1, a0 = i + 1, i
    s1 = s0 = band[0] * 0
    while a1 > 0:
        if a1 == a0:
            v = band[a1]
            s1 += v
            s0 += v
            a1 -= a1 & -a1
            a0 = a1
        elif a1 > a0:
            s1 += band[a1]
            a1 -= a1 & -a1
        else:
            s0 += band[a0]
            a0 -= a0 & -a0
    while a0 > 0:
        s0 += band[a0]
        a0 -= a0 & -a0
    return s1, s0


@kernel_no_alloc
def fen_band(band, i):
    """Sum of a 1-D tree over positions 0..i: whole rows (``rows``) or columns (``cols``)."""
    s = 0
    a = i + 1
    while a > 0:
        s += band[a]
        a -= a & -a
    return s


@kernel
def fen_build(tree, rows, cols, finite_map):
    """Rebuild one map's trees from a dense ``(m, n)`` map in O(m n)."""
    m, n = finite_map.shape
    tree[:, :] = 0
    rows[:] = 0
    cols[:] = 0
    for a in range(m):
        for b in range(n):
            v = finite_map[a, b]
            tree[a + 1, b + 1] += v
            rows[a + 1] += v
            cols[b + 1] += v
    # Push each node's partial sum to its Fenwick parent: along rows, then along columns
    # (row by row, so that memory is walked in order).
    for a in range(1, m + 1):
        p = a + (a & -a)
        if p <= m:
            rows[p] += rows[a]
            for b in range(1, n + 1):
                tree[p, b] += tree[a, b]
    for b in range(1, n + 1):
        p = b + (b & -b)
        if p <= n:
            cols[p] += cols[b]
    for a in range(1, m + 1):
        for b in range(1, n + 1):
            p = b + (b & -b)
            if p <= n:
                tree[a, p] += tree[a, b]


_INT = (int, np.integer)


class Fenwick2D:
    """``batch`` independent maps' trees, for callers outside a compiled kernel (the agent).

    :param dtype: value type; the simulator counts deposits in int32, the agent sums k's in
        float64.
    """

    def __init__(self, batch: int, m: int, n: int, dtype: np.typing.DTypeLike = np.float64) -> None:
        self.batch, self.m, self.n = batch, m, n
        self.tree = np.zeros((batch, m + 1, n + 1), dtype=dtype)
        self.rows = np.zeros((batch, m + 1), dtype=dtype)
        self.cols = np.zeros((batch, n + 1), dtype=dtype)
        self.total = np.zeros(batch, dtype=dtype)

    def add(self, b, i, j, v=1) -> None:
        """Add ``v`` at cells ``(i, j)`` of maps ``b`` (arrays of one length; repeats add up)."""
        if isinstance(b, _INT) and isinstance(i, _INT) and isinstance(j, _INT):
            # one cell (the agent's deposit, a step's): the arrays' wrapping costs more than it
            vv = self.tree.dtype.type(v).item()
            fen_add(self.tree[b], self.rows[b], self.cols[b], int(i), int(j), vv)
            self.total[b] += vv
            return
        b, i, j = np.atleast_1d(b), np.atleast_1d(i), np.atleast_1d(j)
        v = np.broadcast_to(np.asarray(v, dtype=self.tree.dtype), b.shape)
        for bb, ii, jj, vv in zip(b.tolist(), i.tolist(), j.tolist(), v.tolist(), strict=True):
            fen_add(self.tree[bb], self.rows[bb], self.cols[bb], ii, jj, vv)
            self.total[bb] += vv

    def prefix(self, b: int, i: int, j: int):
        return fen_prefix(self.tree[b], i, j)

    def row_prefix(self, b: int, i: int):
        return fen_band(self.rows[b], i)

    def col_prefix(self, b: int, j: int):
        return fen_band(self.cols[b], j)

    def reset(self, b: int, finite_map: np.ndarray) -> None:
        """Rebuild map ``b``'s trees from a dense ``(m, n)`` map with +inf replaced by 0:
        :func:`fen_build`'s result, vectorised (node ``a`` of a Fenwick tree holds the sum over
        ``(a - lowbit(a), a]``, a difference of prefix sums), as the agent runs it uncompiled."""
        v = np.asarray(finite_map, dtype=self.tree.dtype)
        m, n = v.shape
        s = np.zeros((m + 1, n + 1), dtype=self.tree.dtype)
        np.cumsum(np.cumsum(v, axis=0), axis=1, out=s[1:, 1:])
        a = np.arange(1, m + 1)
        lo_a = (a - (a & -a))[:, None]
        c = np.arange(1, n + 1)
        lo_c = c - (c & -c)
        a = a[:, None]
        self.tree[b, 1:, 1:] = s[a, c] - s[lo_a, c] - s[a, lo_c] + s[lo_a, lo_c]
        self.tree[b, 0, :] = 0
        self.tree[b, :, 0] = 0
        self.rows[b, 1:] = s[a[:, 0], n] - s[lo_a[:, 0], n]
        self.cols[b, 1:] = s[m, c] - s[m, lo_c]
        self.rows[b, 0] = self.cols[b, 0] = 0
        self.total[b] = s[m, n]
