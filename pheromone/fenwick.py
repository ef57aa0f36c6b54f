"""Prefix sums of a batch of pheromone maps under point deposits, for Algorithm 3.

Algorithm 3 averages P' over eight half-planes and quadrants anchored at the robot's cell.
A 2-D Fenwick (binary indexed) tree answers each quadrant sum in O(log m * log n) and takes
a deposit in the same time, so a decision never scans the map. Row and column band sums
come from two 1-D Fenwick trees in O(log m) and O(log n).

The trees hold the finite part of the map only (P' of Algorithm 3, step 1): deposits are
never made on +inf cells, so the trees start at zero.
"""

from __future__ import annotations

import numpy as np


def _paths(size: int, pad: int, upward: bool) -> np.ndarray:
    """For each 0-based position, the 1-based tree indices a query (or update) visits, padded."""
    depth = max(1, int(size).bit_length())
    out = np.full((size + 1, depth), pad, dtype=np.int64)
    for p in range(size):
        idx, k = p + 1, 0
        while 0 < idx <= size:
            out[p, k] = idx
            k += 1
            idx = idx + (idx & -idx) if upward else idx - (idx & -idx)
    # Row ``size`` (position -1 by Python's negative indexing) visits nothing: prefix(-1) = 0.
    return out


class Fenwick2D:
    """``batch`` independent Fenwick trees over ``m x n`` maps, queried and updated in bulk.

    The storage is ``(batch, m + 2, n + 2)``: index 0 on either axis is the empty prefix and
    is never written; index ``m + 1`` / ``n + 1`` absorbs the padding of update paths.
    """

    def __init__(self, batch: int, m: int, n: int, dtype: np.typing.DTypeLike = np.float64) -> None:
        self.batch, self.m, self.n = batch, m, n
        self.dtype = np.dtype(dtype)
        self._w = n + 2
        self._stride = (m + 2) * (n + 2)
        self.tree = np.zeros(batch * self._stride, dtype=self.dtype)
        self.rows = np.zeros(batch * (m + 2), dtype=self.dtype)
        self.cols = np.zeros(batch * (n + 2), dtype=self.dtype)
        self.total = np.zeros(batch, dtype=self.dtype)
        self._up_i, self._up_j = _paths(m, m + 1, True), _paths(n, n + 1, True)
        self._dn_i, self._dn_j = _paths(m, 0, False), _paths(n, 0, False)

    def add(self, b: np.ndarray, i: np.ndarray, j: np.ndarray, v: np.ndarray | float = 1) -> None:
        """Add ``v`` at cell ``(i, j)`` of map ``b`` (arrays of one length; repeats add up)."""
        b, i, j = np.asarray(b), np.asarray(i), np.asarray(j)
        v = np.broadcast_to(np.asarray(v, dtype=self.dtype), b.shape)
        ui, uj = self._up_i[i], self._up_j[j]
        idx = (b * self._stride)[:, None, None] + ui[:, :, None] * self._w + uj[:, None, :]
        np.add.at(self.tree, idx, v[:, None, None])
        np.add.at(self.rows, (b * (self.m + 2))[:, None] + ui, v[:, None])
        np.add.at(self.cols, (b * (self.n + 2))[:, None] + uj, v[:, None])
        np.add.at(self.total, b, v)

    def prefix(self, b: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Sum of map ``b`` over rows ``0..i`` and columns ``0..j`` (0 where i or j is -1).

        ``b`` has shape ``(B,)``; ``i`` and ``j`` have shape ``(B,)`` or ``(B, q)``.
        """
        b = np.asarray(b)
        di, dj = self._dn_i[i], self._dn_j[j]
        base = (b * self._stride).reshape(b.shape + (1,) * (np.ndim(i) - 1))
        idx = base[..., None, None] + di[..., :, None] * self._w + dj[..., None, :]
        return self.tree[idx].sum(axis=(-2, -1))

    def row_prefix(self, b: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Sum of map ``b`` over rows ``0..i``, all columns."""
        b = np.asarray(b)
        base = (b * (self.m + 2)).reshape(b.shape + (1,) * (np.ndim(i) - 1))
        return self.rows[base[..., None] + self._dn_i[i]].sum(axis=-1)

    def col_prefix(self, b: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Sum of map ``b`` over columns ``0..j``, all rows."""
        b = np.asarray(b)
        base = (b * (self.n + 2)).reshape(b.shape + (1,) * (np.ndim(j) - 1))
        return self.cols[base[..., None] + self._dn_j[j]].sum(axis=-1)

    def reset(self, b: int, finite_map: np.ndarray) -> None:
        """Rebuild tree ``b`` from a dense ``(m, n)`` map in O(m n) (cheaper than many adds)."""
        m, n = self.m, self.n
        sat = np.zeros((m + 1, n + 1), dtype=self.dtype)
        sat[1:, 1:] = np.cumsum(np.cumsum(finite_map, axis=0), axis=1)
        ii = np.arange(1, m + 1)
        jj = np.arange(1, n + 1)
        lo_i = ii - (ii & -ii)
        lo_j = jj - (jj & -jj)
        node = (
            sat[ii][:, jj] - sat[lo_i][:, jj] - sat[ii][:, lo_j] + sat[lo_i][:, lo_j]
        )
        tree = self.tree[b * self._stride : (b + 1) * self._stride].reshape(m + 2, n + 2)
        tree[:] = 0
        tree[1 : m + 1, 1 : n + 1] = node
        rows = self.rows[b * (m + 2) : (b + 1) * (m + 2)]
        cols = self.cols[b * (n + 2) : (b + 1) * (n + 2)]
        rows[:] = 0
        cols[:] = 0
        row_cum, col_cum = sat[:, n], sat[m, :]  # prefix sums over whole rows / columns
        rows[1 : m + 1] = row_cum[ii] - row_cum[lo_i]
        cols[1 : n + 1] = col_cum[jj] - col_cum[lo_j]
        self.total[b] = sat[m, n]
