"""The arguments of the batch simulator's compiled world (:func:`sim.kernel.run_world`) as
one typed struct: numba compiles a ``NamedTuple`` as a named tuple of its fields' types, so
the kernel takes one argument and every caller names each field."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class WorldArgs(NamedTuple):
    """One world of the batch simulator for :func:`sim.kernel.run_world`, built by
    :func:`sim.batch.kernel_args` (numba compiles it as a named tuple).

    Every buffer as large as the grid comes from the caller: numpy's zeros come from calloc,
    so pages no robot touches are never written, and the metrics are kept as cells are
    first visited (coverage, idleness over the covered cells with the rest in closed form,
    running sums for the MSE): a world's cost follows the cells visited, not the grid. The
    robots keep no maps of their own: the kernel turns the network map into the map of the
    robot that runs (:func:`sim.kernel.run_world`).
    """

    accessible: np.ndarray
    """``(m, n)`` bool, the AOI cells (Algorithm 1)."""
    nodes: np.ndarray
    """``(K, 2)`` node cells."""
    open_water: bool
    """The nodes' water field (``pheromone.waterpaths.WaterPaths.kernel_args``), with
    ``dist`` and ``label``."""
    dist: np.ndarray
    label: np.ndarray
    start_i: int
    start_j: int
    law: int
    """A law code of :mod:`pheromone.laws`; ``far_view`` the far view it reads (a field named
    ``view`` would read to numba as the arrays' ``view()``)."""
    far_view: int
    visits_nodes: bool
    n_robots: int
    steps: int
    t_back_fixed: float
    """Re-visit time in steps (inf: never) unless ``dynamic``, ``swarm`` or ``stale``."""
    dynamic: bool
    t_back0: float
    delta_t: float
    rng: np.random.Generator
    acc: np.ndarray
    """The AOI's prefix counts (``pheromone.views.accessible_prefix``) for the views that
    need them."""
    sector: np.ndarray
    """The fleet's sector table (``pheromone.views.sector_table``; robot r owns sector r)
    for ``sector``'s view, any 2-d int32 array otherwise."""
    cycle: bool
    """The reading's switches (:mod:`pheromone.readings`): t_back counts the whole
    re-visit cycle; ``deposit_left``: the deposit falls on the cell left, not the cell
    entered; ``printed``: Algorithm 2 as printed (``P_net + P_r .* M_trace``), not deltas."""
    deposit_left: bool
    printed: bool
    report_fail_p: float
    """Chance that an exchange fails (the report step's variate below it): the robot
    searches again and keeps its trace for the next report (0: never)."""
    net_tree: np.ndarray
    """The network map's zeroed Fenwick trees, ``(m+1, n+1)``, ``(m+1,)``, ``(n+1,)``, for a
    far view (any shape otherwise), of the map's dtype."""
    net_rows: np.ndarray
    net_cols: np.ndarray
    map_ids: np.ndarray
    """``(m n,)`` int32, the id of each cell in the map the views read (``pheromone.fsm``):
    its own index, or -1 everywhere for a law that keeps no map (its ``P_local`` then reads
    none)."""
    visits: np.ndarray
    """Zeroed ``(m n,)``, filled here as ``seen`` and ``network`` are: ground-truth deposits
    per cell, the step of each cell's last visit plus one (0 never, 1 the start cell), the
    network map (int32 deposit counts, or float64 for ``printed``, whose uploads are not
    counts)."""
    seen: np.ndarray
    network: np.ndarray
    last_upload: np.ndarray
    """Zeroed ``(m n,)`` int32, as ``marks``, written only at cells deposited on: each cell's
    last upload's position in the kernel's log plus one (0: none), and the kernel's scratch
    marks (stamps) per cell."""
    marks: np.ndarray
    swarm: bool
    """t_back evolves on the swarm's history (``pheromone.tback.evolve_swarm``), from
    ``t_back0``; the history window is the number of robots."""
    far_scan: bool
    """The network's trees hold the uploads alone (not the running robot's map): a far view
    corrects them by a count of the robot's deposits since its sync and of the uploads since
    (``sim.kernel._scan_sums``); for grids whose trees outgrow the caches, where each update
    of them would miss. Not with ``printed`` (its sums are floats)."""
    visit_log: np.ndarray
    """Empty, or ``steps * N`` int32 filled with the flat cell each robot entered at each
    step (index ``t * N + r``), for long-run metrics (idleness, detection)."""
    stale: bool
    """t_back is the search until the robot's map is stale (``pheromone.tback.stale_t_back``
    with p* = ``stale_share``), from ``t_back0``."""
    stale_share: float
