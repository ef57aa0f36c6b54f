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

from pheromone._jit import kernel, kernel_no_alloc
from pheromone.fenwick import Fenwick2D, fen_band_pair, fen_quad
from pheromone.grid import CENTRE
from pheromone.waterpaths import nearest_by_water, way_steps


@kernel_no_alloc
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


@kernel_no_alloc
def pick_equal(values, target, u):
    """:func:`pick_uniform` over the entries of ``values`` (9) equal to ``target``, without
    building the mask (a decision allocates nothing)."""
    count = 0
    for k in range(9):
        if values[k] == target:
            count += 1
    if count == 0:
        return CENTRE
    kth = min(int(u * count), count - 1)
    for k in range(9):
        if values[k] == target:
            if kth == 0:
                return k
            kth -= 1
    return CENTRE


@kernel_no_alloc
def least_of(values):
    """The least of 9 values."""
    least = values[0]
    for k in range(1, 9):
        if values[k] < least:
            least = values[k]
    return least


@kernel_no_alloc
def pick_least_finite(values, u):
    """A random one of the least of ``values`` (9); the centre if every one is +inf."""
    least = least_of(values)
    if not np.isfinite(least):
        return CENTRE
    return pick_equal(values, least, u)


@kernel_no_alloc
def f_local(p_local, p_global, u):
    """Eq. 23-24: the neighbour (centre included) with the least pheromone; ties at random."""
    return pick_equal(p_local, least_of(p_local), u)


@kernel_no_alloc
def f_global(p_local, p_global, u):
    """Algorithm 4: a random neighbour with no pheromone if there is one (steps 4-10), else a
    random direction of least mean pheromone in ``P_global`` (steps 12-18); the centre if
    every direction is +inf."""
    for k in range(9):
        if p_local[k] == 0.0:
            return pick_equal(p_local, 0.0, u)
    return pick_least_finite(p_global, u)


@kernel_no_alloc
def f_random(p_local, p_global, u):
    """The random baseline: uniform among the finite neighbours, never staying put."""
    count = 0
    for k in range(9):
        if k != CENTRE and np.isfinite(p_local[k]):
            count += 1
    if count == 0:
        return CENTRE
    kth = min(int(u * count), count - 1)
    for k in range(9):
        if k != CENTRE and np.isfinite(p_local[k]):
            if kth == 0:
                return k
            kth -= 1
    return CENTRE


@kernel_no_alloc
def f_local_matlab(p_local, p_global, u):
    """Eq. 23-24 as a Matlab implementation most likely ran it (reading ``matlab``): a random
    neighbour with no pheromone if there is one (as Algorithm 4), else the *first* least cell
    in Matlab's column-major order of the 3x3 block, ``min()``'s index, with no random
    tie-break among visited cells."""
    for k in range(9):
        if p_local[k] == 0.0:
            return pick_equal(p_local, 0.0, u)
    best, least = CENTRE, np.inf
    for col in range(3):  # Matlab's P_local(:): the row offset varies fastest
        for row in range(3):
            k = row * 3 + col
            if p_local[k] < least:
                best, least = k, p_local[k]
    return best


LOCAL, GLOBAL, RANDOM, LOCAL_MATLAB, GLOBAL_FINITE, FRONTIER = 0, 1, 2, 3, 4, 5
"""Law codes. ``LOCAL_MATLAB`` is f_local under the ``matlab`` reading; ``GLOBAL_FINITE`` and
``FRONTIER`` decide as f_global (Algorithm 4) on another far view (:mod:`pheromone.views`)."""


@kernel_no_alloc
def choose(law, p_local, p_global, u):
    """Dispatch on the law's code (compiled kernels cannot take a function table)."""
    if law == LOCAL:
        return f_local(p_local, p_global, u)
    if law in (GLOBAL, GLOBAL_FINITE, FRONTIER):
        return f_global(p_local, p_global, u)
    if law == LOCAL_MATLAB:
        return f_local_matlab(p_local, p_global, u)
    if law in (STEER, SECTOR):
        return f_steer(p_local, p_global, u)
    return f_random(p_local, p_global, u)


VIEW_NONE, VIEW_MEANS, VIEW_MEANS_FINITE, VIEW_FRONTIER = 0, 1, 2, 3
"""What a law reads beyond ``P_local`` as its 9 far values (``p_global``): nothing;
Algorithm 3 as printed (+inf border cells count as zeros); Algorithm 3 over the AOI's cells
only (:func:`global_means_finite`); the frontier distances of :func:`frontier_view`. Also
``VIEW_STEER`` and ``VIEW_SECTOR`` below, read at every search step."""


@dataclass(frozen=True)
class Law:
    """A behaviour law and what it needs: its far view (``P_global`` or another), node
    visits or not."""

    name: str
    code: int
    view: int
    visits_nodes: bool
    summary: str = ""

    @property
    def needs_global(self) -> bool:
        """True if the law reads a far view (and so keeps its map's Fenwick trees)."""
        return self.view != VIEW_NONE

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

    def read_as(self, matlab_ties: bool, finite_corners: bool) -> Law:
        """This law under a reading's switches (:mod:`pheromone.readings`): f_local with
        Matlab's tie-break, f_global with Algorithm 3 over the AOI's cells only."""
        if self.code == LOCAL and matlab_ties:
            return Law(self.name, LOCAL_MATLAB, self.view, self.visits_nodes, self.summary)
        if self.code == GLOBAL and finite_corners:
            return Law(self.name, GLOBAL_FINITE, VIEW_MEANS_FINITE, self.visits_nodes,
                       self.summary)
        return self


LAWS: dict[str, Law] = {
    "local": Law("local", LOCAL, VIEW_NONE, True, "eq. 23-24, the least of the 3x3 block"),
    "global": Law("global", GLOBAL, VIEW_MEANS, True, "Algorithms 3-4 as printed"),
    "random": Law("random", RANDOM, VIEW_NONE, False, "uniform among the free neighbours"),
    "global-finite": Law("global-finite", GLOBAL_FINITE, VIEW_MEANS_FINITE, True,
                         "Algorithm 4 on Algorithm 3's means over AOI cells only: no corner "
                         "artefact"),
    "frontier": Law("frontier", FRONTIER, VIEW_FRONTIER, True,
                    "Algorithm 4 toward the nearest cells without pheromone (Chebyshev "
                    "rings), else as global-finite"),
}


@kernel_no_alloc
def global_sums(tree, rows, cols, total, i, j, out):
    """Algorithm 3, step 2's numerators into ``out``: P' summed over the eight overlapping
    regions that include row i / column j (the centre gets 0), from one map's Fenwick trees."""
    q_ij, q_ijm, q_imj, q_imjm = fen_quad(tree, i, j)  # all eight regions from these four
    r_i, r_im = fen_band_pair(rows, i)
    c_j, c_jm = fen_band_pair(cols, j)
    sums_from_prefixes(q_ij, q_ijm, q_imj, q_imjm, r_i, r_im, c_j, c_jm, total, out)


@kernel_no_alloc
def sums_from_prefixes(q_ij, q_ijm, q_imj, q_imjm, r_i, r_im, c_j, c_jm, total, out):
    """Algorithm 3, step 2's numerators into ``out`` from the map's prefix sums at the robot's
    cell (i, j): ``q_ij`` over rows 0..i and columns 0..j, ``q_ijm`` to column j-1, ``q_imj``
    to row i-1, ``q_imjm`` both; ``r_i``, ``r_im`` whole rows 0..i and 0..i-1; ``c_j``,
    ``c_jm`` whole columns; ``total`` the whole map."""
    out[0] = q_ij
    out[1] = r_i
    out[2] = r_i - q_ijm
    out[3] = c_j
    out[4] = 0.0
    out[5] = total - c_jm
    out[6] = c_j - q_imj
    out[7] = total - r_im
    out[8] = total - r_im - c_jm + q_imjm


@kernel
def global_means(tree, rows, cols, total, i, j, p_local, out):
    """Algorithm 3 into ``out`` (9 values) from one map's Fenwick trees, robot at (i, j).

    Step 1 (+inf as 0) is how the trees are kept; step 2 averages the eight overlapping
    regions that include row i / column j, dividing by the region's number of cells with
    +inf cells counted as zeros, exactly as printed (1-based ``i x j`` etc.); the centre is
    +inf; steps 3-4 add +inf where ``P_local`` is +inf.
    """
    global_sums(tree, rows, cols, total, i, j, out)
    means_from_sums(tree.shape[0] - 1, tree.shape[1] - 1, i, j, p_local, out)


@kernel_no_alloc
def means_from_sums(m, n, i, j, p_local, out):
    """Algorithm 3, step 2's division and steps 3-4 on the numerators in ``out``
    (:func:`global_sums`) for an ``m x n`` map, as :func:`global_means` states them."""
    a = i + 1  # the paper's 1-based indices
    b = j + 1
    up, down, west, east = a, m - a + 1, b, n - b + 1
    out[0] = out[0] / (up * west)
    out[1] = out[1] / (up * n)
    out[2] = out[2] / (up * east)
    out[3] = out[3] / (m * west)
    out[4] = np.inf
    out[5] = out[5] / (m * east)
    out[6] = out[6] / (down * west)
    out[7] = out[7] / (down * n)
    out[8] = out[8] / (down * east)
    for k in range(9):
        if np.isinf(p_local[k]):
            out[k] = np.inf


@kernel_no_alloc
def region_count(acc, a0, a1, b0, b1):
    """Cells of rows a0..a1, columns b0..b1 counted by ``acc``, an ``(m+1, n+1)`` inclusive
    prefix count with a leading zero row and column (:func:`accessible_prefix`)."""
    return acc[a1 + 1, b1 + 1] - acc[a0, b1 + 1] - acc[a1 + 1, b0] + acc[a0, b0]


def accessible_prefix(accessible: np.ndarray) -> np.ndarray:
    """Prefix counts of AOI cells for :func:`region_count`, ``(m+1, n+1)`` int64."""
    m, n = accessible.shape
    out = np.zeros((m + 1, n + 1), dtype=np.int64)
    out[1:, 1:] = accessible.astype(np.int64).cumsum(axis=0).cumsum(axis=1)
    return out


@kernel
def global_means_finite(tree, rows, cols, total, acc, i, j, p_local, out):
    """Algorithm 3 with each region's sum divided by its number of AOI cells, not of all
    cells: the +inf border no longer counts as zeros, so small regions next to a corner are
    not made to look empty (reading switch ``corners=excluded`` of f_global; law
    ``global-finite``). Each region holds the robot's cell, so no count is 0."""
    global_sums(tree, rows, cols, total, i, j, out)
    finite_means_from_sums(acc, i, j, p_local, out)


@kernel_no_alloc
def finite_means_from_sums(acc, i, j, p_local, out):
    """:func:`global_means_finite`'s division and steps 3-4 on the numerators in ``out``."""
    m = acc.shape[0] - 1
    n = acc.shape[1] - 1
    out[0] = out[0] / region_count(acc, 0, i, 0, j)
    out[1] = out[1] / region_count(acc, 0, i, 0, n - 1)
    out[2] = out[2] / region_count(acc, 0, i, j, n - 1)
    out[3] = out[3] / region_count(acc, 0, m - 1, 0, j)
    out[4] = np.inf
    out[5] = out[5] / region_count(acc, 0, m - 1, j, n - 1)
    out[6] = out[6] / region_count(acc, i, m - 1, 0, j)
    out[7] = out[7] / region_count(acc, i, m - 1, 0, n - 1)
    out[8] = out[8] / region_count(acc, i, m - 1, j, n - 1)
    for k in range(9):
        if np.isinf(p_local[k]):
            out[k] = np.inf


FRONTIER_RADIUS = 24
"""How far (Chebyshev rings) the frontier law looks for less pheromone: at most
(2 R + 1)^2 cells read per decision, and only when no neighbour is at 0."""


ANY_SECTOR = -1
"""``own`` of :func:`ring_scan` for targets in every sector (its ``sector`` unread)."""


@kernel
def frontier_view(accessible, cell_id, values, r, i, j, p_local, out):
    """The frontier law's far view into ``out``: for each neighbour, the Chebyshev distance
    to the nearest cells without pheromone (in the robot's map), searched ring by ring
    around (i, j) up to :data:`FRONTIER_RADIUS`; +inf where ``P_local`` is +inf and at the
    centre. Returns False if no such cell is that near (``out`` all +inf).

    Every cell without pheromone in the nearest ring is a target, and a step to the least
    value of ``out`` brings the robot one ring nearer one of them: a descent that cannot
    oscillate, since the robot's own deposits only fall on cells it has left behind.
    ``values[r, cell_id[c]]`` is the robot's map at flat cell ``c`` (0 where ``cell_id`` is
    -1), the simulator's compact store and the agent's dense map alike."""
    for k in range(9):
        out[k] = np.inf
    for d in range(2, FRONTIER_RADIUS + 1):
        found, _ = ring_scan(accessible, cell_id, values, r, i, j, d, accessible, ANY_SECTOR,
                             p_local, out)
        if found:
            return True
    return False


@kernel
def ring_scan(accessible, cell_id, values, r, i, j, d, sector, own, p_local, out):
    """Ring ``d`` (Chebyshev) around (i, j): each neighbour's distance to the ring's cells
    without pheromone in sector ``own`` of the table ``sector`` (:func:`sector_table`; every
    AOI cell for :data:`ANY_SECTOR`, ``sector`` then unread) lowers ``out``. Returns
    ``(mine, other)``: whether the ring holds such cells of the sector, of other sectors."""
    m, n = accessible.shape
    mine, other = False, False
    a0, a1, b1 = max(i - d, 0), min(i + d, m - 1), min(j + d, n - 1)
    for a in range(a0, a1 + 1):
        edge = a == i - d or a == i + d
        step = 1 if edge else 2 * d
        b = max(j - d, 0) if edge else j - d
        while b <= b1:
            if b >= 0 and accessible[a, b]:
                cid = cell_id[a * n + b]
                if cid < 0 or values[r, cid] == 0:
                    if own < 0 or sector[a, b] == own:
                        mine = True
                        for k in range(9):
                            if k != 4 and np.isfinite(p_local[k]):
                                da = abs(a - (i + k // 3 - 1))
                                db = abs(b - (j + k % 3 - 1))
                                dist = da if da > db else db
                                if dist < out[k]:
                                    out[k] = dist
                    else:
                        other = True
            b += step
    return mine, other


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




STEER = 6
"""Law code of ``steer`` (:data:`LAWS`): the least of its far view :func:`steer_view`."""

VIEW_STEER = 4
"""The far view of ``steer``: scores for every neighbour, also when some hold no pheromone
(:func:`steer_view`)."""

STEER_LATE = 1000.0
"""The score of a free neighbour from which the nearest node is farther than the search time
left: taken only when no free neighbour is in time, nearest the node first."""


@kernel_no_alloc
def f_steer(p_local, p_global, u):
    """The neighbour with the least score in ``p_global`` (:func:`steer_view`), ties at
    random; the centre if every score is +inf."""
    return pick_least_finite(p_global, u)


@kernel
def way_back(a, b, nodes, accessible, open_water, dist, label):
    """Steps (8-connected) from cell (a, b) to the node nearest by water, the VISIT state's
    way (``pheromone.waterpaths``); +inf where no node is reachable."""
    t = nearest_by_water(a, b, nodes, accessible, open_water, dist, label)
    way = way_steps(a, b, t, nodes, accessible, open_water, dist, label) if t >= 0 else -1
    return np.inf if way < 0 else float(way)


@kernel
def steer_view(accessible, cell_id, values, r, i, j, left, nodes, open_water, dist, label,
               has_zero, p_local, out):
    """``steer``'s far view into ``out``: ``frontier``'s, with free cells chosen so that the
    search ends near a node. False if it has none (the caller then reads
    :func:`global_means_finite`).

    ``left``: search steps left after this one (t_back minus the steps searched, minus 1;
    +inf for t_back = inf). A free neighbour (at 0) is *in time* if its nearest node is at
    most ``left`` steps away: taking those, the search path itself, not a VISIT over covered
    water, brings the robot toward a node when t_back is up. Scores, least first: 0 for a
    free neighbour in time (Algorithm 4 steps 4-10, one at random), :data:`STEER_LATE` plus
    its way back for one that is not; without a free neighbour, :func:`frontier_view`'s
    distance to the nearest free cells. The rule never trades a free cell for a covered one
    (forcing the robot home over covered cells cut its search short: at t_back 50 it covered
    0.18 against f_global's 0.31, 10 robots)."""
    if not has_zero:
        return frontier_view(accessible, cell_id, values, r, i, j, p_local, out)
    for k in range(9):
        out[k] = np.inf
        if k != CENTRE and p_local[k] == 0.0:
            out[k] = 0.0
            if np.isfinite(left):
                way = way_back(i + k // 3 - 1, j + k % 3 - 1, nodes, accessible, open_water,
                               dist, label)
                if way > left:
                    out[k] = STEER_LATE + way
    return True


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


LAWS["steer"] = Law("steer", STEER, VIEW_STEER, True,
                    "frontier whose free cells are chosen so that the search ends near a node")


SECTOR = 7
"""Law code of ``sector`` (:data:`LAWS`): the least of its far view :func:`sector_view`."""

VIEW_SECTOR = 5
"""The far view of ``sector``: scores for every neighbour, read at every search step
(:func:`sector_view`)."""


def sector_table(accessible: np.ndarray, centre: tuple[int, int], n_sectors: int) -> np.ndarray:
    """The AOI's cells split into ``n_sectors`` sectors of (nearly) equal numbers of cells
    by their bearing from ``centre`` (the robots' common start): the cells sorted by angle
    (ties by distance, then flat index, so the table is a function of its arguments alone),
    cut into equal counts. ``(m, n)`` int32, the sector of each cell, -1 outside the AOI.
    Works for any AOI shape; O(cells log cells), so built once per (grid, fleet size)."""
    if n_sectors < 1:
        raise ValueError(f"n_sectors={n_sectors}: a fleet has at least one robot")
    flat = np.flatnonzero(accessible.ravel())
    n = accessible.shape[1]
    da, db = flat // n - centre[0], flat % n - centre[1]
    order = np.lexsort((flat, da * da + db * db, np.arctan2(db, da)))
    out = np.full(accessible.size, -1, dtype=np.int32)
    out[flat[order]] = np.arange(flat.size, dtype=np.int64) * n_sectors // max(flat.size, 1)
    return out.reshape(accessible.shape)


NO_SECTORS = np.full((1, 1), -1, dtype=np.int32)
NO_SECTORS.setflags(write=False)
"""The sector table of a law without sectors (never read): one array type for every law, so
the batch simulator compiles one world and the Brain calls one ``plan_step``."""


@kernel
def sector_view(accessible, cell_id, values, r, i, j, sector, own, has_zero, p_local, out):
    """``sector``'s far view into ``out``: robot ``r`` prefers the cells of its own sector
    ``own`` (of :func:`sector_table`). Always True: it always has a view.

    Scores, least first (:func:`f_steer` takes one of the least at random):

    1. 0 for a cell of the 3x3 block without pheromone in the own sector (Algorithm 4,
       steps 4-10, restricted to the sector; the centre only where a reading deposits on
       the cell left);
    2. else the Chebyshev distance from each neighbour to the nearest own-sector cells
       without pheromone, searched ring by ring up to :data:`FRONTIER_RADIUS`
       (:func:`frontier_view` restricted to the sector);
    3. else ``frontier``'s choices: 0 for any cell of the block without pheromone
       (Algorithm 4), else :func:`frontier_view`;
    4. else (no cell without pheromone within the radius: a patrol) the neighbours'
       pheromone, so the least visited is taken (eq. 23-24 without staying put), not
       Algorithm 3's means: a descent of the visit counts revisits the cells that waited
       longest (f_local's strength in a long mission), where the means led robots to chase
       regions and leave others unvisited.

    Why: without sharing (t_back = inf, or between syncs) robots that start at one cell
    overlap as random sets do; a sector per robot of the fleet is the a priori
    coordination that sharing cannot give."""
    found = False
    for k in range(9):
        out[k] = np.inf
        if p_local[k] == 0.0 and sector[i + k // 3 - 1, j + k % 3 - 1] == own:
            out[k] = 0.0
            found = True
    if found:
        return True
    nearest_other = 0  # the first ring with free cells of other sectors: frontier's targets
    for d in range(2, FRONTIER_RADIUS + 1):  # one search for steps 2 and 3
        mine, other = ring_scan(accessible, cell_id, values, r, i, j, d, sector, own,
                                p_local, out)
        if mine:
            return True
        if other and nearest_other == 0:
            nearest_other = d
    if has_zero:
        for k in range(9):
            out[k] = 0.0 if p_local[k] == 0.0 else np.inf
        return True
    if nearest_other:  # frontier_view's result: that ring holds no cell of the own sector
        ring_scan(accessible, cell_id, values, r, i, j, nearest_other, accessible, ANY_SECTOR,
                  p_local, out)
        return True
    for k in range(9):  # patrol: the least visited neighbour (eq. 23-24, never staying)
        out[k] = np.inf if k == CENTRE else p_local[k]
    return True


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


LAWS["sector"] = Law("sector", SECTOR, VIEW_SECTOR, True,
                     "frontier toward the robot's own sector of the AOI first (sectors of "
                     "equal cell counts by bearing from the start, one per robot of the fleet)")
