"""The paper's finite state machine (Figure 4, Table 1), one compiled transition function for
the batch simulator (``sim.kernel``) and the robot agent (``robot_agent.fsm.Brain``).

A robot's FSM is one row ``r`` of two arrays: ``ints[r]`` (:data:`STATE`, :data:`COUNT`,
:data:`TARGET`, :data:`REPORTS`) and ``floats[r]`` (:data:`T_BACK`, :data:`K_DIR`,
:data:`P_PREV`). States are the ints of :class:`State` (:data:`SEARCH`, :data:`VISIT`, :data:`REPORT`);
their labels (:data:`STATE_NAMES`) are for records and the agent.

One step of one robot, docs/SPEC.md "Simulation semantics" 5-7:

1. :func:`plan_step`: Table 1's transitions at the start of the step, (1) SEARCH -> VISIT
   after t_back steps of search (the nearest node becomes the target), (2) VISIT -> REPORT
   on reaching it; then the step's move: SEARCH builds ``P_local`` (eq. 36) and the law's
   far view (Algorithm 3, or another view of :mod:`pheromone.views`) and moves to the cell
   the law picks (eq. 21-24, Algorithm 4); VISIT moves one 8-connected step toward the node
   by water (:mod:`pheromone.waterpaths`);
   REPORT stays. The batch kernel, which keeps the map's sums in trees of its own, makes
   the same SEARCH step from plan_step's parts: :func:`near_views`, its own sums,
   :func:`means_view`, :func:`search_move`.
2. The caller exchanges with the node (its own business: the simulator's log, the agent's
   Zenoh link), then :func:`reported` closes marker (3) of Table 1, with the exchange
   acknowledged or failed: acknowledged, eq. 31-33 move t_back (if dynamic) and the report
   counts; either way the robot searches again with its counter at 0 (a failed report keeps
   its trace and deposits for the next one, Brain.report_failed).
3. The deposit (eq. 19-20), in the caller's map store.

The robot's map is read as ``values[row, cell_id[c]]`` at flat cell ``c`` (0 where
``cell_id[c]`` is -1): the agent's dense map, or the simulator's network map turned into the
robot's, with ``cell_id`` the identity.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from pheromone._jit import kernel, kernel_no_alloc
from pheromone.fenwick import fen_build
from pheromone.laws import VIEW_FRONTIER, VIEW_MEANS, VIEW_SECTOR, VIEW_STEER, choose
from pheromone.tback import evolve_one, evolve_swarm, p_back_from_counts, stale_t_back
from pheromone.views import (
    finite_means_from_sums,
    frontier_view,
    global_sums,
    means_from_sums,
    sector_view,
    steer_view,
)
from pheromone.waterpaths import nearest_by_water, on_course, visit_step, way_steps


class State(IntEnum):
    """The FSM's states (Figure 4), the one definition: ``ints[r, STATE]`` holds their
    values, records and the agent their :attr:`label`."""

    SEARCH = 0
    VISIT = 1
    REPORT = 2

    @property
    def label(self) -> str:
        """The state's name in records (``"search"``, ...)."""
        return self.name.lower()


SEARCH, VISIT, REPORT = (int(s) for s in State)
"""The states as the plain ints the compiled kernels compare."""
STATE_NAMES = tuple(s.label for s in State)
"""The states' labels, indexed by value."""

STATE, COUNT, TARGET, REPORTS = 0, 1, 2, 3
"""Columns of ``ints``: the state, search steps since the last report (or, when t_back counts
the whole cycle, the same counter, compared with t_back minus the way back), the target
node, acknowledged reports."""
T_BACK, K_DIR, P_PREV = 0, 1, 2
"""Columns of ``floats``: t_back, eq. 33's k, the last p_back (swarm t_back: the last gain;
stale t_back: the cells the map held at the last sync, ``pheromone.tback.stale_t_back``)."""


@kernel
def new_robots(n_robots, t_back, visits_nodes):
    """FSM rows of ``n_robots`` robots in SEARCH with t_back(0) = ``t_back`` (inf for a law
    that never visits), k(0) = 1, p_back(0) = 0 (Section 5.2)."""
    ints = np.zeros((n_robots, 4), dtype=np.int64)
    floats = np.zeros((n_robots, 3))
    floats[:, T_BACK] = t_back if visits_nodes else np.inf
    floats[:, K_DIR] = 1.0
    return ints, floats


@kernel
def transition(ints, floats, r, i, j, nodes, cycle, accessible, open_water, dist, label):
    """Table 1, markers (1) and (2), at the start of a step at cell (i, j); returns the state.

    The target is the node nearest by water (``pheromone.waterpaths``, ``open_water, dist,
    label`` its water field): the Euclidean nearest wherever the way to it is clear. A robot
    that no node can be reached from keeps searching; a visiting robot put off its course
    (never one that follows :func:`plan_step`) takes the node nearest by water from there.

    ``cycle`` reads t_back as the whole re-visit cycle (Section 4.2: "visits a communication
    node at T and ... again at T + t_back"): the robot leaves as soon as its search time
    plus the way to the nearest node (the VISIT steps, ``pheromone.waterpaths.way_steps``)
    reaches t_back. Otherwise t_back is the search time (Section 5.1, Table 1 (1): "search
    for a period of t_back")."""
    if ints[r, STATE] == SEARCH:
        due = ints[r, COUNT]
        near = -1
        if cycle and np.isfinite(floats[r, T_BACK]):
            near = nearest_by_water(i, j, nodes, accessible, open_water, dist, label)
            if near >= 0:
                due += way_steps(i, j, near, nodes, accessible, open_water, dist, label)
        if due >= floats[r, T_BACK]:
            if near < 0:
                near = nearest_by_water(i, j, nodes, accessible, open_water, dist, label)
            if near >= 0:
                ints[r, STATE] = VISIT
                ints[r, TARGET] = near
    elif ints[r, STATE] == VISIT and not on_course(i, j, ints[r, TARGET], nodes, accessible,
                                                   open_water, dist, label):
        near = nearest_by_water(i, j, nodes, accessible, open_water, dist, label)
        if near >= 0:
            ints[r, TARGET] = near
    if (ints[r, STATE] == VISIT and i == nodes[ints[r, TARGET], 0]
            and j == nodes[ints[r, TARGET], 1]):
        ints[r, STATE] = REPORT
    return ints[r, STATE]


@kernel_no_alloc
def local_block(accessible, cell_id, values, r, i, j, out):
    """``P_local`` of eq. 36 into ``out`` (9 values, row-major): +inf outside the AOI (the
    border guarantees (i, j) is never on the grid's edge). Returns True if a neighbour holds
    no pheromone (Algorithm 4 then needs no ``P_global``). Without reference counts: it runs
    at every search step of the batch kernel."""
    n = accessible.shape[1]
    has_zero = False
    for k in range(9):
        a, b = i + k // 3 - 1, j + k % 3 - 1
        if not accessible[a, b]:
            out[k] = np.inf
        else:
            cid = cell_id[a * n + b]
            out[k] = values[r, cid] if cid >= 0 else 0.0
        has_zero = has_zero or out[k] == 0.0
    return has_zero


@kernel
def refresh_trees(accessible, id_cell, n_ids, values, r, tree, rows, cols, dense):
    """Rebuild robot ``r``'s Fenwick trees from its map (after a large download)."""
    n = accessible.shape[1]
    dense[:, :] = 0
    for x in range(n_ids):
        c = id_cell[x]
        if accessible[c // n, c % n]:
            dense[c // n, c % n] = values[r, x]
    fen_build(tree[r], rows[r], cols[r], dense)


@kernel
def plan_step(ints, floats, r, i, j, u, law, view, cycle, accessible, nodes, open_water, dist,
              label, cell_id, id_cell, n_ids, values, tree, rows, cols, totals, stale, dense, acc,
              sector, own, p_local, p_global):
    """One step's transitions and move for robot ``r`` at (i, j) with uniform ``u``.

    Returns ``(state, ni, nj, k, far)``: the state after the transitions, the cell to move
    to, the law's choice ``k`` (-1 unless SEARCH) and whether ``p_global`` holds the far view
    it read (Algorithm 4 reads it only when no neighbour is at 0, ``steer`` and ``sector``
    always). ``p_local`` and ``p_global`` (9 values each) are filled for the caller's
    decision records.

    ``tree``, ``rows``, ``cols``, ``totals``: the robots' Fenwick trees of their maps (for a
    far view), rebuilt here first where ``stale[r]``; ``dense`` is their scratch; ``acc`` the
    prefix counts of AOI cells (``pheromone.views.accessible_prefix``); ``sector`` the fleet's
    sector table (``pheromone.views.sector_table``, any 2-d int array for other views) and
    ``own`` the robot's sector, its index in the fleet's roster; ``open_water``, ``dist``,
    ``label`` the nodes' water field (``pheromone.waterpaths.WaterPaths.kernel_args``).
    """
    state = transition(ints, floats, r, i, j, nodes, cycle, accessible, open_water, dist, label)
    if state == REPORT:
        return state, i, j, -1, False
    if state == VISIT:
        ni, nj = visit_step(i, j, ints[r, TARGET], nodes, accessible, open_water, dist, label)
        return state, ni, nj, -1, False
    far, needs_sums = near_views(view, ints, floats, r, i, j, accessible, cell_id, values, r,
                                 nodes, open_water, dist, label, sector, own, p_local, p_global)
    if needs_sums:
        if stale[r]:
            refresh_trees(accessible, id_cell, n_ids, values, r, tree, rows, cols, dense)
            stale[r] = False
        global_sums(tree[r], rows[r], cols[r], totals[r], i, j, p_global)
        means_view(view, tree.shape[1] - 1, tree.shape[2] - 1, acc, i, j, p_local, p_global)
    k, ni, nj = search_move(law, ints, r, i, j, p_local, p_global, u)
    return state, ni, nj, k, far


@kernel_no_alloc
def near_views(view, ints, floats, r, i, j, accessible, cell_id, values, row, nodes, open_water,
               dist, label, sector, own, p_local, p_global):
    """A SEARCH step's views, up to Algorithm 3: ``P_local`` (eq. 36) into ``p_local``, and
    the law's far view into ``p_global`` where it reads one without the map's sums (frontier,
    steer, sector: :mod:`pheromone.views`). Returns ``(far, needs_sums)``: whether the step
    reads a far view (Algorithm 4 reads it only when no neighbour is at 0, ``steer`` and
    ``sector`` always), and whether that view is still to be made from Algorithm 3's sums
    (``pheromone.views.global_sums`` into ``p_global``, then :func:`means_view`). The sums
    come from the caller's own store of the map: the Brain's trees, the batch kernel's
    network trees. The robot ``r``'s map is row ``row`` of ``values`` (the Brain's row r, the
    batch kernel's network map turned into the running robot's)."""
    has_zero = local_block(accessible, cell_id, values, row, i, j, p_local)
    if not (view in (VIEW_STEER, VIEW_SECTOR) or (view != 0 and not has_zero)):
        return False, False
    found = False
    if view == VIEW_FRONTIER:
        found = frontier_view(accessible, cell_id, values, row, i, j, p_local, p_global)
    elif view == VIEW_STEER:
        left = floats[r, T_BACK] - ints[r, COUNT] - 1
        found = steer_view(accessible, cell_id, values, row, i, j, left, nodes, open_water,
                           dist, label, has_zero, p_local, p_global)
    elif view == VIEW_SECTOR:
        found = sector_view(accessible, cell_id, values, row, i, j, sector, own, has_zero,
                            p_local, p_global)
    return True, not found


@kernel_no_alloc
def means_view(view, m, n, acc, i, j, p_local, p_global):
    """Algorithm 3 after its sums (in ``p_global``, an ``m x n`` map): the means of
    :data:`VIEW_MEANS`, or per AOI cell (``acc``: ``pheromone.views.accessible_prefix``) for
    ``global-finite`` and the frontier's fallback."""
    if view == VIEW_MEANS:
        means_from_sums(m, n, i, j, p_local, p_global)
    else:
        finite_means_from_sums(acc, i, j, p_local, p_global)


@kernel_no_alloc
def search_move(law, ints, r, i, j, p_local, p_global, u):
    """The law's choice ``k`` (eq. 21-24, Algorithm 4) with uniform ``u``, one more search step
    counted; returns ``(k, ni, nj)``, the cell it moves to."""
    k = choose(law, p_local, p_global, u)
    ints[r, COUNT] += 1
    return k, i + k // 3 - 1, j + k % 3 - 1


@kernel
def count_overlap(trace, trace_len, others, lo, hi, own_mark, others_mark, stamp):
    """Eq. 32's counts: ``(|c_overlap|, |c_r|)`` for the robot's cells ``trace[:trace_len]``
    and others' uploads ``others[lo:hi]`` (repeats count once). The marks are scratch arrays
    over the cell ids, never holding ``stamp`` before the call (stamps only grow)."""
    for x in range(lo, hi):
        others_mark[others[x]] = stamp
    return count_overlap_marked(trace, trace_len, others_mark, stamp, own_mark, stamp)


@kernel
def count_overlap_marked(trace, trace_len, others_at, since, own_mark, stamp):
    """Eq. 32's counts ``(|c_overlap|, |c_r|)`` where c_others is given per cell: cell ``c``
    is in it if ``others_at[c] >= since`` (the simulator passes each cell's last upload
    position in its log and the robot's last sync, so a report costs the robot's trace, not
    what the others uploaded). ``own_mark`` never holds ``stamp`` before the call."""
    own, overlap = 0, 0
    for x in range(trace_len):
        c = trace[x]
        if own_mark[c] != stamp:
            own_mark[c] = stamp
            own += 1
            if others_at[c] >= since:
                overlap += 1
    return overlap, own


@kernel
def reported(ints, floats, r, ok, dynamic, overlap, own, delta_t):
    """Table 1, marker (3): the exchange at the node is over; back to SEARCH, counter at 0.

    ``ok`` (acknowledged): the report counts and, if t_back is ``dynamic``, eq. 31-33 move
    it from the counts of :func:`count_overlap`. Failed (no reply, refused, outside the
    gate): nothing else changes; the trace waits for the next report. Returns the p_back
    computed (NaN if none)."""
    ints[r, STATE] = SEARCH
    ints[r, COUNT] = 0
    p_now = np.nan
    if ok:
        ints[r, REPORTS] += 1
        if dynamic:
            p_now = p_back_from_counts(overlap, own)
            floats[r, T_BACK], floats[r, K_DIR] = evolve_one(
                floats[r, T_BACK], floats[r, K_DIR], floats[r, P_PREV], p_now, delta_t)
            floats[r, P_PREV] = p_now
    return p_now


@kernel
def swarm_reported(floats, r, t_backs, gains, hist_len, window, gain, delta_t):
    """Swarm t_back after an acknowledged report: eq. 33 on the swarm's history
    (``pheromone.tback.evolve_swarm`` over the last ``window`` of the reports
    ``t_backs[:hist_len]``, ``gains[:hist_len]``, this one last) moves t_back and k; the
    report's ``gain`` becomes the robot's last (:data:`P_PREV`)."""
    floats[r, T_BACK], floats[r, K_DIR] = evolve_swarm(
        t_backs, gains, hist_len, window, floats[r, T_BACK], floats[r, K_DIR],
        floats[r, P_PREV], gain, delta_t)
    floats[r, P_PREV] = gain


@kernel
def stale_reported(floats, r, covered, steps, cells, share, delta_t, now):
    """Stale t_back after an acknowledged report at mission step ``now``
    (``pheromone.tback.stale_t_back``): ``covered`` of the AOI's ``cells`` hold pheromone in
    the map just synced, ``steps`` after the last sync; t_back moves and ``covered`` becomes
    the robot's last (:data:`P_PREV`)."""
    floats[r, T_BACK] = stale_t_back(covered, floats[r, P_PREV], steps, cells, share, delta_t,
                                     floats[r, T_BACK], now)
    floats[r, P_PREV] = covered
