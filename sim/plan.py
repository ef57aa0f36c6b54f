"""Where to moor the communication nodes: ``swarm-sim plan``.

Given a mission file (its AOI, holes, cell size, start, law, t_back) and a fleet, place K
nodes so that the swarm covers the most:

1. **Where a node may go** (:func:`candidate_cells`): accessible cells that water connects to
   the start, outside every no-node area of the file (``no_node_areas``: a shipping lane), and
   not a fixed node's cell. Nodes the file marks ``fixed`` (a cabled node in place) stay.
2. **A geometric start** (:func:`geometric_start`): K medoids of the accessible cells by
   in-water path distance (``pheromone.waterpaths``), not straight lines: the placement that
   minimises the mean way from a cell to its nearest node, which is what every robot travels
   at each t_back.
3. **Improvement by simulation** (:func:`search`): a coordinate (pattern) search over the
   nodes' cells scored by the batch simulator's mean coverage (or, where every placement
   covers the whole AOI, mean idleness: :data:`OBJECTIVES`) over ``reps`` worlds with common
   random numbers (every candidate placement runs the same seeds, so the differences between
   two placements carry far less noise than their coverages). Each round moves one node at a
   time to the best of its 8 neighbours at the current step length, if that beats the
   placement; a round that moves no node halves the step. Why this method: the objective is a
   noisy simulation with no gradient, the moves are few and evaluated together (8 placements x
   reps worlds, spread over cores or a Dask cluster), the search never accepts a placement its
   own sample rates lower, and projecting each move onto the nearest allowed cell keeps every
   constraint by construction.
4. **Held-out evaluation** (:func:`evaluate_plan`): the file's nodes, the geometric start and
   the planned nodes, each on seeds the search did not use, with the mean and standard error
   of coverage, MSE and idleness and of the paired differences to the file's nodes.

The pure parts take arrays and return arrays; the worlds run through :mod:`sim.batch`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from pheromone.waterpaths import ORTH, UNREACHABLE, water_field
from sim.batch import RunResult, Setting, World, run_one, world_seed

if TYPE_CHECKING:
    from distributed import Client

HELD_OUT_SEED_OFFSET = 1_000_003
"""The held-out evaluation runs on sweep seed ``seed + HELD_OUT_SEED_OFFSET``: worlds seeded
from another SeedSequence than any world of the search."""
VALIDATION_SEED_OFFSET = 2_000_003
"""The plan is chosen, between the search's result and the start the search did not take,
on sweep seed ``seed + VALIDATION_SEED_OFFSET``: worlds neither the search nor the held-out
report runs (:func:`select`)."""


# -- where a node may go, and the geometric start --------------------------------------------

def water_distance(accessible: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """``(m, n)`` float: each cell's length of the shortest path over water to the nearest of
    ``sources`` (``(S, 2)`` cells), in cells (``pheromone.waterpaths.water_field``); inf where
    none is reachable."""
    dist, _ = water_field(accessible, np.asarray(sources, dtype=np.int64).reshape(-1, 2))
    out = dist.astype(np.float64) / ORTH
    out[dist == UNREACHABLE] = np.inf
    return out.reshape(accessible.shape)


def candidate_cells(accessible: np.ndarray, start: tuple[int, int], forbidden: np.ndarray,
                    fixed: np.ndarray) -> np.ndarray:
    """``(m, n)`` bool: the cells where a planned node may go (see the module docstring)."""
    reach = np.isfinite(water_distance(accessible, np.array([start])))
    allowed = accessible & reach & ~forbidden
    for c in fixed:
        allowed[c[0], c[1]] = False
    return allowed


def _nearest_allowed(allowed_cells: np.ndarray, i: float, j: float) -> tuple[int, int]:
    """The allowed cell nearest (i, j) in Euclidean distance (ties: the first in row order)."""
    d2 = (allowed_cells[:, 0] - i) ** 2 + (allowed_cells[:, 1] - j) ** 2
    c = allowed_cells[int(np.argmin(d2))]
    return int(c[0]), int(c[1])


MEDOID_CELLS = 4_000
"""Past this many AOI cells the geometric start is computed on a coarser grid (blocks of f x f
cells, f the least that brings the count under this): each medoid round builds a water field
per candidate cell, and the start is refined by the search anyway."""


def coarse_start(accessible: np.ndarray, allowed: np.ndarray, k: int,
                 fixed: np.ndarray | None = None) -> np.ndarray:
    """:func:`geometric_start` on a grid coarsened to at most :data:`MEDOID_CELLS` AOI cells
    (a block is water where at least half its cells are; the fixed nodes' blocks always),
    each medoid mapped back to the allowed cell nearest its block's centre; the fixed nodes
    first and unchanged. The grid itself where it is small enough."""
    fixed = np.zeros((0, 2), dtype=np.int64) if fixed is None else np.asarray(fixed, dtype=np.int64)
    f = max(1, math.ceil(math.sqrt(accessible.sum() / MEDOID_CELLS)))
    if f == 1:
        return geometric_start(accessible, allowed, k, fixed)
    m, n = accessible.shape
    cm, cn = -(-m // f), -(-n // f)

    def blocks(a: np.ndarray) -> np.ndarray:
        padded = np.zeros((cm * f, cn * f), dtype=np.float64)
        padded[:m, :n] = a
        return padded.reshape(cm, f, cn, f).mean(axis=(1, 3))

    acc = np.zeros((cm + 2, cn + 2), dtype=bool)  # a border of land, as Algorithm 1's
    acc[1:-1, 1:-1] = blocks(accessible) >= 0.5
    ok = np.zeros_like(acc)
    ok[1:-1, 1:-1] = blocks(allowed) > 0
    coarse_fixed = fixed // f + 1
    for c in coarse_fixed:
        acc[c[0], c[1]], ok[c[0], c[1]] = True, False
    ok &= acc
    medoids = geometric_start(acc, ok, k, coarse_fixed)
    allowed_cells = np.argwhere(allowed)
    out = [tuple(int(x) for x in c) for c in fixed]
    for c in medoids[len(fixed):]:
        centre = ((c[0] - 1) * f + (f - 1) / 2, (c[1] - 1) * f + (f - 1) / 2)
        cell = _nearest_allowed(allowed_cells, *centre)
        while cell in out:  # two blocks' centres nearest the same allowed cell: the next one
            taken = np.array([(a, b) in out for a, b in allowed_cells.tolist()])
            cell = _nearest_allowed(allowed_cells[~taken], *centre)
        out.append(cell)
    return np.array(out, dtype=np.int64)


def geometric_start(accessible: np.ndarray, allowed: np.ndarray, k: int,
                    fixed: np.ndarray | None = None, *,
                    candidates_per_cluster: int = 6, max_rounds: int = 20) -> np.ndarray:
    """K medoids of the accessible cells by in-water path distance: ``(k, 2)`` cells, the
    fixed ones first and unchanged.

    Voronoi iteration (k-medoids' alternating step): assign every accessible cell to its
    nearest medoid by water, then move each free medoid to the cell of its cluster with the
    least sum of water distances to the cluster's cells, among the ``candidates_per_cluster``
    allowed cells nearest the cluster's mean; until no medoid moves. Seeded by farthest-point
    traversal from the allowed cell nearest the mean of the accessible cells, so the result is
    a function of the geometry alone."""
    fixed = np.zeros((0, 2), dtype=np.int64) if fixed is None else fixed
    free = k - len(fixed)
    if free < 0:
        raise ValueError(f"{len(fixed)} fixed nodes, more than the {k} nodes asked for")
    allowed_cells = np.argwhere(allowed)
    if len(allowed_cells) < free:
        raise ValueError(f"only {len(allowed_cells)} cells may take a node, {free} asked for")
    cells = np.argwhere(accessible)
    medoids = [tuple(int(x) for x in c) for c in fixed]
    if not medoids and free:
        medoids.append(_nearest_allowed(allowed_cells, *cells.mean(axis=0)))
    nearest = water_distance(accessible, np.array(medoids)) if medoids else None
    while len(medoids) < k:
        assert nearest is not None
        far = np.where(allowed & np.isfinite(nearest), nearest, -1.0)
        medoids.append(tuple(int(x) for x in np.unravel_index(int(np.argmax(far)), far.shape)))
        nearest = np.minimum(nearest, water_distance(accessible, np.array([medoids[-1]])))
    n_fixed = len(fixed)
    for _ in range(max_rounds):
        label = nearest_label(accessible, np.array(medoids))
        moved = False
        for m in range(n_fixed, k):
            members = np.argwhere(label == m)
            if len(members) == 0:
                continue
            mi, mj = members.mean(axis=0)
            d2 = (allowed_cells[:, 0] - mi) ** 2 + (allowed_cells[:, 1] - mj) ** 2
            order = np.argsort(d2, kind="stable")[:candidates_per_cluster]
            options = {tuple(int(x) for x in allowed_cells[o]) for o in order} | {medoids[m]}
            best, best_cost = medoids[m], math.inf
            for cand in sorted(options):
                field_ = water_distance(accessible, np.array([cand]))
                cost = float(field_[members[:, 0], members[:, 1]].sum())
                if cost < best_cost - 1e-9 or (abs(cost - best_cost) <= 1e-9 and cand == medoids[m]):
                    best, best_cost = cand, cost
            if best != medoids[m]:
                medoids[m], moved = best, True
        if not moved:
            break
    return np.array(medoids, dtype=np.int64)


def nearest_label(accessible: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """``(m, n)`` int: the index of the source nearest each cell by water (-1 where none is
    reachable); ties go to the lower index (``pheromone.waterpaths.water_field``'s label)."""
    _, label = water_field(accessible, np.asarray(sources, dtype=np.int64).reshape(-1, 2))
    return label.astype(np.int64).reshape(accessible.shape)


# -- scoring placements by simulation --------------------------------------------------------

def coverage(result: RunResult) -> float:
    """The share of AOI cells visited by the last step (higher is better)."""
    return result.coverage


def freshness(result: RunResult) -> float:
    """Minus the mean idleness at the last step, in steps (higher is better): what separates
    placements once every one covers the whole AOI."""
    return -result.idle_mean


def mission_freshness(result: RunResult) -> float:
    """Minus the mean idleness averaged over the whole mission, in steps (higher is better):
    where every placement covers the whole AOI, how soon and how often the cells are seen
    again, with less noise from world to world than the last step's snapshot."""
    return -result.idle_mission


OBJECTIVES: dict[str, Callable[[RunResult], float]] = {"coverage": coverage,
                                                       "idleness": freshness,
                                                       "mission-idleness": mission_freshness}
"""What the search maximises, by name (``--objective``)."""


@dataclass(frozen=True)
class Scorer:
    """Runs the worlds of placements: one setting on the mission's grid from its start, the
    same ``reps`` seeds for every placement (common random numbers)."""

    setting: Setting
    world: World
    """The mission's world; its node cells are replaced by each placement's."""
    seed: int
    reps: int
    objective: str = "coverage"
    """A key of :data:`OBJECTIVES`."""

    def tasks(self, placement: np.ndarray) -> list[tuple[np.ndarray, int, int]]:
        key = self.setting.key()
        return [(placement, rep, world_seed(self.seed, key, rep)) for rep in range(self.reps)]


_POOL_SCORER: Scorer | None = None


def _pool_init(scorer: Scorer) -> None:
    global _POOL_SCORER
    _POOL_SCORER = scorer


def _pool_run(task: tuple[np.ndarray, int, int]) -> RunResult:
    assert _POOL_SCORER is not None
    return run_placement(_POOL_SCORER, *task)


def run_placement(scorer: Scorer, placement: np.ndarray, rep: int, seed: int,
                  keep_maps: bool = False) -> RunResult:
    """One world of ``scorer``'s setting with the nodes at ``placement``."""
    w = scorer.world
    world = World(grid=w.grid, node_cells=np.asarray(placement, dtype=np.int64), start=w.start,
                  interior=w.interior)
    return run_one(scorer.setting, world, rep, seed, keep_maps=keep_maps)


class Runner:
    """Where the worlds run: this process (``workers=1``), a process pool, or a Dask cluster
    (a client, an address, or ``"local"``). A context manager; results keep the task order."""

    def __init__(self, scorer: Scorer, workers: int | None = None,
                 cluster: str | Client | None = None) -> None:
        self.scorer = scorer
        self.workers = workers or os.cpu_count() or 1
        self.cluster = cluster
        self._pool: ProcessPoolExecutor | None = None
        self._client: Client | None = None
        self._close: Callable[[], None] = lambda: None
        self._scattered: tuple[Scorer, Any] | None = None

    def __enter__(self) -> Runner:
        if isinstance(self.cluster, str):
            from sim.cluster import dask_client

            ctx = dask_client(self.cluster, self.workers)
            self._client = ctx.__enter__()

            def close() -> None:
                ctx.__exit__(None, None, None)

            self._close = close
        elif self.cluster is not None:
            self._client = self.cluster
        elif self.workers > 1:
            self._pool = ProcessPoolExecutor(self.workers, initializer=_pool_init,
                                             initargs=(self.scorer,))
            pool = self._pool
            self._close = lambda: pool.shutdown(cancel_futures=True)
        return self

    def __exit__(self, *exc: object) -> None:
        self._close()

    def run(self, tasks: Sequence[tuple[np.ndarray, int, int]]) -> list[RunResult]:
        if self._client is not None:
            # the world goes to every worker once: one scattered future, held while the
            # scorer is this one (a scatter per batch, under the same content key, let the
            # previous batch's release drop the data the next batch's tasks still needed)
            if self._scattered is None or self._scattered[0] is not self.scorer:
                self._scattered = (self.scorer, self._client.scatter(self.scorer,
                                                                     broadcast=True))
            scorer = self._scattered[1]
            futures = [self._client.submit(run_placement, scorer, *t, pure=False) for t in tasks]
            return self._client.gather(futures)
        if self._pool is not None:
            return list(self._pool.map(_pool_run, tasks, chunksize=1))
        return [run_placement(self.scorer, *t) for t in tasks]

    def scores(self, placements: Sequence[np.ndarray]) -> np.ndarray:
        """``(len(placements), reps)``: the objective of each placement on each common seed."""
        tasks = [t for p in placements for t in self.scorer.tasks(p)]
        score = OBJECTIVES[self.scorer.objective]
        return np.array([score(r) for r in self.run(tasks)]).reshape(len(placements),
                                                                     self.scorer.reps)


# -- the search ------------------------------------------------------------------------------

@dataclass
class SearchResult:
    placement: np.ndarray
    score: float
    """The placement's mean objective on the search's seeds."""
    start_score: float
    evaluations: int
    """Placements scored (each ``reps`` worlds)."""
    history: list[dict[str, Any]] = field(default_factory=list)


_MOVES = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


ACCEPT_SE = 1.0
"""A move is taken only if it beats the placement by this many standard errors of the
per-world differences on the search's seeds: the best of 8 noisy moves beats the placement by
chance more often than not, and a search that takes such moves drifts (measured: taking every
move that looked better, sector on the bay by idleness ended 3.3 SE worse than the file's
nodes on held-out seeds); at 2 SE, f_global on the bay took no move at all with 8 or 16
worlds."""


def search(runner: Runner, start: np.ndarray, allowed: np.ndarray, n_fixed: int, *,
           first_step: int | None = None, max_evaluations: int = 400,
           accept_se: float = ACCEPT_SE,
           on_round: Callable[[dict[str, Any]], None] | None = None) -> SearchResult:
    """The coordinate search of the module docstring, from ``start`` (fixed nodes first).

    ``first_step``: the first step length in cells (default a quarter of the side of a node's
    share of the AOI, at least 1). A move is taken if its mean difference to the placement,
    world by world, exceeds ``accept_se`` standard errors (:data:`ACCEPT_SE`). Stops when a
    round at step 1 moves no node or after ``max_evaluations`` placements."""
    allowed_cells = np.argwhere(allowed)
    k = len(start)
    if first_step is None:
        share = allowed.sum() / max(k, 1)
        first_step = max(1, int(round(math.sqrt(share) / 4)))
    current = np.array(start, dtype=np.int64)
    worlds = runner.scores([current])[0]
    score = float(worlds.mean())
    result = SearchResult(current.copy(), score, score, 1)
    step = first_step
    while step >= 1 and result.evaluations < max_evaluations:
        moved_any = False
        for node in range(n_fixed, k):
            options: list[np.ndarray] = []
            seen = {tuple(current[node])}
            for di, dj in _MOVES:
                cell = _nearest_allowed(allowed_cells, current[node, 0] + di * step,
                                        current[node, 1] + dj * step)
                taken = {tuple(c) for m, c in enumerate(current) if m != node}
                if cell in seen or cell in taken:
                    continue
                seen.add(cell)
                cand = current.copy()
                cand[node] = cell
                options.append(cand)
            if not options:
                continue
            per_world = runner.scores(options)
            result.evaluations += len(options)
            best = int(np.argmax(per_world.mean(axis=1)))
            gain = Stat.of(per_world[best] - worlds)
            if gain.mean > 1e-12 and (len(worlds) < 2 or gain.sem == 0
                                      or gain.mean > accept_se * gain.sem):
                current, worlds, moved_any = options[best], per_world[best], True
                score = float(worlds.mean())
            event = {"step": step, "node": node, "score": score,
                     "evaluations": result.evaluations}
            result.history.append(event)
            if on_round:
                on_round(event)
            if result.evaluations >= max_evaluations:
                break
        if not moved_any:
            step //= 2
    result.placement, result.score = current, score
    return result


def select(runner: Runner, candidates: dict[str, np.ndarray]) -> tuple[str, dict[str, float]]:
    """The name of the candidate with the best mean objective on ``runner``'s worlds (the
    first given, on a tie), and every candidate's mean.

    The search starts from the better of two placements (the geometric start and the file's
    nodes) on its own worlds, and a few dozen worlds may rank two placements within a percent
    of each other either way: on the bay with sector, the file's nodes won on 64 search worlds
    and the geometric start was better by 3.6 standard errors on 1,000 held-out ones. So the
    search's result and the start it did not take meet once more, on worlds of their own."""
    names = list(candidates)
    means = runner.scores([candidates[n] for n in names]).mean(axis=1)
    return names[int(np.argmax(means))], {n: float(m) for n, m in zip(names, means, strict=True)}


# -- held-out evaluation ---------------------------------------------------------------------

@dataclass(frozen=True)
class Stat:
    mean: float
    sem: float

    @classmethod
    def of(cls, values: Sequence[float] | np.ndarray) -> Stat:
        a = np.asarray(values, dtype=float)
        sem = float(a.std(ddof=1) / math.sqrt(len(a))) if len(a) > 1 else math.nan
        return cls(float(a.mean()), sem)

    def as_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "sem": self.sem}


@dataclass(frozen=True)
class Evaluation:
    """One placement on the held-out seeds, and its paired difference to a baseline."""

    name: str
    placement: np.ndarray
    coverage: Stat
    mse: Stat
    idle_mean: Stat
    idle_mission: Stat
    vs_baseline: Stat | None
    """The objective minus the baseline's, seed by seed (None for the baseline itself)."""
    coverage_vs_baseline: Stat | None
    results: list[RunResult] = field(repr=False)

    @property
    def margin_se(self) -> float:
        """The difference to the baseline in its standard errors (nan without one)."""
        d = self.vs_baseline
        if d is None or not d.sem or math.isnan(d.sem):
            return math.nan
        return d.mean / d.sem


def evaluate_plan(runner: Runner, placements: dict[str, np.ndarray], baseline: str
                  ) -> dict[str, Evaluation]:
    """Each placement on ``runner``'s seeds (held out from the search), in one batch."""
    names = list(placements)
    tasks = [t for name in names for t in runner.scorer.tasks(placements[name])]
    res = runner.run(tasks)
    reps = runner.scorer.reps
    by_name = {name: res[i * reps:(i + 1) * reps] for i, name in enumerate(names)}
    score = OBJECTIVES[runner.scorer.objective]
    base = np.array([score(r) for r in by_name[baseline]])
    base_cov = np.array([r.coverage for r in by_name[baseline]])
    out = {}
    for name in names:
        got = by_name[name]
        cov = np.array([r.coverage for r in got])
        obj = np.array([score(r) for r in got])
        out[name] = Evaluation(
            name=name, placement=placements[name], coverage=Stat.of(cov),
            mse=Stat.of([r.mse for r in got]), idle_mean=Stat.of([r.idle_mean for r in got]),
            idle_mission=Stat.of([r.idle_mission for r in got]),
            vs_baseline=None if name == baseline else Stat.of(obj - base),
            coverage_vs_baseline=None if name == baseline else Stat.of(cov - base_cov),
            results=got)
    return out


def iter_cells(placement: np.ndarray) -> Iterator[tuple[int, int]]:
    for c in placement:
        yield int(c[0]), int(c[1])
