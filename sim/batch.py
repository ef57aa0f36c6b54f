"""The batch simulator: settings of Section 6.1, worlds, results, seeds.

Semantics are exactly docs/SPEC.md "Simulation semantics (normative)", stepped by the compiled
kernel :func:`sim.kernel.run_world` through the same core kernels the robot agent calls
(``pheromone.laws.choose`` and ``pheromone.views.global_means`` for decisions and Algorithm 3,
``pheromone.fenwick`` for prefix sums, ``pheromone.tback`` for eq. 31-33).

A *world* is one repetition of one setting: its own network map, robots and random stream,
seeded from ``(seed, setting, rep)`` by :func:`world_seed`; so a world's result depends only
on that, not on which process runs it or what else runs beside it.
"""

from __future__ import annotations

import functools
import math
import threading
import zlib
from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np

from pheromone.errors import InvalidGrid
from pheromone.grid import Grid, lattice_nodes, rectangle_grid
from pheromone.laws import LAWS, VIEW_FRONTIER, VIEW_MEANS_FINITE, VIEW_SECTOR, VIEW_STEER
from pheromone.metrics import (
    density_mse_from_sums,
    idleness_from_sums,
    mission_idleness_from_sums,
)
from pheromone.readings import reading
from pheromone.tback import ADAPTIVE, STALE_SHARE, AdaptiveKind
from pheromone.views import NO_SECTORS, accessible_prefix, sector_table
from pheromone.waterpaths import WaterPaths, water_paths
from sim.kernel import run_world
from sim.world_args import WorldArgs


@dataclass(frozen=True, kw_only=True)
class Setting:
    """One point of a sweep: ``(number, t_back, behaviour_law)`` of Section 6.1, and the world.

    :param t_back: re-visit time in steps, ``math.inf`` to never visit, ``"dynamic"`` for
        the evolution scheme of eq. 31-33, ``"swarm"`` for the swarm-level scheme of
        ``pheromone.tback.evolve_swarm``, or ``"stale"`` for the search until the map is
        stale, ``pheromone.tback.stale_t_back`` (ignored by ``law="random"``, which never
        visits).
    """

    law: str
    robots: int
    t_back: float | AdaptiveKind
    width: int = 200
    height: int = 200
    nodes: int = 16
    steps: int = 2000
    t_back0: float = 50.0
    delta_t: float = 50.0
    reading: str = "normative"
    """A named reading of :mod:`pheromone.readings` (``normative``, ``matlab``, ...)."""
    stale_share: float = STALE_SHARE
    """p* of ``t_back = "stale"`` (``pheromone.tback.stale_t_back``); 0 leaves the map out:
    the robots meet on the lattice after the least search, Delta_t."""

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise InvalidGrid("law", self.law, f"must be one of {sorted(LAWS)}")
        for name in ("robots", "width", "height", "steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InvalidGrid(name, v, "must be a positive whole number")
        if self.t_back not in ADAPTIVE and not (isinstance(self.t_back, int | float)
                                                and self.t_back > 0):
            raise InvalidGrid("t_back", self.t_back,
                              "must be a positive number of steps, inf, 'dynamic', 'swarm' "
                              "or 'stale'")
        if not (isinstance(self.stale_share, int | float) and 0 <= self.stale_share <= 1):
            raise InvalidGrid("stale_share", self.stale_share, "must be a share in [0, 1]")
        for name in ("t_back0", "delta_t"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise InvalidGrid(name, v, "must be a positive number of steps")
        lattice_nodes(self.width, self.height, self.nodes)  # validates the node count
        reading(self.reading)  # validates the reading's name

    @property
    def label(self) -> str:
        tb = "random" if self.law == "random" else _t_back_label(self.t_back)
        extra = "" if self.reading == "normative" else f"/{self.reading}"
        return f"{self.law}/N={self.robots}/t_back={tb}{extra}"

    def key(self) -> str:
        """Stable text identity of the setting, for seeding and file rows; a field added
        later appears only when it differs from its default, so seeds stay."""
        key = (
            f"{self.law}|{self.robots}|{_t_back_label(self.t_back)}|{self.width}x{self.height}|"
            f"K={self.nodes}|T={self.steps}|{self.t_back0:g}|{self.delta_t:g}"
        )
        if self.reading != "normative":
            key += f"|reading={self.reading}"
        if self.stale_share != STALE_SHARE:
            key += f"|stale_share={self.stale_share:g}"
        return key

    def world(self) -> World:
        return rectangle_world(self.width, self.height, self.nodes)


@functools.lru_cache(maxsize=8)
def rectangle_world(width: int, height: int, nodes: int) -> World:
    """The settings' world: a W x H rectangle (Algorithm 1), K lattice nodes, the start at the
    centre. Built once per process and shared (a world is read-only): Algorithm 1 through
    shapely costs about 5 ms at 200 x 200, a tenth of a sweep's CPU time when each of its
    1,050 worlds built its own."""
    return World(
        grid=rectangle_grid(width, height),
        node_cells=lattice_nodes(width, height, nodes),
        start=(width // 2 + 1, height // 2 + 1),
        interior=width * height,  # rectangle_grid's interior is W x H
    )


def _t_back_label(t_back: float | str) -> str:
    if t_back in ADAPTIVE:
        return str(t_back)
    return "inf" if math.isinf(float(t_back)) else f"{float(t_back):g}"


@dataclass(frozen=True, eq=False)
class World:
    """Where a batch runs: the grid, the node cells ``(K, 2)`` and the start cell."""

    grid: Grid
    node_cells: np.ndarray
    start: tuple[int, int]
    interior: int | None = None
    """The AOI's cell count where the builder knows it (W x H for a rectangle), else None."""
    nodes_water: WaterPaths | None = field(default=None, repr=False)
    """The nodes' water field where the builder has it (``MissionConfig.water``), else None."""

    @cached_property
    def interior_cells(self) -> int:
        """The AOI's cells: known, or counted once per world (at 2000 x 2000 a count of 4 M
        cells costs as much as 10,000 robot-steps)."""
        return self.grid.interior_cells if self.interior is None else self.interior

    @cached_property
    def accessible_prefix(self) -> np.ndarray:
        return accessible_prefix(self.grid.accessible)

    @cached_property
    def water(self) -> WaterPaths:
        """The nodes' water field (``pheromone.waterpaths``), built once per world (or given);
        none on a rectangle."""
        return self.nodes_water or water_paths(self.grid.accessible, self.node_cells)

    def __post_init__(self) -> None:
        if not self.grid.accessible[self.start]:
            raise InvalidGrid("start", self.start, "outside the area of interest")
        for c in self.node_cells:
            if not self.grid.accessible[tuple(c)]:
                raise InvalidGrid("nodes", tuple(int(x) for x in c), "outside the area of interest")
        if not self.water.reachable(*self.start, self.grid.accessible):
            raise InvalidGrid("start", self.start, "no node is reachable from it by water")


@functools.lru_cache(maxsize=16)
def world_sectors(world: World, robots: int) -> np.ndarray:
    """The sector table of ``sector`` (``pheromone.views.sector_table``) for a fleet of
    ``robots`` starting at the world's start: built once per (world, fleet size) and shared,
    as the rectangle world is (a sort of the AOI's cells, about 10 ms at 200 x 200: a world
    must not pay O(cells) for it)."""
    table = sector_table(world.grid.accessible, world.start, robots)
    table.setflags(write=False)
    return table


@dataclass(frozen=True)
class RunResult:
    """The outcome of one world after its last step."""

    setting: Setting
    rep: int
    seed: int
    coverage: float
    mse: float
    """Density MSE of the ground-truth deposits (every robot's, uploaded or not)."""
    mse_network: float
    """Density MSE of the network map (what reached the nodes); NaN if nothing did."""
    idle_mean: float
    idle_max: float
    visits_mean: float
    visits_max: float
    reports: int
    t_back_final_mean: float
    idle_mission: float = math.nan
    """The mean idleness averaged over every step of the mission
    (``pheromone.metrics.mission_idleness_from_sums``); NaN in a log written without it."""
    visits: np.ndarray | None = field(default=None, repr=False, compare=False)
    network: np.ndarray | None = field(default=None, repr=False, compare=False)

    def row(self) -> dict:
        """A flat dict for CSV/JSON (no arrays)."""
        d = {k: v for k, v in asdict(self).items() if k not in ("setting", "visits", "network")}
        s = self.setting
        return {
            "law": s.law, "robots": s.robots, "t_back": _t_back_label(s.t_back),
            "width": s.width, "height": s.height, "nodes": s.nodes, "steps": s.steps,
            "reading": s.reading, **d,
        }


def world_seed(seed: int, setting_key: str, rep: int) -> int:
    """The seed of one world, a stable function of the sweep seed, the setting and the rep."""
    ss = np.random.SeedSequence([seed, zlib.crc32(setting_key.encode()), rep])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> 1)


def simulate(setting: Setting, reps: int = 1, seed: int = 0, keep_maps: bool = False,
             deposit_k: float = 1.0, world: World | None = None) -> list[RunResult]:
    """Run ``reps`` repetitions of one setting (on ``world``, default the setting's
    rectangle); results in rep order."""
    world = world or setting.world()
    return [run_one(setting, world, rep, world_seed(seed, setting.key(), rep), keep_maps, deposit_k)
            for rep in range(reps)]


class _Buffers(threading.local):
    """Per thread, the grid-sized buffers of the last world, reused by the next one of the
    same size: :func:`run_one` sets the covered cells back to 0, so no world pays for the
    grid's pages again."""

    def __init__(self) -> None:
        self.free: dict[tuple, np.ndarray] = {}

    def take(self, name: str, size: int, dtype: type) -> np.ndarray:
        buf = self.free.pop((name, size, dtype), None)
        return np.zeros(size, dtype=dtype) if buf is None else buf

    def give(self, name: str, buf: np.ndarray) -> None:
        for key in [k for k in self.free if k[0] == name]:  # one per name: sizes rarely alternate
            del self.free[key]
        self.free[(name, buf.size, buf.dtype.type)] = buf


_buffers = _Buffers()


@functools.lru_cache(maxsize=8)
def map_ids(cells: int, keeps_map: bool) -> np.ndarray:
    """The kernel's ``map_ids``, read-only, one array per grid size: ``0 .. cells - 1`` as
    int32, or all -1 for a law that keeps no map."""
    ids = np.arange(cells, dtype=np.int32) if keeps_map else np.full(cells, -1, dtype=np.int32)
    ids.flags.writeable = False
    return ids


FAR_SCAN_TREE_CELLS = 100_000
"""Past this many cells in the network's Fenwick trees (400 kB of int32, about 316 cells a
side), a far view scans (``far_scan`` of :func:`sim.kernel.run_world`): a deposit then
costs one store, where trees that follow the running robot's map take each deposit twice
(in, and out when the robot stops) at some 2 log m log n / 4 scattered nodes. Measured
(f_global, dynamic t_back, one process, medians of 3, in us of CPU per robot-step, trees
against scan): 200 cells a side about even (the paper sweep's worlds, 3 pairs), 300
0.34/0.27, 632 0.33/0.26, 2000 0.43/0.35 (docs/PERFORMANCE.md, "The default sweep")."""


def kernel_args(setting: Setting, world: World, seed: int, report_fail_p: float = 0.0,
                grid_buffers: tuple | None = None, visit_log: np.ndarray | None = None
                ) -> WorldArgs:
    """The arguments of :func:`sim.kernel.run_world` for one world. Every grid-sized buffer
    is numpy's zeros (calloc: pages no robot touches are never written), or the given
    ``(visits, seen, network, last_upload, marks)`` (all 0). ``report_fail_p``: the chance an
    exchange fails; ``visit_log``: ``steps * robots`` int32 to receive the cell each robot
    entered at each step."""
    rd = reading(setting.reading)
    law = LAWS[setting.law].read_as(rd.matlab_ties, rd.finite_corners)
    dynamic = setting.t_back == "dynamic"
    swarm = setting.t_back == "swarm"
    stale = setting.t_back == "stale"
    m, n = world.grid.shape
    net_trees = (m + 1, n + 1) if law.needs_global else (1, 1)
    far_scan = (law.needs_global and not rd.printed and setting.t_back != math.inf
                and (m + 1) * (n + 1) > FAR_SCAN_TREE_CELLS)
    dtype = np.float64 if rd.printed else np.int32
    acc = (world.accessible_prefix
           if law.view in (VIEW_MEANS_FINITE, VIEW_FRONTIER, VIEW_STEER, VIEW_SECTOR)
           else np.zeros((1, 1), dtype=np.int64))
    sectors = world_sectors(world, setting.robots) if law.view == VIEW_SECTOR else NO_SECTORS
    open_water, dist, label = world.water.kernel_args()
    visits, seen, network, last_upload, marks = grid_buffers or (
        np.zeros(m * n, dtype=np.int32), np.zeros(m * n, dtype=np.int32),
        np.zeros(m * n, dtype=dtype), np.zeros(m * n, dtype=np.int32),
        np.zeros(m * n, dtype=np.int32))
    return WorldArgs(
        accessible=world.grid.accessible, nodes=world.node_cells, open_water=open_water,
        dist=dist, label=label, start_i=world.start[0], start_j=world.start[1],
        law=law.code, far_view=law.view, visits_nodes=law.visits_nodes, n_robots=setting.robots,
        steps=setting.steps,
        t_back_fixed=np.inf if dynamic or swarm or stale else float(setting.t_back),
        dynamic=dynamic, t_back0=float(setting.t_back0), delta_t=float(setting.delta_t),
        rng=np.random.default_rng(seed),
        acc=acc, sector=sectors, cycle=rd.cycle, deposit_left=rd.deposit_left,
        printed=rd.printed, report_fail_p=float(report_fail_p),
        net_tree=np.zeros(net_trees, dtype=dtype), net_rows=np.zeros(net_trees[0], dtype=dtype),
        net_cols=np.zeros(net_trees[1], dtype=dtype),
        map_ids=map_ids(m * n, law.visits_nodes or law.needs_global), visits=visits, seen=seen,
        network=network, last_upload=last_upload, marks=marks, swarm=swarm, far_scan=far_scan,
        visit_log=np.zeros(0, dtype=np.int32) if visit_log is None else visit_log,
        stale=stale, stale_share=float(setting.stale_share),
    )


def run_one(setting: Setting, world: World, rep: int, seed: int, keep_maps: bool = False,
            deposit_k: float = 1.0, report_fail_p: float = 0.0) -> RunResult:
    """One world of ``setting`` seeded with ``seed`` (see :func:`world_seed`). The metrics
    come from the kernel's running counts (pheromone.metrics' closed forms), so no step
    here is O(cells)."""
    m, n = world.grid.shape
    printed = reading(setting.reading).printed
    names = ("visits", "seen", "network", "last_upload", "marks")
    kinds = (np.int32, np.int32, np.float64 if printed else np.int32, np.int32, np.int32)
    bufs = tuple(_buffers.take(name, m * n, dt) for name, dt in zip(names, kinds, strict=True))
    reports, t_back, counts, net_sums, covered = run_world(
        kernel_args(setting, world, seed, report_fail_p, bufs))
    visits, seen, network = bufs[:3]
    maps = (visits.reshape(m, n) * deposit_k, network.reshape(m, n) * deposit_k) if keep_maps else None
    for buf in bufs:
        buf[covered] = 0  # every cell the world wrote
    for name, buf in zip(names, bufs, strict=True):  # not on an exception: left as they were
        _buffers.give(name, buf)
    covered, last_sum, last_least, total, sum_sq, most, last_sums = (int(x) for x in counts)
    cells = world.interior_cells
    idle_mean, idle_max = idleness_from_sums(covered, last_sum, last_least, cells, setting.steps)
    return RunResult(
        setting=setting,
        rep=rep,
        seed=seed,
        coverage=covered / cells,
        mse=density_mse_from_sums(total, sum_sq, cells),
        mse_network=density_mse_from_sums(float(net_sums[0]), float(net_sums[1]), cells),
        idle_mean=idle_mean,
        idle_max=idle_max,
        visits_mean=total / cells,
        visits_max=float(most),
        reports=int(reports.sum()),
        t_back_final_mean=float(np.mean(t_back)),
        idle_mission=mission_idleness_from_sums(last_sums, cells, setting.steps),
        visits=maps[0] if maps else None,
        network=maps[1] if maps else None,
    )
