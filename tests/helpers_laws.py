"""The far views of pheromone.views and Algorithm 3 written out on dense maps: the plain
references the tests compare the kernels with (O(cells) each, never run in a mission)."""

from __future__ import annotations

import numpy as np

from pheromone.fenwick import Fenwick2D
from pheromone.grid import CENTRE
from pheromone.views import STEER_LATE, global_means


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


def global_bruteforce(p: np.ndarray, i: int, j: int, finite_only: bool = False) -> np.ndarray:
    """Algorithm 3 by direct summation over the map: the reference for tests, O(m n).
    ``finite_only`` divides each region's sum by its finite cells (:func:`global_means_finite`)."""
    m, n = p.shape
    pp = np.where(np.isinf(p), 0.0, p)
    bands_i = {-1: slice(0, i + 1), 0: slice(0, m), 1: slice(i, m)}
    bands_j = {-1: slice(0, j + 1), 0: slice(0, n), 1: slice(j, n)}
    out = np.empty((3, 3))
    for da in (-1, 0, 1):
        for db in (-1, 0, 1):
            block = pp[bands_i[da], bands_j[db]]
            cells = np.isfinite(p[bands_i[da], bands_j[db]]).sum() if finite_only else block.size
            out[da + 1, db + 1] = np.inf if da == db == 0 else block.sum() / cells
    return out + np.where(np.isinf(neighbourhood(p, i, j)), np.inf, 0.0)


def frontier_bruteforce(p: np.ndarray, i: int, j: int, radius: int) -> np.ndarray | None:
    """:func:`frontier_view` by direct search (the reference for tests): None if no cell
    within ``radius`` rings is without pheromone."""
    loc = neighbourhood(p, i, j).ravel()
    m, n = p.shape
    aa, bb = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    ring = np.maximum(abs(aa - i), abs(bb - j))
    lower = (p == 0) & (ring >= 2) & (ring <= radius)
    if not lower.any():
        return None
    d = ring[lower].min()
    ta, tb = aa[lower & (ring == d)], bb[lower & (ring == d)]
    out = np.full(9, np.inf)
    for k in range(9):
        if k != CENTRE and np.isfinite(loc[k]):
            ci, cj = i + k // 3 - 1, j + k % 3 - 1
            out[k] = np.maximum(abs(ta - ci), abs(tb - cj)).min()
    return out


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


def steer_bruteforce(p: np.ndarray, i: int, j: int, left: float, nodes: np.ndarray,
                     radius: int) -> np.ndarray | None:
    """:func:`steer_view` written out on a dense map of open water (the reference for tests):
    None where it has no view."""
    loc = neighbourhood(p, i, j).ravel()
    if not (loc == 0).any():
        return frontier_bruteforce(p, i, j, radius)
    out = np.where(loc == 0, 0.0, np.inf)
    out[CENTRE] = np.inf
    for k in range(9):
        a, b = i + k // 3 - 1, j + k % 3 - 1
        if k != CENTRE and loc[k] == 0:
            d2 = ((nodes - [a, b]) ** 2).sum(axis=1)
            near = nodes[int(np.argmin(d2))]  # the first of equals, as nearest_by_water
            way = max(abs(int(near[0]) - a), abs(int(near[1]) - b))
            if way > left:
                out[k] = STEER_LATE + way
    return out


def sector_bruteforce(p: np.ndarray, i: int, j: int, sectors: np.ndarray, own: int,
                      radius: int) -> np.ndarray | None:
    """:func:`sector_view` written out on a dense map (the reference for tests): None where
    it has no view."""
    loc = neighbourhood(p, i, j).ravel()
    mine = np.array([sectors[i + k // 3 - 1, j + k % 3 - 1] == own for k in range(9)])
    free = loc == 0
    if (free & mine).any():
        return np.where(free & mine, 0.0, np.inf)
    own_only = np.where(sectors == own, p, 1.0)  # cells of other sectors count as visited
    view = frontier_bruteforce(own_only, i, j, radius)
    if view is not None:
        return np.where(np.isfinite(loc), view, np.inf)
    if free.any():
        return np.where(free, 0.0, np.inf)
    view = frontier_bruteforce(p, i, j, radius)
    if view is None:  # every cell near visited: the least visited neighbour
        view = np.where(np.arange(9) == CENTRE, np.inf, loc)
    return view
