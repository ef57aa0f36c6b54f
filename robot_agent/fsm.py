"""The robot's pheromone map around the paper's finite state machine (Figure 4, Table 1), pure:
no I/O, no clock; randomness from the generator passed in.

One step is one waypoint reached. The FSM is the batch simulator's, the same compiled
functions (:mod:`pheromone.fsm`: ``plan_step`` for Table 1's transitions, ``P_local``, the
far view and the law's choice; ``count_overlap`` and ``reported`` for the exchange's end and
eq. 31-33; ``swarm_reported`` for swarm t_back, on the window of the swarm's history its
node returned; ``stale_reported`` for stale t_back, on its map after the download): this
class only keeps the robot's dense map, its Fenwick trees, its trace since the last sync, and
turns int states into the labels its records carry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pheromone import fsm
from pheromone.fenwick import Fenwick2D
from pheromone.grid import Grid
from pheromone.laws import LAWS, VIEW_SECTOR
from pheromone.readings import reading as named_reading
from pheromone.tback import TBackParams, swarm_window
from pheromone.views import NO_SECTORS, accessible_prefix, sector_table
from pheromone.waterpaths import WaterPaths, water_paths
from protocol.messages import SwarmWindow

SEARCH, VISIT, REPORT = (s.label for s in fsm.State)
"""The FSM's states by the labels its records carry (``pheromone.fsm.State``)."""


@dataclass(frozen=True)
class Plan:
    """The next step: the FSM state that chose it, the cell to go to, and for SEARCH the law's
    inputs and choice (for the DecisionRecord); ``u`` is the step's uniform variate (the
    simulator draws its exchange failures from it)."""

    state: str
    cell: tuple[int, int]
    node: int | None = None
    p_local: np.ndarray | None = None
    p_global: np.ndarray | None = None
    chosen: int | None = None
    u: float = 0.0


@dataclass(frozen=True)
class TBackUpdate:
    """A t_back update at a report: ``p_back`` is eq. 31's (dynamic), the report's gain
    (swarm, :func:`pheromone.tback.evolve_swarm`), or the share of the AOI the map shows free
    (stale, :func:`pheromone.tback.stale_t_back`); ``t_back_used`` the t_back it replaces."""

    p_back: float
    k: int
    t_back: float
    t_back_used: float = 0.0


class Brain:
    """Map ``P_i``, its Fenwick trees (for a far view), the trace since the last sync and the
    FSM row of one robot.

    :param reading: a named reading (:mod:`pheromone.readings`); Algorithm 2 as printed is
        the simulator's only (the field exchange carries deltas).
    :param roster: ``(r, N)``, the robot's index in the fleet's roster and its size
        (``MissionConfig.roster_place``): law ``sector`` gives it sector r of N.
    :param sector_centre: the cell the sectors' bearings are measured from (the robots'
        common start, ``MissionConfig.sector_centre_cell``); required by ``sector``.
    :param water: the nodes' water field (``MissionConfig.water``), built here if not given:
        VISIT follows its paths, so no waypoint lies across land.
    """

    def __init__(self, grid: Grid, node_cells: np.ndarray, law: str, t_back: float | str,
                 params: TBackParams, deposit_k: float, rng: np.random.Generator,
                 reading: str = "normative", roster: tuple[int, int] = (0, 1),
                 sector_centre: tuple[int, int] | None = None,
                 water: WaterPaths | None = None) -> None:
        self.grid = grid
        self.m, self.n = grid.shape
        self.nodes = np.asarray(node_cells, dtype=np.int64)
        self.water = water or water_paths(grid.accessible, self.nodes)
        self.reading = named_reading(reading)
        if self.reading.printed:
            raise ValueError(f"reading {reading!r}: Algorithm 2 as printed runs in the batch "
                             "simulator only; the field exchange carries deltas")
        self.law = LAWS[law].read_as(self.reading.matlab_ties, self.reading.finite_corners)
        self.sector = roster[0]
        if self.law.view == VIEW_SECTOR:
            if sector_centre is None:
                raise ValueError(f"law {law!r} needs the sectors' centre cell")
            self._sectors = sector_table(grid.accessible, sector_centre, roster[1])
        else:
            self._sectors = NO_SECTORS
        self.dynamic = t_back == "dynamic"
        self.swarm = t_back == "swarm"
        """t_back evolves on the swarm's history the nodes keep (the batch kernel's "swarm")."""
        self.stale = t_back == "stale"
        """t_back is the search until the map is stale (``pheromone.tback.stale_t_back``)."""
        self._ints, self._floats = fsm.new_robots(
            1, params.t_back0 if self.dynamic or self.swarm or self.stale else float(t_back),
            self.law.visits_nodes)
        self.delta_t = params.delta_t
        self.stale_share = params.stale_share
        self._aoi_cells = grid.interior_cells if self.stale else 0
        self.planned_steps = 0
        """Steps planned so far, the robot's mission step counter (the kernel's step index
        plus one): stale t_back's robots meet on its lattice."""
        self.deposit_k = deposit_k
        self.rng = rng
        self.map = grid.initial_map()
        self.fen = Fenwick2D(1, self.m, self.n)
        self.trace: list[int] = []
        self._left = (0, 0)
        size = self.m * self.n
        self._ids = np.arange(size, dtype=np.int32)  # the dense map is its own compact store
        self._cells = np.arange(size, dtype=np.int64)
        self._acc = accessible_prefix(grid.accessible)
        self._stale = np.zeros(1, dtype=np.bool_)
        self._dense = np.zeros((1, 1))
        self._own_mark = np.zeros(size, dtype=np.int64)
        self._others_mark = np.zeros(size, dtype=np.int64)
        self._stamp = 0
        self._p_local = np.empty(9)
        self._p_global = np.full(9, np.inf)

    @property
    def state(self) -> str:
        return fsm.STATE_NAMES[int(self._ints[0, fsm.STATE])]

    @property
    def count(self) -> int:
        return int(self._ints[0, fsm.COUNT])

    @property
    def t_back(self) -> float:
        return float(self._floats[0, fsm.T_BACK])

    @property
    def reports(self) -> int:
        return int(self._ints[0, fsm.REPORTS])

    def plan(self, cell: tuple[int, int]) -> Plan:
        """Table 1's transitions at the start of a step, then the step's target cell."""
        i, j = cell
        u = float(self.rng.random())  # one variate per step whatever the state, as the simulator
        self.planned_steps += 1
        self._left = (i, j)
        state, ni, nj, k, far = fsm.plan_step(
            self._ints, self._floats, 0, i, j, u, self.law.code, self.law.view,
            self.reading.cycle, self.grid.accessible, self.nodes, *self.water.kernel_args(),
            self._ids, self._cells, self._cells.size, self.map.reshape(1, -1), self.fen.tree,
            self.fen.rows, self.fen.cols, self.fen.total, self._stale, self._dense, self._acc,
            self._sectors, self.sector, self._p_local, self._p_global)
        name = fsm.STATE_NAMES[state]
        target = int(self._ints[0, fsm.TARGET])
        if state != fsm.SEARCH:
            return Plan(name, (int(ni), int(nj)), node=target, u=u)
        return Plan(name, (int(ni), int(nj)), p_local=self._p_local.copy(),
                    p_global=self._p_global.copy() if far else None, chosen=int(k), u=u)

    def steps_to_report(self, cell: tuple[int, int]) -> float:
        """A lower bound on the steps from the next one, at ``cell``, to the robot's next
        REPORT step, that step counted (inf: it never visits): what lets a stepped mission's
        runner grant the ticks before it at once (docs/SPEC.md, simulation semantics).

        A step moves one cell at most, so reaching a node takes at least ``d`` steps, the
        Chebyshev distance to the nearest one; the REPORT step follows the arrival (Table 1,
        marker (2)). A search of ``t_back`` steps that has run ``count`` of them visits after
        ``ceil(t_back - count)`` more steps, or after fewer where ``t_back`` is the whole
        cycle (:func:`pheromone.fsm.transition`), but then its search and its way to the
        node together fill them. Only a report changes ``t_back`` or the state back to
        SEARCH, so the bound holds until that report."""
        d = int(np.abs(self.nodes - np.asarray(cell)).max(axis=1).min())
        if int(self._ints[0, fsm.STATE]) != fsm.SEARCH:
            return d + 1
        if not math.isfinite(self.t_back):
            return math.inf
        return max(math.ceil(self.t_back - self.count), d) + 1

    def deposit(self, cell: tuple[int, int]) -> int:
        """Eq. 19-20: ``k`` at the robot's cell (the cell the step left, under a reading with
        ``deposit=left``), in its map and trace; returns the flat cell."""
        i, j = self._left if self.reading.deposit_left else cell
        self.map[i, j] += self.deposit_k
        self.fen.add(0, i, j, self.deposit_k)
        flat = i * self.n + j
        self.trace.append(flat)
        return flat

    def downloaded(self, cells: np.ndarray, values: np.ndarray | None, full: np.ndarray | None
                   ) -> None:
        """Add what others uploaded (``values`` at ``cells``), or take a whole map ``full``."""
        if full is not None:
            self.map = np.array(full, dtype=np.float64)  # own, contiguous: read in place above
            self.fen.reset(0, np.where(np.isfinite(self.map), self.map, 0.0))
            return
        if values is None:
            raise ValueError("a download of cells needs their values")
        np.add.at(self.map.ravel(), cells, values)
        if cells.size > self.m * self.n // 64:
            self.fen.reset(0, np.where(np.isfinite(self.map), self.map, 0.0))
        else:
            self.fen.add(np.zeros_like(cells), cells // self.n, cells % self.n, values)

    def reported(self, others_cells: np.ndarray, swarm: SwarmWindow | None = None
                 ) -> TBackUpdate | None:
        """After an acknowledged exchange: eq. 31-33 if t_back is dynamic (``others_cells``:
        where others' uploads arrived since the last sync), or :func:`evolve_swarm` on the
        node's window of the swarm's history (``swarm``: the gain of this report and the
        window; no update where the node kept no report of it), or the search until the map
        just downloaded goes stale (stale t_back); the trace restarts."""
        t_used = self.t_back
        steps = len(self.trace)
        overlap, own = 0, 0
        if self.dynamic:
            self._stamp += 1
            others = np.asarray(others_cells, dtype=np.int64)
            trace = np.asarray(self.trace, dtype=np.int64)
            overlap, own = fsm.count_overlap(trace, trace.size, others, 0, others.size,
                                             self._own_mark, self._others_mark, self._stamp)
        p_now = fsm.reported(self._ints, self._floats, 0, True, self.dynamic, overlap, own,
                             self.delta_t)
        self.trace = []
        if self.swarm and swarm is not None and swarm.gain is not None:
            t_backs, gains = swarm_window(swarm.t_backs, swarm.gains)
            fsm.swarm_reported(self._floats, 0, t_backs, gains, t_backs.size, t_backs.size,
                               float(swarm.gain), self.delta_t)
            p_now = swarm.gain
        elif self.stale:
            covered = int(np.count_nonzero(np.isfinite(self.map) & (self.map > 0)))
            fsm.stale_reported(self._floats, 0, covered, steps, self._aoi_cells,
                               self.stale_share, self.delta_t, self.planned_steps - 1)
            p_now = 1.0 - covered / self._aoi_cells
        elif not self.dynamic:
            return None
        return TBackUpdate(float(p_now), int(self._floats[0, fsm.K_DIR]), self.t_back, t_used)

    def report_failed(self) -> None:
        """No exchange this visit: search again; the trace and the deltas wait for the next."""
        fsm.reported(self._ints, self._floats, 0, False, self.dynamic, 0, 0, self.delta_t)
