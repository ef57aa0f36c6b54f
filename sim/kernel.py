"""One world of the batch simulator, compiled: docs/SPEC.md "Simulation semantics (normative)".

Robots act in index order within a step; one uniform variate per robot per step is drawn
from the world's generator whatever the robot does, so a world's result depends only on its
seed. Maps are kept as counts of deposits (``k > 0`` scales every value alike, and no
decision or MSE depends on the scale). A robot's map equals the network map at its last sync
plus its own deposits since; at an acknowledged report it becomes the network's (the field
protocol's upload and download).

The robots do not step in turn here, though the world is the same as if they did: each runs
ahead alone to its next report, and the reports are made in the order the robots act. One
map, the network's, serves every robot (it is turned into the map of the robot that runs),
so that a step costs the same whatever the size of the map and a report copies no map.
"""

from __future__ import annotations

import hashlib
import inspect
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pheromone._jit import compile_kernels, kernel_no_alloc, kernels
from pheromone.fenwick import fen_add, fen_band_pair, fen_quad
from pheromone.fsm import (
    COUNT,
    REPORT,
    REPORTS,
    SEARCH,
    STATE,
    T_BACK,
    TARGET,
    VISIT,
    count_overlap_marked,
    means_view,
    near_views,
    new_robots,
    reported,
    search_move,
    stale_reported,
    swarm_reported,
    transition,
)
from pheromone.tback import swarm_gain
from pheromone.views import global_sums, sums_from_prefixes
from pheromone.waterpaths import visit_step
from sim.compiled_world import CompiledWorld

__all__ = ["REPORT", "SEARCH", "VISIT", "run_world"]


def _run_world(w):
    """Step one world (:class:`sim.world_args.WorldArgs`); returns ``(reports, t_back, counts,
    network_sums, covered)``: reports per robot, final t_back per robot, ``counts`` (int64:
    covered cells, sum of their last-visit steps, the least of those, deposits, sum of
    squared deposits per cell, most deposits on one cell, and the sum over the steps of the
    last-visit sum after each), ``network_sums`` (its sum and sum of squares) and the covered
    cells (flat; every cell written in ``visits``, ``seen``, ``network``, ``last_upload``,
    ``marks``)."""
    accessible, nodes, n_robots, steps = w.accessible, w.nodes, w.n_robots, w.steps
    open_water, dist, label, start_i, start_j = w.open_water, w.dist, w.label, w.start_i, w.start_j
    law, view, visits_nodes, rng = w.law, w.far_view, w.visits_nodes, w.rng
    t_back_fixed, dynamic, t_back0, delta_t = w.t_back_fixed, w.dynamic, w.t_back0, w.delta_t
    swarm, stale, stale_share, acc, sector = w.swarm, w.stale, w.stale_share, w.acc, w.sector
    far_scan = w.far_scan
    cycle, deposit_left, printed, report_fail_p = w.cycle, w.deposit_left, w.printed, w.report_fail_p
    net_tree, net_rows, net_cols = w.net_tree, w.net_rows, w.net_cols
    map_ids, visits, seen, network, visit_log = w.map_ids, w.visits, w.seen, w.network, w.visit_log
    m, n = accessible.shape
    needs_global = view != 0
    keeps_map = visits_nodes or needs_global
    trees_follow = needs_global and not far_scan  # the trees turn into the running robot's too
    # The map the running robot reads, as the views read maps: row 0 of (1, m n), through ids.
    robot_map = network.reshape((1, m * n))
    totals = np.zeros(n_robots, dtype=network.dtype)  # each robot's map, summed
    trace_cap = steps + 1 if keeps_map else 1
    trace = np.empty((n_robots, trace_cap), dtype=np.int32)  # cells deposited on since sync
    # As printed, a robot's value at each cell of its trace when it came to report.
    trace_val = np.empty((n_robots, trace_cap) if printed else (1, 1), dtype=network.dtype)
    trace_len = np.zeros(n_robots, dtype=np.int64)
    log = np.empty(n_robots * trace_cap, dtype=np.int32)  # every upload's cell, in order
    log_val = np.ones(n_robots * trace_cap if printed else 1, dtype=network.dtype)
    log_len = 0
    synced = np.zeros(n_robots, dtype=np.int64)  # how much of the log each robot's map holds
    # Per cell the log position of its last upload plus one (0: none): eq. 32's c_others at a
    # report are the cells whose last upload is past the robot's sync.
    cid_last, own_mark = w.last_upload, w.marks
    stamp = 0
    # With far_scan, the trees stay the network's: a far view corrects them by a count of
    # the robot's deposits since its sync and of the uploads since (their rows and columns).
    scan_cap = trace_cap if far_scan else 1
    trace_row = np.empty((n_robots, scan_cap), dtype=np.int32)
    trace_col = np.empty((n_robots, scan_cap), dtype=np.int32)
    log_row = np.empty(n_robots * scan_cap, dtype=np.int32)
    log_col = np.empty(n_robots * scan_cap, dtype=np.int32)

    pos_i = np.full(n_robots, start_i, dtype=np.int64)
    pos_j = np.full(n_robots, start_j, dtype=np.int64)
    ints, floats = new_robots(n_robots, t_back0 if dynamic or swarm or stale else t_back_fixed,
                              visits_nodes)
    # stale t_back: the network's cells with pheromone, and the AOI's cells
    net_covered = 0
    aoi_cells = accessible.sum() if stale else 0
    hist_t_back = np.zeros(n_robots * steps if swarm else 1)
    hist_gain = np.zeros(n_robots * steps if swarm else 1)
    hist_len = 0
    p_local = np.empty(9)
    p_global = np.full(9, np.inf)
    net_sums = np.zeros(2)

    # Robot r's variate at step t is u_all[t * n_robots + r], and the cell it enters there
    # entered[t * n_robots + r]: as drawn and as entered when the robots act in turn.
    u_all = rng.random(steps * n_robots)
    entered = visit_log if visit_log.size else np.empty(steps * n_robots, dtype=np.int32)
    # Each robot runs ahead alone up to its next report: until then its moves depend only on
    # its own map, its variates and the world (the network map reaches a robot at its
    # reports alone). The reports are made in the order the robots act, by step and then by
    # robot, so the world is exactly that of the robots stepped in turn. And since nothing
    # else happens while one robot runs, no robot keeps a map of its own: over its run the
    # network map (and its trees) is turned into the robot's (:func:`_as_seen_by`), which is
    # the network's itself right after an acknowledged report.
    next_t = np.zeros(n_robots, dtype=np.int64)  # the step robot r acts at next
    waiting = np.zeros(n_robots, dtype=np.bool_)  # its report at next_t[r] not yet made
    started = 0
    while True:
        if started < n_robots:
            r = started
            started += 1
        else:  # the first report waiting: the least step, then the least robot
            r = -1
            first = steps
            for q in range(n_robots):
                if waiting[q] and next_t[q] < first:
                    first = next_t[q]
                    r = q
            if r < 0:
                break
        reporting = waiting[r]
        waiting[r] = False
        t = next_t[r]
        while t < steps:
            u = u_all[t * n_robots + r]
            i, j = pos_i[r], pos_j[r]
            state = ints[r, STATE]
            # Table 1's transitions are the FSM's; they can fire only when t_back is due
            # (or counted as a cycle) or the target node is reached.
            if not reporting and ((state == SEARCH and (cycle or ints[r, COUNT] >= floats[r, T_BACK]))
                                  or state == VISIT):
                state = transition(ints, floats, r, i, j, nodes, cycle, accessible, open_water,
                                   dist, label)
            ni, nj = i, j
            if state == SEARCH:
                # A law that keeps no map has no ids (map_ids): its P_local is all 0, read from no map.
                far, needs_sums = near_views(view, ints, floats, r, i, j, accessible, map_ids,
                                             robot_map, 0, nodes, open_water, dist, label,
                                             sector, r, p_local, p_global)
                if needs_sums and far_scan:
                    _scan_sums(net_tree, net_rows, net_cols, log_row, log_col, synced[r],
                               log_len, trace_row[r], trace_col[r], trace_len[r], totals[r], i,
                               j, p_global)
                elif needs_sums:
                    global_sums(net_tree, net_rows, net_cols, totals[r], i, j, p_global)
                if needs_sums:
                    means_view(view, m, n, acc, i, j, p_local, p_global)
                _, ni, nj = search_move(law, ints, r, i, j, p_local, p_global, u)
            elif state == VISIT:
                ni, nj = visit_step(i, j, ints[r, TARGET], nodes, accessible, open_water, dist,
                                    label)
            elif not reporting:  # wait here until every report before this one is made
                waiting[r] = True
                break
            else:
                reporting = False
                # Upload what the robot added since its last sync, download what others
                # uploaded meanwhile (Algorithm 2 with delta semantics, or as printed); then
                # P_r = P_net.
                ok = u >= report_fail_p
                overlap, own = 0, 0
                if ok and dynamic:  # eq. 31-32's counts
                    stamp += 1
                    overlap, own = count_overlap_marked(trace[r], trace_len[r], cid_last,
                                                        synced[r] + 1, own_mark, stamp)
                reported(ints, floats, r, ok, dynamic, overlap, own, delta_t)
                if ok and swarm:
                    stamp += 1
                    gain = swarm_gain(_new_cells(trace[r], trace_len[r], network, own_mark,
                                                 stamp), trace_len[r])
                    hist_t_back[hist_len], hist_gain[hist_len] = floats[r, T_BACK], gain
                    hist_len += 1
                    swarm_reported(floats, r, hist_t_back, hist_gain, hist_len, n_robots, gain,
                                   delta_t)
                if ok and stale:  # P_PREV: the network's covered cells at the last sync
                    stamp += 1
                    net_covered += _new_cells(trace[r], trace_len[r], network, own_mark, stamp)
                    stale_reported(floats, r, net_covered, trace_len[r], aoi_cells, stale_share,
                                   delta_t, t)
                if ok:
                    stamp += 1
                    log_len = _exchange(r, trace, trace_val, trace_len, log, log_val, cid_last,
                                        log_len, synced, network, totals, needs_global,
                                        printed, net_tree, net_rows, net_cols, net_sums, n,
                                        own_mark, stamp, far_scan, log_row, log_col)
                elif keeps_map:  # its map is still its last sync's and its trace
                    _as_seen_by(r, 1, trace, trace_len, log, log_val, synced, log_len, network,
                                trees_follow, printed, net_tree, net_rows, net_cols, n)

            # Deposit (eq. 19-20) at the cell entered by this step's move (or left by it).
            pos_i[r], pos_j[r] = ni, nj
            if keeps_map:
                di, dj = (i, j) if deposit_left else (ni, nj)
                c = di * n + dj
                network[c] += 1
                if trees_follow:
                    fen_add(net_tree, net_rows, net_cols, di, dj, 1)
                elif far_scan:
                    trace_row[r, trace_len[r]], trace_col[r, trace_len[r]] = di, dj
                if needs_global:
                    totals[r] += 1
                trace[r, trace_len[r]] = c
                trace_len[r] += 1
            entered[t * n_robots + r] = ni * n + nj
            t += 1
        next_t[r] = t
        if keeps_map:  # the network map as the network holds it again
            if printed and waiting[r]:  # what it will upload: its map at its trace's cells
                for x in range(trace_len[r]):
                    trace_val[r, x] = network[trace[r, x]]
            _as_seen_by(r, -1, trace, trace_len, log, log_val, synced, log_len, network,
                        trees_follow, printed, net_tree, net_rows, net_cols, n)

    # The counts of the deposits (eq. 19-20's cells, for the MSE) and of coverage and
    # idleness (the cell entered is visited at step t + 1), step by step as the robots act.
    covered = np.empty(min(m * n, n_robots * steps + 1), dtype=np.int64)
    n_covered = 1
    start = start_i * n + start_j
    covered[0] = start
    seen[start] = 1
    seen_sum = 1
    last_sums = 0  # the last-visit sums after each step, summed (idleness over the mission)
    sq_sum = 0
    most = 0
    for t in range(steps):
        for r in range(n_robots):
            e = entered[t * n_robots + r]
            c = e
            if deposit_left:
                c = entered[(t - 1) * n_robots + r] if t > 0 else start
            v = visits[c]
            visits[c] = v + 1
            sq_sum += 2 * v + 1
            most = max(most, v + 1)
            if seen[e] == 0:
                covered[n_covered] = e
                n_covered += 1
            seen_sum += t + 2 - seen[e]
            seen[e] = t + 2
        last_sums += seen_sum - n_covered

    least_seen = seen[covered[0]]
    for x in range(n_covered):
        least_seen = min(least_seen, seen[covered[x]])
    counts = np.array([n_covered, seen_sum - n_covered, least_seen - 1, n_robots * steps,
                       sq_sum, most, last_sums], dtype=np.int64)
    return ints[:, REPORTS].copy(), floats[:, T_BACK].copy(), counts, net_sums, covered[:n_covered]


@kernel_no_alloc
def _new_cells(trace, trace_len, network, mark, stamp):
    """How many distinct cells of ``trace[:trace_len]`` the network map has no pheromone in."""
    new = 0
    for x in range(trace_len):
        c = trace[x]
        if mark[c] != stamp:
            mark[c] = stamp
            if network[c] == 0:
                new += 1
    return new


@kernel_no_alloc
def _scan_sums(tree, rows, cols, log_row, log_col, since, log_len, own_row, own_col, own_len,
               total, i, j, out):
    """Algorithm 3, step 2's numerators (:func:`pheromone.views.sums_from_prefixes`) into
    ``out`` from the network's Fenwick trees corrected by two scans: each prefix sum at (i, j)
    is the trees', less the uploads ``log_row/col[since:log_len]``, plus the robot's own
    deposits ``own_row/col[:own_len]``: the robot's map, whose trees are not kept (``far_scan``).
    Exact integer counts, as up-to-date trees would hold them: the same means, bit for bit."""
    q11, q10, q01, q00 = fen_quad(tree, i, j)
    r1, r0 = fen_band_pair(rows, i)
    c1, c0 = fen_band_pair(cols, j)
    a11, a10, a01, a00, ar1, ar0, ac1, ac0 = _count_prefixes(own_row, own_col, 0, own_len, i, j)
    b11, b10, b01, b00, br1, br0, bc1, bc0 = _count_prefixes(log_row, log_col, since, log_len,
                                                             i, j)
    sums_from_prefixes(q11 + a11 - b11, q10 + a10 - b10, q01 + a01 - b01, q00 + a00 - b00,
                       r1 + ar1 - br1, r0 + ar0 - br0, c1 + ac1 - bc1, c0 + ac0 - bc0, total,
                       out)


@kernel_no_alloc
def _count_prefixes(row, col, lo, hi, i, j):
    """How many of the cells ``(row[x], col[x])``, ``lo <= x < hi``, fall in each prefix
    region of :func:`pheromone.views.sums_from_prefixes` at (i, j)."""
    q11 = q10 = q01 = q00 = r1 = r0 = c1 = c0 = 0
    for x in range(lo, hi):
        up1, up0 = int(row[x] <= i), int(row[x] < i)
        we1, we0 = int(col[x] <= j), int(col[x] < j)
        q11 += up1 * we1
        q10 += up1 * we0
        q01 += up0 * we1
        q00 += up0 * we0
        r1 += up1
        r0 += up0
        c1 += we1
        c0 += we0
    return q11, q10, q01, q00, r1, r0, c1, c0


@kernel_no_alloc
def _as_seen_by(r, sign, trace, trace_len, log, log_val, synced, log_len, network,
                with_trees, printed, net_tree, net_rows, net_cols, n):
    """Turn the network map and its trees into robot ``r``'s map (``sign`` 1) or back (-1).

    A robot's map is the network's at its last sync plus its deposits since, its trace: so
    the uploads since its sync come out and its trace goes in. Right after an acknowledged
    report both are empty, and the robot's map is the network's itself. ``with_trees``: the
    trees too. In one call with every array: a call per cell would cost numba reference
    counts on each."""
    for x in range(synced[r], log_len):
        c = log[x]
        v = log_val[x] if printed else 1
        network[c] -= sign * v
        if with_trees:
            fen_add(net_tree, net_rows, net_cols, c // n, c % n, -sign * v)
    for x in range(trace_len[r]):
        c = trace[r, x]
        network[c] += sign
        if with_trees:
            fen_add(net_tree, net_rows, net_cols, c // n, c % n, sign)


@kernel_no_alloc
def _exchange(r, trace, trace_val, trace_len, log, log_val, cid_last, log_len, synced,
              network, totals, needs_global, printed, net_tree, net_rows, net_cols, net_sums, n,
              own_mark, stamp, far_scan, log_row, log_col):
    """Robot ``r``'s acknowledged exchange in the simulator's log: append its upload (the
    trace's deposits; as printed, its value at each cell of its trace, once: ``trace_val``),
    apply it to the network map, its running sums and Fenwick trees (for a far view), and
    mark the robot synced, its map now the network's; with ``far_scan``, the upload's rows and
    columns into ``log_row``, ``log_col``. Returns the new log length."""
    start = log_len
    if printed:  # P_net' = P_net + P_r .* M_trace: P_r at each traced cell, once
        for x in range(trace_len[r]):
            c = trace[r, x]
            if own_mark[c] != stamp:
                own_mark[c] = stamp
                log[log_len] = c
                log_val[log_len] = trace_val[r, x]
                log_len += 1
    else:
        for x in range(trace_len[r]):
            log[log_len] = trace[r, x]
            log_len += 1
    for x in range(start, log_len):
        c = log[x]
        v = log_val[x] if printed else 1
        old = network[c]
        network[c] = old + v
        net_sums[0] += v
        net_sums[1] += 2.0 * old * v + v * v
        if needs_global:
            fen_add(net_tree, net_rows, net_cols, c // n, c % n, v)
        cid_last[c] = x + 1
        if far_scan:
            log_row[x], log_col[x] = c // n, c % n
    totals[r] = net_sums[0]  # P_r = P_net
    synced[r] = log_len
    trace_len[r] = 0
    return log_len


def _sources_stamp() -> str:
    """A hash of this file, of every core kernel's module and of the module that says how
    they compile. Numba's cache checks only the stamp (mtime, size) of the file that defines
    the compiled function, this one: after an edit of a core kernel it would serve stale
    machine code."""
    files = sorted({inspect.getfile(fn) for fn in kernels()}
                   | {__file__, inspect.getfile(compile_kernels)})
    return hashlib.sha256(b"".join(Path(f).read_bytes() for f in files)).hexdigest()[:16]


def _cache_dir() -> Path:
    """Where the compiled world is kept: a directory named by :func:`_sources_stamp`, in the
    user's ``NUMBA_CACHE_DIR`` if set, else this tree's ``__pycache__`` if writable, else the
    user's cache. It holds the modules compiled ahead (``sim.compiled_world``) and numba's own
    JIT cache. An edit of any core kernel gives a new directory, so naming it is all the
    invalidation needs; old directories stay, a few MB each, until ``__pycache__`` is
    cleaned."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    if base:
        root = Path(base)
    else:
        tree = Path(__file__).parent / "__pycache__"
        writable = os.access(tree if tree.exists() else tree.parent, os.W_OK)
        root = tree if writable else Path(os.environ.get("XDG_CACHE_HOME") or
                                          Path.home() / ".cache") / "pheronet"
    return root / f"numba-{_sources_stamp()}"


def _jit() -> Callable:
    """:func:`_run_world` under numba's JIT, compiled on first call for each variant and cached
    on disk (see :func:`_cache_dir`) together with the core kernels it calls."""
    import numba
    from numba.core import config as numba_config

    # What NUMBA_CACHE_DIR sets at numba's import (numba defines its settings at run time).
    numba_config.CACHE_DIR = str(_cache_dir())  # type: ignore[attr-defined]
    compile_kernels()
    return numba.njit(cache=True, nogil=True)(_run_world)


run_world: Callable
if os.environ.get("PHERONET_NO_JIT") == "1":  # plain Python, for debugging (slow)
    run_world = _run_world
else:
    run_world = CompiledWorld(_run_world, _cache_dir, _jit)
