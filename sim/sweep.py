"""Parameter sweeps over settings x repetitions: on one core, a process pool, or a Dask cluster.

A sweep is a list of :class:`Task` (one world each, seeded by :func:`sim.batch.world_seed`
from the sweep seed, the setting and the repetition), so what a world gives does not depend
on where it runs. Results stream to a :class:`ResultLog` (one JSON line per world, flushed as
it finishes), so a sweep killed half-way keeps what it did and a resumed sweep runs only the
worlds missing from the log.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TextIO

from protocol.errors import ConfigError
from sim.batch import RunResult, Setting, World
from sim.tasks import Task, cost, plan, run_task

if TYPE_CHECKING:
    from distributed import Client

#: The paper's Section 6.1 grid (deploy/studies/paper.toml is the same study as a file).
PAPER_ROBOTS = (10, 20, 30, 40, 50)
PAPER_T_BACKS: tuple[float, ...] = (50, 150, 250, 350, 450, 550, 650, 750, math.inf)


def paper_settings(
    robots: Sequence[int] = PAPER_ROBOTS,
    t_backs: Sequence[float] = PAPER_T_BACKS,
    laws: Sequence[Literal["local", "global"]] = ("local", "global"),
    dynamic: bool = True,
    random: bool = True,
    **world: Any,
) -> list[Setting]:
    """Figures 6, 8 and 9: ``robots x t_back x laws``, dynamic t_back for each law, and the
    random law once per swarm size (it never visits, so t_back does not apply)."""
    out: list[Setting] = []
    for law in laws:
        for n in robots:
            out += [Setting(law=law, robots=n, t_back=tb, **world) for tb in t_backs]
            if dynamic:
                out.append(Setting(law=law, robots=n, t_back="dynamic", **world))
    if random:
        out += [Setting(law="random", robots=n, t_back=math.inf, **world) for n in robots]
    return out


def _pool_task(args: tuple[Task, World | None]) -> RunResult:
    return run_task(*args)


def iter_results(tasks: Sequence[Task], workers: int | None = None, cluster: str | Client | None = None,
                 world: World | None = None, meanwhile: Callable[[], object] | None = None
                 ) -> Iterator[RunResult]:
    """Run ``tasks`` and yield each result as its world finishes (in no particular order).

    ``cluster``: a Dask client, a scheduler address (``tcp://HOST:PORT``) or ``"local"`` for
    a LocalCluster of ``workers`` processes; otherwise one core (``workers=1``) or a process
    pool of ``workers`` (default: every core). ``meanwhile``: this process's own work for
    later (the figures' imports, say), called once: in a thread while a process pool's workers
    run the worlds (they are forked before it starts), else after the last world."""
    if isinstance(cluster, str):
        from sim.cluster import dask_client

        with dask_client(cluster, workers) as client:
            yield from iter_results(tasks, cluster=client, world=world, meanwhile=meanwhile)
        return
    if cluster is not None:
        from sim.cluster import run_on_cluster

        yield from run_on_cluster(cluster, tasks, world)
        if meanwhile:
            meanwhile()
        return
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(tasks) <= 1:
        for t in tasks:
            yield run_task(t, world)
        if meanwhile:
            meanwhile()
        return
    by_cost = sorted(tasks, key=lambda t: -cost(t.setting))
    # Worlds go out in chunks, about 32 per worker: a world of the paper's sweep takes 18 ms
    # on average, and a round trip to a worker per world cost the parent 0.5 s of CPU there.
    # The chunks follow the cost order, so the last ones to finish are the cheapest.
    chunk = max(1, len(by_cost) // (32 * workers))
    with (ProcessPoolExecutor(max_workers=workers) as pool,
          ThreadPoolExecutor(max_workers=1, thread_name_prefix="sweep-meanwhile") as helper):
        results = pool.map(_pool_task, [(t, world) for t in by_cost], chunksize=chunk)
        # Every worker is forked by now (map has submitted every chunk), so a thread is safe;
        # the results are taken meanwhile, and a result log keeps up.
        later = helper.submit(meanwhile) if meanwhile else None
        yield from results
        if later:
            later.result()  # raises what it raised


def in_plan_order(tasks: Sequence[Task], results: Iterable[RunResult]) -> list[RunResult]:
    """``results`` in the order of ``tasks``; every task must have its result."""
    by_id = {(r.setting.key(), r.rep): r for r in results}
    return [by_id[t.id] for t in tasks]


def run_sweep(
    settings: Iterable[Setting],
    reps: int,
    seed: int = 0,
    workers: int | None = None,
    on_result: Callable[[RunResult], None] | None = None,
    world: World | None = None,
    cluster: str | Client | None = None,
    done: Iterable[RunResult] = (),
    meanwhile: Callable[[], object] | None = None,
) -> list[RunResult]:
    """Every setting ``reps`` times; results in (setting, rep) order, whatever the workers.

    ``world`` replaces the settings' rectangles (a mission's AOI, say); ``done`` are results
    already at hand (from a :class:`ResultLog`), whose worlds are not run again;
    ``meanwhile`` as for :func:`iter_results`."""
    tasks = plan(settings, reps, seed)
    have = {(r.setting.key(), r.rep): r for r in done}
    todo = [t for t in tasks if t.id not in have]
    results = list(have.values())
    for res in iter_results(todo, workers=workers, cluster=cluster, world=world,
                            meanwhile=meanwhile):
        results.append(res)
        if on_result:
            on_result(res)
    return in_plan_order(tasks, results)


#: RunResult fields kept in a log line besides the setting (its maps are not kept).
_RESULT_FIELDS = tuple(f.name for f in dataclasses.fields(RunResult)
                       if f.name not in ("setting", "visits", "network"))
#: Those a line must have: a metric added later (with a default) may be missing from an old log.
_REQUIRED_FIELDS = tuple(f.name for f in dataclasses.fields(RunResult)
                         if f.name in _RESULT_FIELDS and f.default is dataclasses.MISSING)


def result_line(result: RunResult) -> str:
    """One world as one JSON line: its setting key (which seeds it), the row, the metrics."""
    doc = {"key": result.setting.key(), **result.row(),
           **{name: getattr(result, name) for name in _RESULT_FIELDS}}
    return json.dumps(doc, allow_nan=True)


class ResultLog:
    """``runs.jsonl``: every finished world, one flushed line each, in completion order.

    A line torn by a kill is dropped (and cut from the file) when the log is reopened."""

    NAME = "runs.jsonl"

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: TextIO | None = None

    def read(self, tasks: Sequence[Task]) -> list[RunResult]:
        """The results on file for ``tasks``; rewrites the file without a torn last line.

        A line whose setting is not in ``tasks``, or whose seed is not the one ``tasks``
        gives that world, means the log belongs to another sweep: :class:`ConfigError`."""
        if not self.path.exists():
            return []
        by_id = {t.id: t for t in tasks}
        kept: list[str] = []
        results: dict[tuple[str, int], RunResult] = {}
        for n, line in enumerate(self.path.read_text().splitlines(keepends=True), start=1):
            try:
                doc = json.loads(line)
                task_id = (doc["key"], int(doc["rep"]))
            except (ValueError, KeyError, TypeError):
                if line.endswith("\n"):
                    raise ConfigError(f"{self.path}:{n}: not a result line") from None
                break  # the torn last line of a killed sweep
            task = by_id.get(task_id)
            if task is None or task.seed != doc.get("seed"):
                raise ConfigError(f"{self.path}:{n}: world {doc['key']} rep {doc['rep']} is not "
                                  "one of this sweep's (another study or seed)")
            missing = [k for k in _REQUIRED_FIELDS if k not in doc]
            if missing:
                raise ConfigError(f"{self.path}:{n}: not a result line (no {', '.join(missing)})")
            results[task_id] = RunResult(task.setting, **{k: doc[k] for k in _RESULT_FIELDS
                                                          if k in doc})
            kept.append(line if line.endswith("\n") else line + "\n")
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text("".join(kept))
        tmp.replace(self.path)
        return list(results.values())

    def __enter__(self) -> ResultLog:
        self._file = self.path.open("a")
        return self

    def write(self, result: RunResult) -> None:
        assert self._file is not None, "open the log with 'with'"
        self._file.write(result_line(result) + "\n")
        self._file.flush()

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
