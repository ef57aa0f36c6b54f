"""One world of the batch simulator, compiled: docs/SPEC.md "Simulation semantics (normative)".

Robots act in index order within a step; one uniform variate per robot per step is drawn
from the world's generator whatever the robot does, so a world's result depends only on its
seed. A robot's map is kept as counts of deposits (``k > 0`` scales every value alike, and
no decision or MSE depends on the scale). It equals the network map at the robot's last
sync plus its own deposits since; at a report it adds what others uploaded in between (the
field protocol's download), so a step costs the same whatever the size of the map.
"""

from __future__ import annotations

import hashlib
import inspect
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pheromone._jit import compile_kernels, kernel, kernel_no_alloc, kernels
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
from pheromone.views import (
    global_sums,
    sums_from_prefixes,
)
from pheromone.waterpaths import visit_step
from sim.compiled_world import CompiledWorld

__all__ = ["REPORT", "SEARCH", "VISIT", "run_world"]


def _run_world(w):
    """Step one world (:class:`sim.world_args.WorldArgs`); returns ``(reports, t_back, counts,
    network_sums, covered)``: reports per robot, final t_back per robot, ``counts`` (int64:
    covered cells, sum of their last-visit steps, the least of those, deposits, sum of
    squared deposits per cell, most deposits on one cell, and the sum over the steps of the
    last-visit sum after each), ``network_sums`` (its sum and sum
    of squares) and the covered cells (flat; every cell written in ``visits``, ``seen``,
    ``network``)."""
    accessible, nodes, n_robots, steps = w.accessible, w.nodes, w.n_robots, w.steps
    open_water, dist, label, start_i, start_j = w.open_water, w.dist, w.label, w.start_i, w.start_j
    law, view, visits_nodes, rng = w.law, w.far_view, w.visits_nodes, w.rng
    t_back_fixed, dynamic, t_back0, delta_t = w.t_back_fixed, w.dynamic, w.t_back0, w.delta_t
    swarm, stale, stale_share, far_scan = w.swarm, w.stale, w.stale_share, w.far_scan
    tree, rows, cols, acc, sector = w.tree, w.rows, w.cols, w.acc, w.sector
    cycle, deposit_left, printed, report_fail_p = w.cycle, w.deposit_left, w.printed, w.report_fail_p
    maps, net_tree, net_rows, net_cols = w.maps, w.net_tree, w.net_rows, w.net_cols
    cell_id, visits, seen, network, visit_log = w.cell_id, w.visits, w.seen, w.network, w.visit_log
    m, n = accessible.shape
    needs_global = view != 0
    keeps_map = visits_nodes or needs_global
    id_cap = maps.shape[1]
    id_cell = np.empty(id_cap, dtype=np.int64)
    n_ids = 0
    if w.cells_as_ids:  # every cell's id is its index (sim.batch.DENSE_MAP_CELLS)
        for c in range(m * n):
            cell_id[c] = c
            id_cell[c] = c
        n_ids = id_cap
    totals = np.zeros(n_robots, dtype=maps.dtype)
    trace_cap = steps + 1 if keeps_map else 1
    trace = np.empty((n_robots, trace_cap), dtype=np.int32)  # cell ids since the last sync
    trace_len = np.zeros(n_robots, dtype=np.int64)
    log = np.empty(n_robots * trace_cap, dtype=np.int32)  # every upload, in order
    log_val = np.ones(n_robots * trace_cap if printed else 1, dtype=maps.dtype)
    log_len = 0
    synced = np.zeros(n_robots, dtype=np.int64)  # how much of the log each robot's map holds
    # The network map over the ids, for downloads: where ids are cells, the map itself.
    net_ids = network if w.cells_as_ids else np.zeros(id_cap, dtype=maps.dtype)
    # Per cell id the log position of its last upload (-1: none): eq. 32's c_others at a
    # report are the cells whose last upload is past the robot's sync.
    cid_last = np.full(id_cap, -1, dtype=np.int32)
    own_mark = np.zeros(id_cap, dtype=np.int64)
    stamp = 0
    # For a far view the cells of the robots' deposits since their sync (with far_scan, also
    # those of the uploads): a robot's trees hold its map at its sync plus the first
    # ``in_tree[r]`` of those deposits, and a far view first adds the rest, so a deposit
    # costs two stores and reaches the trees only if a far view comes before the exchange's
    # copy. With far_scan a far view counts them by a scan instead (:func:`_scan_sums`).
    # (Counting a robot's own last deposits by a scan too, up to 256 of them before they went
    # into its trees, was slower where measured: f_global at 50 robots, 200 x 200,
    # t_back 250, 62.0 ms a world against 48.6 without.)
    log_cap = trace_cap if far_scan else 1
    log_row = np.empty(n_robots * log_cap, dtype=np.int32)
    log_col = np.empty(n_robots * log_cap, dtype=np.int32)
    own_cap = trace_cap if needs_global else 1
    trace_row = np.empty((n_robots, own_cap), dtype=np.int32)
    trace_col = np.empty((n_robots, own_cap), dtype=np.int32)
    in_tree = np.zeros(n_robots, dtype=np.int64)
    # A downloaded cell costs about log m * log n / 4 scattered tree updates, a copy of the
    # network's trees about (m + 1)(n + 1) / 8 (a memcpy, and its pages): the exchange takes
    # the cheaper (past about 300 cells at 200 x 200, 16,000 at 2000 x 2000).
    copy_after = (m + 1) * (n + 1) // (2 * (int(np.log2(m + 1)) + 1) * (int(np.log2(n + 1)) + 1))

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
    # robot, so the world is exactly that of the robots stepped in turn; but a robot's map and
    # trees now stay in the caches over its whole run between two reports, where stepping
    # every robot in turn swept all the robots' maps through them at every step.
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
                # A law that keeps no map has no cell ids: its P_local is all 0.
                far, needs_sums = near_views(view, ints, floats, r, i, j, accessible, cell_id,
                                             maps, nodes, open_water, dist, label, sector, r,
                                             p_local, p_global)
                if needs_sums and far_scan:
                    _scan_sums(net_tree, net_rows, net_cols, log_row, log_col, synced[r],
                               log_len, trace_row[r], trace_col[r], 0, trace_len[r],
                               totals[r], i, j, p_global)
                elif needs_sums:
                    _deposits_into_trees(tree[r], rows[r], cols[r], trace_row[r],
                                         trace_col[r], in_tree[r], trace_len[r])
                    in_tree[r] = trace_len[r]
                    global_sums(tree[r], rows[r], cols[r], totals[r], i, j, p_global)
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
                                                        synced[r], own_mark, stamp)
                reported(ints, floats, r, ok, dynamic, overlap, own, delta_t)
                if ok and swarm:
                    stamp += 1
                    gain = swarm_gain(_new_cells(trace[r], trace_len[r], id_cell, network,
                                                 own_mark, stamp), trace_len[r])
                    hist_t_back[hist_len], hist_gain[hist_len] = floats[r, T_BACK], gain
                    hist_len += 1
                    swarm_reported(floats, r, hist_t_back, hist_gain, hist_len, n_robots, gain,
                                   delta_t)
                if ok and stale:  # P_PREV: the network's covered cells at the last sync
                    stamp += 1
                    net_covered += _new_cells(trace[r], trace_len[r], id_cell, network,
                                              own_mark, stamp)
                    stale_reported(floats, r, net_covered, trace_len[r], aoi_cells, stale_share,
                                   delta_t, t)
                if ok:
                    log_len = _exchange(r, maps, totals, trace, trace_len, log, log_val,
                                        cid_last, log_len, synced, net_ids, w.cells_as_ids, n_ids,
                                        id_cell, network, needs_global, printed, copy_after,
                                        far_scan, log_row, log_col, trace_row, trace_col,
                                        in_tree, tree, rows, cols,
                                        net_tree, net_rows, net_cols, net_sums, n, own_mark,
                                        stamp + 1)
                    stamp += 1

            # Deposit (eq. 19-20) at the cell entered by this step's move (or left by it).
            pos_i[r], pos_j[r] = ni, nj
            if keeps_map:
                di, dj = (i, j) if deposit_left else (ni, nj)
                c = di * n + dj
                cid = c if w.cells_as_ids else cell_id[c]
                if cid < 0:
                    cid = n_ids
                    cell_id[c] = cid
                    id_cell[cid] = c
                    n_ids += 1
                maps[r, cid] += 1
                trace[r, trace_len[r]] = cid
                if needs_global:
                    trace_row[r, trace_len[r]], trace_col[r, trace_len[r]] = di, dj
                trace_len[r] += 1
            if needs_global:
                totals[r] += 1
            entered[t * n_robots + r] = ni * n + nj
            t += 1
        next_t[r] = t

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
    for x in range(n_ids):  # the caller's cell_id is all -1 again
        cell_id[id_cell[x]] = -1
    counts = np.array([n_covered, seen_sum - n_covered, least_seen - 1, n_robots * steps,
                       sq_sum, most, last_sums], dtype=np.int64)
    return ints[:, REPORTS].copy(), floats[:, T_BACK].copy(), counts, net_sums, covered[:n_covered]


@kernel_no_alloc
def _new_cells(trace, trace_len, id_cell, network, mark, stamp):
    """How many distinct cells of ``trace[:trace_len]`` the network map has no pheromone in."""
    new = 0
    for x in range(trace_len):
        cid = trace[x]
        if mark[cid] != stamp:
            mark[cid] = stamp
            if network[id_cell[cid]] == 0:
                new += 1
    return new


@kernel_no_alloc
def _scan_sums(tree, rows, cols, log_row, log_col, since, log_len, own_row, own_col, own_lo,
               own_len, total, i, j, out):
    """Algorithm 3, step 2's numerators (:func:`pheromone.views.sums_from_prefixes`) into
    ``out`` from Fenwick trees corrected by two scans: each prefix sum at (i, j) is the
    trees', less the uploads ``log_row/col[since:log_len]``, plus the robot's own deposits
    ``own_row/col[own_lo:own_len]``: a robot that keeps no trees (``far_scan``) reads the
    network's, less the others' uploads since its sync, plus its deposits since. Exact
    integer counts, as up-to-date trees would hold them: the same means, bit for bit."""
    q11, q10, q01, q00 = fen_quad(tree, i, j)
    r1, r0 = fen_band_pair(rows, i)
    c1, c0 = fen_band_pair(cols, j)
    a11, a10, a01, a00, ar1, ar0, ac1, ac0 = _count_prefixes(own_row, own_col, own_lo, own_len,
                                                             i, j)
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


@kernel
def _exchange(r, maps, totals, trace, trace_len, log, log_val, cid_last, log_len, synced,
              net_ids, cells_as_ids, n_ids, id_cell, network, needs_global, printed, copy_after,
              far_scan, log_row, log_col, trace_row, trace_col, in_tree, tree, rows, cols,
              net_tree, net_rows, net_cols, net_sums, n, own_mark, stamp):
    """Robot ``r``'s acknowledged exchange in the simulator's log: append its upload (the
    trace's deposits; as printed, its whole value at each cell of its trace, once), apply it
    to the network map, its history in the log, its running sums and Fenwick trees (for a
    far view), download the uploads since its last sync and mark its map synced: its map is
    now the network's (``net_ids``, the network map over the ``n_ids`` cell ids; ``network``
    itself where ``cells_as_ids``), copied, or updated with the download where that is
    cheaper; so are its trees (unless ``far_scan``). Returns the new log length."""
    since = synced[r]
    start = log_len
    if printed:  # P_net' = P_net + P_r .* M_trace: P_r at each traced cell, once
        for x in range(trace_len[r]):
            cid = trace[r, x]
            if own_mark[cid] != stamp:
                own_mark[cid] = stamp
                log[log_len] = cid
                log_val[log_len] = maps[r, cid]
                log_len += 1
    else:
        for x in range(trace_len[r]):
            log[log_len] = trace[r, x]
            log_len += 1
    # The upload into the network map, its running sums and trees, written out: a call per
    # cell with arrays costs numba four atomic reference counts (a tenth of an f_local world).
    for x in range(start, log_len):
        cid = log[x]
        v = log_val[x] if printed else 1
        c = cid
        if not cells_as_ids:  # else net_ids is network and c the id
            net_ids[cid] += v
            c = id_cell[cid]
        old = network[c]
        network[c] = old + v
        net_sums[0] += v
        net_sums[1] += 2.0 * old * v + v * v
        if needs_global:
            fen_add(net_tree, net_rows, net_cols, c // n, c % n, v)
        cid_last[cid] = x
        if far_scan:
            log_row[x], log_col[x] = c // n, c % n
    # P_r = P_net: as printed, its own deposits out and everything since its sync in; else
    # the others' uploads since its sync in. A copy of the ids streams where the download
    # scatters: past a 32nd of the ids in updates, the copy is cheaper (an eighth before the
    # copy was a plain loop; measured side by side, 32 against 8, three runs each: f_local
    # 50 robots, 200 x 200, t_back 250, 25.4 against 26.5 ms a world; 20 robots, 2000 x 2000,
    # dynamic, 7.6 against 9.0 ms).
    if printed:
        totals[r] = net_sums[0]
    else:
        totals[r] += start - since
    if (trace_len[r] + log_len - since if printed else start - since) * 32 > n_ids:
        _copy_into(maps[r], net_ids, n_ids)
    elif printed:
        for x in range(trace_len[r]):
            maps[r, trace[r, x]] -= 1
        for x in range(since, log_len):
            maps[r, log[x]] += log_val[x]
    else:
        for x in range(since, start):
            maps[r, log[x]] += 1
    if needs_global and not far_scan:  # its trees lack the uploads since its sync and its
        # deposits past in_tree[r]
        if printed or start - since + trace_len[r] - in_tree[r] > copy_after:
            _copy_rows_into(tree[r], net_tree)
            _copy_into(rows[r], net_rows, net_rows.size)
            _copy_into(cols[r], net_cols, net_cols.size)
        else:
            own_tree, own_rows, own_cols = tree[r], rows[r], cols[r]  # one view each
            for x in range(since, start):
                c = log[x] if cells_as_ids else id_cell[log[x]]
                fen_add(own_tree, own_rows, own_cols, c // n, c % n, 1)
            _deposits_into_trees(own_tree, own_rows, own_cols, trace_row[r], trace_col[r],
                                 in_tree[r], trace_len[r])
        in_tree[r] = 0
    synced[r] = log_len
    trace_len[r] = 0
    return log_len


@kernel_no_alloc
def _deposits_into_trees(tree, rows, cols, row, col, lo, hi):
    """One robot's deposits at cells ``(row[x], col[x])``, ``lo <= x < hi``, into its trees:
    in one call (a view or a call with arrays per deposit costs numba atomic reference
    counts)."""
    for x in range(lo, hi):
        fen_add(tree, rows, cols, row[x], col[x], 1)


@kernel_no_alloc
def _copy_into(dst, src, count):
    """``dst[:count] = src[:count]`` as a plain loop: numba compiles the slice assignment
    element by element with broadcast index checks, this one streams (measured: the copies at
    reports were 17 % of an f_local world's time and 31 % of an f_global one's)."""
    for x in range(count):
        dst[x] = src[x]


@kernel_no_alloc
def _copy_rows_into(dst, src):
    """``dst[:, :] = src`` for two 2-D arrays of one shape, as :func:`_copy_into`."""
    for a in range(src.shape[0]):
        for b in range(src.shape[1]):
            dst[a, b] = src[a, b]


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
