"""The robot's pheromone map and the paper's finite state machine (Figure 4, Table 1), pure:
no I/O, no clock; randomness from the generator passed in.

One step is one waypoint reached. Per step, exactly as the batch simulator (DESIGN.md,
"Simulation semantics" 4-7, ``sim.kernel``): SEARCH for t_back steps choosing each cell with
the law (eq. 23-24, Algorithms 3-4); then VISIT, one 8-connected step per step toward the
nearest node; there, REPORT for one step (the exchange); then SEARCH again. A deposit
(eq. 19-20) follows every step. The decision kernels are the core's: ``choose``,
``global_means`` on the map's Fenwick trees, ``evolve_one`` (eq. 33).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pheromone.fenwick import Fenwick2D
from pheromone.grid import Grid
from pheromone.laws import LAWS, choose, global_means
from pheromone.motion import nearest_node, step_toward
from pheromone.tback import TBackParams, evolve_one, p_back

SEARCH, VISIT, REPORT = "search", "visit", "report"


@dataclass(frozen=True)
class Plan:
    """The next step: the FSM state that chose it, the cell to go to, and for SEARCH the law's
    inputs and choice (for the DecisionRecord)."""

    state: str
    cell: tuple[int, int]
    node: int | None = None
    p_local: np.ndarray | None = None
    p_global: np.ndarray | None = None
    chosen: int | None = None


@dataclass(frozen=True)
class TBackUpdate:
    p_back: float
    k: int
    t_back: float


class Brain:
    """Map ``P_i``, its Fenwick trees (for f_global), the trace since the last sync and the
    FSM counters of one robot."""

    def __init__(self, grid: Grid, node_cells: np.ndarray, law: str, t_back: float | str,
                 params: TBackParams, deposit_k: float, rng: np.random.Generator) -> None:
        self.grid = grid
        self.m, self.n = grid.shape
        self.nodes = np.asarray(node_cells, dtype=np.int64)
        self.law = LAWS[law]
        self.dynamic = t_back == "dynamic"
        self.t_back = params.t_back0 if self.dynamic else float(t_back)
        if not self.law.visits_nodes:
            self.t_back = math.inf
        self.delta_t = params.delta_t
        self.k_dir = 1.0
        self.p_prev = 0.0
        self.deposit_k = deposit_k
        self.rng = rng
        self.map = grid.initial_map()
        self.fen = Fenwick2D(1, self.m, self.n) if self.law.needs_global else None
        self.state = SEARCH
        self.count = 0
        self.target = 0
        self.trace: list[int] = []
        self.reports = 0
        self._p_global = np.full(9, np.inf)

    def plan(self, cell: tuple[int, int]) -> Plan:
        """Table 1's transitions at the start of a step, then the step's target cell."""
        i, j = cell
        u = self.rng.random()  # one variate per step whatever the state, as the simulator
        if self.state == SEARCH and self.count >= self.t_back:
            self.state = VISIT
            self.target = int(nearest_node(i, j, self.nodes))
        if self.state == VISIT and (i, j) == tuple(self.nodes[self.target]):
            self.state = REPORT
        if self.state == REPORT:
            return Plan(REPORT, cell, node=self.target)
        if self.state == VISIT:
            ti, tj = (int(x) for x in self.nodes[self.target])
            return Plan(VISIT, step_toward(i, j, ti, tj, self.grid.accessible), node=self.target)
        p_local = self._local(i, j)
        p_global = None
        if self.fen is not None and not (p_local == 0.0).any():
            p_global = self._p_global
            global_means(self.fen.tree[0], self.fen.rows[0], self.fen.cols[0],
                         self.fen.total[0], i, j, p_local, p_global)
            p_global = p_global.copy()
        k = int(choose(self.law.code, p_local, self._p_global if p_global is None else p_global, u))
        self.count += 1
        return Plan(SEARCH, (i + k // 3 - 1, j + k % 3 - 1), p_local=p_local, p_global=p_global,
                    chosen=k)

    def _local(self, i: int, j: int) -> np.ndarray:
        """``P_local`` (eq. 36) flattened row-major; the map's +inf border bounds it."""
        return self.map[i - 1:i + 2, j - 1:j + 2].reshape(9).copy()

    def deposit(self, cell: tuple[int, int]) -> int:
        """Eq. 19-20: ``k`` at the robot's cell, in its map and trace; returns the flat cell."""
        i, j = cell
        self.map[i, j] += self.deposit_k
        if self.fen is not None:
            self.fen.add(0, i, j, self.deposit_k)
        flat = i * self.n + j
        self.trace.append(flat)
        return flat

    def downloaded(self, cells: np.ndarray, values: np.ndarray | None, full: np.ndarray | None
                   ) -> None:
        """Add what others uploaded (``values`` at ``cells``), or take a whole map ``full``."""
        if full is not None:
            self.map = full
            if self.fen is not None:
                self.fen.reset(0, np.where(np.isfinite(full), full, 0.0))
            return
        np.add.at(self.map.ravel(), cells, values)
        if self.fen is not None:
            if cells.size > self.m * self.n // 64:
                self.fen.reset(0, np.where(np.isfinite(self.map), self.map, 0.0))
            else:
                self.fen.add(np.zeros_like(cells), cells // self.n, cells % self.n, values)

    def reported(self, others_cells: np.ndarray) -> TBackUpdate | None:
        """After an acknowledged exchange: eq. 31-33 if t_back is dynamic (``others_cells``:
        where others' uploads arrived since the last sync); the trace restarts."""
        update = None
        if self.dynamic:
            p_now = p_back(np.asarray(self.trace, dtype=np.int64), others_cells)
            self.t_back, self.k_dir = evolve_one(self.t_back, self.k_dir, self.p_prev, p_now,
                                                 self.delta_t)
            self.p_prev = p_now
            update = TBackUpdate(p_now, int(self.k_dir), float(self.t_back))
        self.trace = []
        self.reports += 1
        self._search_again()
        return update

    def report_failed(self) -> None:
        """No exchange this visit: search again; the trace and the deltas wait for the next."""
        self._search_again()

    def _search_again(self) -> None:
        self.state = SEARCH
        self.count = 0
