"""Behaviour laws: pick the next cell among the 3x3 neighbourhood ``C_D`` (eq. 21-22, 34-35).

A law is a kernel ``choose(p_local, p_global, u) -> k``: ``p_local`` is ``P_local`` of
eq. 36 flattened row-major to 9 values, ``p_global`` the 9 values of ``P_global``
(Algorithm 3; ignored by laws that do not need it), ``u`` one uniform variate in [0, 1) for
the random choice, passed in so the law stays pure. ``k`` indexes the chosen cell, offset
``(k // 3 - 1, k % 3 - 1)``; 4 is the centre.

A new law is one kernel plus a line in :func:`choose` and an entry in :data:`LAWS`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pheromone._jit import kernel
from pheromone.fenwick import Fenwick2D, fen_band, fen_prefix
from pheromone.grid import CENTRE


@kernel
def pick_uniform(candidates, u):
    """The index of a True entry of ``candidates`` (9 bools) chosen uniformly by ``u``;
    the centre if there is none."""
    count = 0
    for k in range(9):
        if candidates[k]:
            count += 1
    if count == 0:
        return CENTRE
    kth = min(int(u * count), count - 1)
    for k in range(9):
        if candidates[k]:
            if kth == 0:
                return k
            kth -= 1
    return CENTRE


@kernel
def f_local(p_local, p_global, u):
    """Eq. 23-24: the neighbour (centre included) with the least pheromone; ties at random."""
    least = p_local.min()
    return pick_uniform(p_local == least, u)


@kernel
def f_global(p_local, p_global, u):
    """Algorithm 4: a random neighbour with no pheromone if there is one (steps 4-10), else a
    random direction of least mean pheromone in ``P_global`` (steps 12-18)."""
    zero = p_local == 0.0
    if zero.any():
        return pick_uniform(zero, u)
    least = p_global.min()
    return pick_uniform((p_global == least) & np.isfinite(p_global), u)


@kernel
def f_random(p_local, p_global, u):
    """The random baseline: uniform among the finite neighbours, never staying put."""
    free = np.isfinite(p_local)
    free[CENTRE] = False
    return pick_uniform(free, u)


LOCAL, GLOBAL, RANDOM = 0, 1, 2


@kernel
def choose(law, p_local, p_global, u):
    """Dispatch on the law's code (compiled kernels cannot take a function table)."""
    if law == LOCAL:
        return f_local(p_local, p_global, u)
    if law == GLOBAL:
        return f_global(p_local, p_global, u)
    return f_random(p_local, p_global, u)


@dataclass(frozen=True)
class Law:
    """A behaviour law and what it needs: ``P_global`` or not, node visits or not."""

    name: str
    code: int
    needs_global: bool
    visits_nodes: bool

    def choose(self, p_local: np.ndarray, p_global: np.ndarray | None, u):
        """Decisions from ``P_local`` / ``P_global`` and uniforms ``u``: one robot (3x3 or 9
        values and a float, returns an int) or a batch (``(B, 3, 3)`` and ``(B,)``, returns
        ``(B,)`` indices)."""
        loc = np.asarray(p_local, dtype=np.float64).reshape(-1, 9)
        glob = (np.full_like(loc, np.inf) if p_global is None
                else np.asarray(p_global, dtype=np.float64).reshape(-1, 9))
        uu = np.atleast_1d(np.asarray(u, dtype=np.float64))
        out = np.array([choose(self.code, loc[r].copy(), glob[r].copy(), float(uu[r]))
                        for r in range(loc.shape[0])], dtype=np.int64)
        return int(out[0]) if np.ndim(u) == 0 else out


LAWS: dict[str, Law] = {
    "local": Law("local", LOCAL, needs_global=False, visits_nodes=True),
    "global": Law("global", GLOBAL, needs_global=True, visits_nodes=True),
    "random": Law("random", RANDOM, needs_global=False, visits_nodes=False),
}


@kernel
def global_means(tree, rows, cols, total, i, j, p_local, out):
    """Algorithm 3 into ``out`` (9 values) from one map's Fenwick trees, robot at (i, j).

    Step 1 (+inf as 0) is how the trees are kept; step 2 averages the eight overlapping
    regions that include row i / column j, dividing by the region's number of cells with
    +inf cells counted as zeros, exactly as printed (1-based ``i x j`` etc.); the centre is
    +inf; steps 3-4 add +inf where ``P_local`` is +inf.
    """
    m = tree.shape[0] - 1
    n = tree.shape[1] - 1
    q_ij = fen_prefix(tree, i, j)
    q_ijm = fen_prefix(tree, i, j - 1)
    q_imj = fen_prefix(tree, i - 1, j)
    q_imjm = fen_prefix(tree, i - 1, j - 1)
    r_i = fen_band(rows, i)
    r_im = fen_band(rows, i - 1)
    c_j = fen_band(cols, j)
    c_jm = fen_band(cols, j - 1)
    a = i + 1  # the paper's 1-based indices
    b = j + 1
    up, down, west, east = a, m - a + 1, b, n - b + 1
    out[0] = q_ij / (up * west)
    out[1] = r_i / (up * n)
    out[2] = (r_i - q_ijm) / (up * east)
    out[3] = c_j / (m * west)
    out[4] = np.inf
    out[5] = (total - c_jm) / (m * east)
    out[6] = (c_j - q_imj) / (down * west)
    out[7] = (total - r_im) / (down * n)
    out[8] = (total - r_im - c_jm + q_imjm) / (down * east)
    for k in range(9):
        if np.isinf(p_local[k]):
            out[k] = np.inf


def global_from_fenwick(fen: Fenwick2D, b, i, j, p_local: np.ndarray) -> np.ndarray:
    """Algorithm 3 for map ``b`` of ``fen`` with the robot at (i, j), in O(log m log n):
    ``P_global`` as 3x3, or ``(B, 3, 3)`` when ``b``, ``i``, ``j`` are arrays of length B."""
    bb, ii, jj = np.atleast_1d(b), np.atleast_1d(i), np.atleast_1d(j)
    loc = np.asarray(p_local, dtype=np.float64).reshape(-1, 9)
    out = np.empty((bb.size, 9))
    for r in range(bb.size):
        x = int(bb[r])
        global_means(fen.tree[x], fen.rows[x], fen.cols[x], fen.total[x], int(ii[r]), int(jj[r]),
                     loc[r].copy(), out[r])
    return out.reshape(3, 3) if np.ndim(b) == 0 else out.reshape(-1, 3, 3)


def global_bruteforce(p: np.ndarray, i: int, j: int) -> np.ndarray:
    """Algorithm 3 by direct summation over the map: the reference for tests, O(m n)."""
    m, n = p.shape
    pp = np.where(np.isinf(p), 0.0, p)
    bands_i = {-1: slice(0, i + 1), 0: slice(0, m), 1: slice(i, m)}
    bands_j = {-1: slice(0, j + 1), 0: slice(0, n), 1: slice(j, n)}
    out = np.empty((3, 3))
    for da in (-1, 0, 1):
        for db in (-1, 0, 1):
            block = pp[bands_i[da], bands_j[db]]
            out[da + 1, db + 1] = np.inf if da == db == 0 else block.sum() / block.size
    return out + np.where(np.isinf(neighbourhood(p, i, j)), np.inf, 0.0)


def neighbourhood(p: np.ndarray, i: int, j: int) -> np.ndarray:
    """``P_local`` of eq. 36, the 3x3 block around (i, j); +inf beyond the map's edge."""
    m, n = p.shape
    out = np.full((3, 3), np.inf)
    for da in (-1, 0, 1):
        for db in (-1, 0, 1):
            a, b = i + da, j + db
            if 0 <= a < m and 0 <= b < n:
                out[da + 1, db + 1] = p[a, b]
    return out
