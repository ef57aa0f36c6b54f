"""Far views: the 9 values a law reads beyond ``P_local`` (``p_global`` of
:func:`pheromone.laws.choose`), each from one robot's map: Algorithm 3's means (as printed,
or over the AOI's cells only) from Fenwick trees, the frontier's distances to cells without
pheromone, ``steer``'s and ``sector``'s scores. Which law reads which view:
``pheromone.laws.LAWS`` (``Law.view``)."""

from __future__ import annotations

import numpy as np

from pheromone._jit import kernel, kernel_no_alloc
from pheromone.fenwick import fen_band_pair, fen_quad
from pheromone.grid import CENTRE
from pheromone.waterpaths import nearest_by_water, way_steps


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


@kernel_no_alloc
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


@kernel_no_alloc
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


STEER_LATE = 1000.0
"""The score of a free neighbour from which the nearest node is farther than the search time
left: taken only when no free neighbour is in time, nearest the node first."""


@kernel_no_alloc
def way_back(a, b, nodes, accessible, open_water, dist, label):
    """Steps (8-connected) from cell (a, b) to the node nearest by water, the VISIT state's
    way (``pheromone.waterpaths``); +inf where no node is reachable."""
    t = nearest_by_water(a, b, nodes, accessible, open_water, dist, label)
    way = way_steps(a, b, t, nodes, accessible, open_water, dist, label) if t >= 0 else -1
    return np.inf if way < 0 else float(way)


@kernel_no_alloc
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


@kernel_no_alloc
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
