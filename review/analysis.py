"""The one analysis of a mission's recordings: what ``swarm-review summary`` and ``plot``
show and what ``swarm-sim mission`` prints (:mod:`sim.mission_summary`), fed one message at a
time in log-time order: per-process and swarm exchange statistics, coverage / MSE / idleness
over time (from the robots' DepositRecords against the mission grid, with
``pheromone.metrics``), the long-run idleness (:mod:`review.idleness`), targets and the time
from detection to a node's registry, and the t_back evolution.

Time is mission time: the *mission step*, the latest step any robot recorded (DepositRecord,
DetectionRecord and StateRecord carry the step taken, a WaypointRecord the step it serves),
which is the stepped clock's tick in a simulated mission and the batch simulator's unit. Log
time (seconds since the first process started) comes beside it; in a simulated mission it
also counts process start-up and kernel compilation, so the series are sampled on steps.

Memory is bounded: a few grid-sized arrays, a fixed-size latency sketch per process, at most
``max_samples`` samples (the interval doubles when they fill up), and per-robot t_back series
(one point per report).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from pheromone.errors import InvalidGrid
from pheromone.metrics import coverage, density_mse
from protocol.records import (
    DepositRecord,
    DetectionRecord,
    FixRecord,
    MapVersionRecord,
    ReplicationRecord,
    StateRecord,
    TargetRecord,
    TBackRecord,
    WaypointRecord,
)
from review.idleness import IdlenessTracker
from review.reader import LogMessage, Run

#: Kinds the analysis decodes; the others are only counted (decoding is the costly part).
DECODED = {
    "FixRecord",
    "DepositRecord",
    "WaypointRecord",
    "ExchangeRecord",
    "TBackRecord",
    "DetectionRecord",
    "TargetRecord",
    "StateRecord",
    "ReplicationRecord",
    "MapVersionRecord",
}
MAX_REASONS = 20


class ExchangeView(BaseModel):
    """The fields of an :class:`ExchangeRecord` that statistics need; decoding skips the
    request and reply (the bulk of the bytes), which ``export`` decodes in full."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    side: Literal["robot", "node"]
    robot_id: str
    node_id: str
    outcome: Literal["ok", "refused", "error", "timeout"]
    reason: str = ""
    bytes_up: int
    bytes_down: int
    latency_s: float | None = None


class QuantileSketch:
    """Quantiles of positive values in fixed memory: log-spaced buckets of relative width
    ``2 * rel_error`` (a quantile comes back within ``rel_error`` of an observed value)."""

    def __init__(self, rel_error: float = 0.005) -> None:
        self._gamma = math.log1p(2 * rel_error)
        self._buckets: Counter[int] = Counter()
        self._zeros = 0
        self.count = 0
        self.min = math.inf
        self.max = -math.inf

    def add(self, value: float) -> None:
        self.count += 1
        self.min = min(self.min, value)
        self.max = max(self.max, value)
        if value <= 0:
            self._zeros += 1
        else:
            self._buckets[math.floor(math.log(value) / self._gamma)] += 1

    def merge(self, other: QuantileSketch) -> None:
        """Add ``other``'s values (same ``rel_error``)."""
        self._buckets.update(other._buckets)
        self._zeros += other._zeros
        self.count += other.count
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)

    def quantile(self, q: float) -> float | None:
        """The ``q`` quantile, interpolated linearly between the two nearest ranks as
        ``numpy.percentile`` does (each rank's value within ``rel_error``)."""
        if self.count == 0:
            return None
        rank = q * (self.count - 1)
        low = self._at_rank(math.floor(rank))
        high = self._at_rank(math.ceil(rank))
        return low + (rank - math.floor(rank)) * (high - low)

    def _at_rank(self, rank: int) -> float:
        seen = self._zeros
        if rank < seen:
            return 0.0
        for key in sorted(self._buckets):
            seen += self._buckets[key]
            if rank < seen:
                mid = math.exp((key + 0.5) * self._gamma)
                return min(max(mid, self.min), self.max)
        return self.max


@dataclass
class ProcessStats:
    """One robot agent or node server, over all its files."""

    process: str
    files: int = 0
    truncated_files: int = 0
    messages: Counter[str] = field(default_factory=Counter)
    first_ns: int | None = None
    last_ns: int | None = None
    outcomes: Counter[str] = field(default_factory=Counter)
    reasons: Counter[str] = field(default_factory=Counter)
    bytes_up: int = 0
    bytes_down: int = 0
    bytes_up_ok: int = 0
    bytes_down_ok: int = 0
    latency_s: QuantileSketch = field(default_factory=QuantileSketch)
    """Latency of the ``ok`` exchanges (a refusal or an error is answered before the work)."""
    peers: Counter[str] = field(default_factory=Counter)
    state_changes: int = 0
    replication: Counter[str] = field(default_factory=Counter)
    replication_bytes: int = 0
    map_version: int | None = None
    deltas_applied: int | None = None

    def to_json(self, run: Run) -> dict[str, Any]:
        lat = self.latency_s
        return {
            "process": self.process,
            "files": self.files,
            "truncated_files": self.truncated_files,
            "messages": sum(self.messages.values()),
            "messages_by_kind": dict(sorted(self.messages.items())),
            "first_s": None if self.first_ns is None else run.seconds(self.first_ns),
            "last_s": None if self.last_ns is None else run.seconds(self.last_ns),
            "exchanges": sum(self.outcomes.values()),
            "ok": self.outcomes["ok"],
            "refused": self.outcomes["refused"],
            "errors": self.outcomes["error"],
            "timeouts": self.outcomes["timeout"],
            "reasons": dict(self.reasons.most_common()),
            "bytes_up": self.bytes_up,
            "bytes_down": self.bytes_down,
            "latency_p50_s": lat.quantile(0.5),
            "latency_p99_s": lat.quantile(0.99),
            "latency_max_s": lat.max if lat.count else None,
            "exchanges_by_peer": dict(sorted(self.peers.items())),
            "state_changes": self.state_changes,
            "replication": dict(self.replication),
            "replication_bytes": self.replication_bytes,
            "map_version": self.map_version,
            "deltas_applied": self.deltas_applied,
        }


class CoverageState:
    """Visited cells, pheromone sum and idleness (in mission steps and in log seconds) of one
    source of visits."""

    def __init__(self, accessible: np.ndarray, initial_map: np.ndarray) -> None:
        self.accessible = accessible
        self.visited = np.zeros(accessible.shape, dtype=bool)
        self.pheromone = initial_map.copy()
        self.idle_steps = IdlenessTracker(accessible)
        self.idle_s = IdlenessTracker(accessible)
        self.visits = 0

    def visit(self, i: int, j: int, step: int, t_s: float, k: float) -> None:
        self.visited[i, j] = True
        self.pheromone[i, j] += k
        self.idle_steps.visit(i, j, step)
        self.idle_s.visit(i, j, t_s)
        self.visits += 1

    def coverage(self) -> float:
        return coverage(self.visited, self.accessible)

    def metrics(self, step: int, t_s: float) -> dict[str, float]:
        """The state at mission step ``step`` (log time ``t_s``)."""
        mean_steps, max_steps = self.idle_steps.current(step)
        mean_s, max_s = self.idle_s.current(t_s)
        return {
            "step": step,
            "t_s": t_s,
            "coverage": self.coverage(),
            "mse": density_mse(self.pheromone, self.accessible),
            "idleness_mean_steps": mean_steps,
            "idleness_max_steps": max_steps,
            "idleness_mean_s": mean_s,
            "idleness_max_s": max_s,
            "idleness_average_steps": self.idle_steps.average(step),
            "idleness_average_s": self.idle_s.average(t_s),
        }

    def over_mission(self, step: int, t_s: float) -> dict[str, float]:
        """Average and worst idleness over the mission up to ``step`` (``t_s``)."""
        mean_steps, max_steps = self.idle_steps.over_mission(step)
        mean_s, max_s = self.idle_s.over_mission(t_s)
        return {"mean_steps": mean_steps, "max_steps": max_steps, "mean_s": mean_s, "max_s": max_s}


class Sampler:
    """Samples at multiples of ``interval_steps`` mission steps; when ``max_samples`` are held,
    the interval doubles and every other sample goes, so a long mission keeps a bounded series."""

    def __init__(self, interval_steps: int, max_samples: int) -> None:
        self.interval_steps = interval_steps
        self.max_samples = max_samples
        self.samples: list[dict[str, float]] = []
        self.next_step = 0

    def due(self, prev_step: int, new_step: int) -> int | None:
        """The step to sample at when the clock moves from ``prev_step`` to ``new_step``: the
        last multiple of the interval before ``new_step``, if due; nothing happened between
        ``prev_step`` and it, so the state as of ``prev_step`` is the state there."""
        at = (new_step - 1) // self.interval_steps * self.interval_steps
        return at if at >= prev_step and at >= self.next_step else None

    def add(self, sample: dict[str, float]) -> None:
        self.samples.append(sample)
        if len(self.samples) >= self.max_samples:
            self.interval_steps *= 2
            kept = [s for s in self.samples if s["step"] % self.interval_steps == 0]
            self.samples = kept or self.samples[:1]
        self.next_step = (int(sample["step"]) // self.interval_steps + 1) * self.interval_steps


def step_of(rec: BaseModel) -> int | None:
    """The mission step a record was written in, None if it does not say (the module's
    docstring: the clock of the analysis)."""
    if isinstance(rec, DepositRecord | DetectionRecord | StateRecord):
        return rec.step
    if isinstance(rec, WaypointRecord):
        return rec.step - 1  # commanded while taking the step before the one it serves
    return None


class RunAnalysis:
    """Feed :meth:`add` every message of a run in log-time order, then call :meth:`result`.

    :param start_cell: a cell every robot starts in, visited at step 0 (the mission runner
        knows it); without it a robot's start is its first trusted fix.
    """

    def __init__(
        self,
        run: Run,
        sample_steps: int = 1,
        max_samples: int = 500,
        start_cell: tuple[int, int] | None = None,
    ) -> None:
        self.run = run
        cfg = run.config
        grid = cfg.grid
        self.shape = grid.shape
        self.deposits = CoverageState(grid.accessible, grid.initial_map())
        self.waypoints = CoverageState(grid.accessible, grid.initial_map())
        self.sampler = Sampler(sample_steps, max_samples)
        self.waypoint_samples = Sampler(sample_steps, max_samples)
        self.processes: dict[str, ProcessStats] = {}
        for f in run.files:
            ps = self._process(f.process)
            ps.files += 1
        self.detections: dict[str, dict[str, Any]] = {}
        self.registry: dict[str, dict[str, Any]] = {}
        self.t_back: dict[str, list[dict[str, float]]] = {}
        self.off_grid = 0
        self.deposit_records = 0
        self.waypoint_records = 0
        self.started: set[str] = set()
        """Robots whose start cell is known (first trusted fix, or first deposit)."""
        self.last_ns = run.start_ns
        self.step = 0
        """The mission step: the latest step a robot recorded (see the module's docstring)."""
        if start_cell is not None:
            self._visit_cell(*start_cell, step=0, t_s=0.0)

    def _process(self, name: str) -> ProcessStats:
        if name not in self.processes:
            self.processes[name] = ProcessStats(process=name)
        return self.processes[name]

    def add(self, msg: LogMessage, rec: BaseModel | None = None) -> None:
        """Account for one message; ``rec``: the message already decoded (as ``decode`` with
        :class:`ExchangeView` for an ExchangeRecord), to spare a second decoding."""
        t_s = self.run.seconds(msg.log_time_ns)
        ps = self._process(msg.file.process)
        ps.messages[msg.schema] += 1
        if ps.first_ns is None:
            ps.first_ns = msg.log_time_ns
        ps.last_ns = msg.log_time_ns
        if msg.schema not in DECODED or (rec is None and self._needless(msg)):
            self.last_ns = max(self.last_ns, msg.log_time_ns)
            return
        if rec is None:
            rec = msg.decode(ExchangeView if msg.schema == "ExchangeRecord" else None)
        record_step = step_of(rec)
        if record_step is not None:
            self._advance(record_step)
        self.last_ns = max(self.last_ns, msg.log_time_ns)
        step = self.step
        if isinstance(rec, DepositRecord):
            self.started.add(rec.robot_id)
            self.deposit_records += 1
            self._visit(self.deposits, rec.cell_i, rec.cell_j, rec.step, t_s, rec.k)
        elif isinstance(rec, FixRecord):
            if rec.trusted and rec.robot_id not in self.started:
                # the start: visited at step 0 without a deposit (docs/SPEC.md semantics 3-4,
                # the agent and sim.kernel); a robot's first trusted fix says where it was
                self.started.add(rec.robot_id)
                self._visit_position(rec.x_m, rec.y_m, step, t_s)
        elif isinstance(rec, WaypointRecord):
            self.waypoint_records += 1
            if not self.deposit_records:  # waypoints stand in for deposits only where there are none
                self._visit(self.waypoints, rec.cell_i, rec.cell_j, step, t_s, 1.0)
        elif isinstance(rec, ExchangeView):
            ps.outcomes[rec.outcome] += 1
            if (
                rec.outcome != "ok"
                and rec.reason
                and (rec.reason in ps.reasons or len(ps.reasons) < MAX_REASONS)
            ):
                ps.reasons[rec.reason] += 1
            ps.bytes_up += rec.bytes_up
            ps.bytes_down += rec.bytes_down
            ps.peers[rec.node_id if rec.side == "robot" else rec.robot_id] += 1
            if rec.outcome == "ok":
                ps.bytes_up_ok += rec.bytes_up
                ps.bytes_down_ok += rec.bytes_down
                if rec.latency_s is not None:
                    ps.latency_s.add(rec.latency_s)
        elif isinstance(rec, TBackRecord):
            self.t_back.setdefault(rec.robot_id, []).append(
                {
                    "step": step,
                    "t_s": t_s,
                    "report": rec.report,
                    "p_back": rec.p_back,
                    "k": rec.k,
                    "t_back": rec.t_back,
                }
            )
        elif isinstance(rec, DetectionRecord):
            seen = self.detections.get(rec.target_id)
            # the first by log time, then step: steps are each robot's own count, which do not
            # order robots in real time nor an agent whose state directory was lost
            if seen is None or (t_s, rec.step) < (seen["t_s"], seen["step"]):
                self.detections[rec.target_id] = {
                    "t_s": t_s,
                    "robot": rec.robot_id,
                    "x_m": rec.x_m,
                    "y_m": rec.y_m,
                    "step": rec.step,
                }
        elif isinstance(rec, TargetRecord):
            self.registry.setdefault(
                rec.target_id,
                {"t_s": t_s, "step": step, "node": rec.node_id, "reported_by": rec.reported_by},
            )
        elif isinstance(rec, StateRecord):
            ps.state_changes += 1
        elif isinstance(rec, ReplicationRecord):
            ps.replication[rec.direction] += 1
            ps.replication_bytes += rec.bytes
        elif isinstance(rec, MapVersionRecord):
            ps.map_version = rec.version
            ps.deltas_applied = rec.deltas_applied

    def _needless(self, msg: LogMessage) -> bool:
        """A message whose record would change nothing, known without decoding it (most of
        a robot's log: only its first trusted fix counts, and waypoints only without deposits)."""
        if msg.schema == "FixRecord":
            return msg.topic.split("/")[2] in self.started
        if msg.schema == "WaypointRecord" and self.deposit_records:
            self.waypoint_records += 1
            return True
        return False

    def _advance(self, step: int) -> None:
        """Move the mission clock to ``step``, taking the samples due before it changes the
        state (the state then is that of the previous message, unchanged since)."""
        if step <= self.step:
            return
        t_s = self.run.seconds(self.last_ns)
        for state, sampler in ((self.deposits, self.sampler), (self.waypoints, self.waypoint_samples)):
            at = sampler.due(self.step, step)
            if at is not None and state.visits and (state is self.deposits or not self.deposit_records):
                sampler.add(state.metrics(at, t_s))
        self.step = step

    def _visit_position(self, x_m: float, y_m: float, step: int, t_s: float) -> None:
        grid = self.run.config.grid
        try:
            i, j = (int(v) for v in grid.cell_of(x_m, y_m))
        except InvalidGrid:
            self.off_grid += 1
            return
        if grid.accessible[i, j]:
            self._visit_cell(i, j, step, t_s)

    def _visit_cell(self, i: int, j: int, step: int, t_s: float) -> None:
        """A visit without a deposit (a start), for both sources."""
        for state in (self.deposits, self.waypoints):
            state.visit(i, j, step, t_s, 0.0)

    def _visit(self, state: CoverageState, i: int, j: int, step: int, t_s: float, k: float) -> None:
        m, n = self.shape
        if not (0 <= i < m and 0 <= j < n):
            self.off_grid += 1
            return
        state.visit(i, j, step, t_s, k)

    @property
    def source(self) -> tuple[str, CoverageState, Sampler]:
        """The visits coverage is computed from: deposits (ground truth), else waypoints
        (both with the robots' starts)."""
        if self.deposit_records or not self.waypoint_records:
            return "deposits", self.deposits, self.sampler
        return "waypoints", self.waypoints, self.waypoint_samples

    def swarm(self) -> dict[str, Any]:
        """The robots' side of every exchange, over the swarm (what ``swarm-sim mission``
        prints): outcomes, mean bytes and latency quantiles of the ``ok`` ones."""
        robots = [p for name, p in self.processes.items() if name.startswith("robot/")]
        outcomes: Counter[str] = Counter()
        latency = QuantileSketch()
        for p in robots:
            outcomes.update(p.outcomes)
            latency.merge(p.latency_s)
        ok = outcomes["ok"]
        return {
            "exchanges": sum(outcomes.values()),
            "ok": ok,
            "refused": outcomes["refused"],
            "errors": outcomes["error"],
            "timeouts": outcomes["timeout"],
            "bytes_up_mean": sum(p.bytes_up_ok for p in robots) / ok if ok else 0.0,
            "bytes_down_mean": sum(p.bytes_down_ok for p in robots) / ok if ok else 0.0,
            "latency_p50_s": latency.quantile(0.5),
            "latency_p99_s": latency.quantile(0.99),
        }

    def result(self) -> dict[str, Any]:
        """The summary as plain JSON-able data."""
        run = self.run
        end_s = run.seconds(self.last_ns)
        end_step = self.step
        source, state, sampler = self.source
        final = state.metrics(end_step, end_s) if state.visits else None
        over_mission = state.over_mission(end_step, end_s) if state.visits else None
        series = list(sampler.samples)
        if final is not None and (not series or series[-1]["step"] < end_step):
            series.append(final)
        targets = []
        for tid in sorted(set(self.detections) | set(self.registry)):
            det, reg = self.detections.get(tid), self.registry.get(tid)
            targets.append(
                {
                    "target_id": tid,
                    "detected_step": det["step"] if det else None,
                    "detected_s": det["t_s"] if det else None,
                    "detected_by": det["robot"] if det else None,
                    "x_m": det["x_m"] if det else None,
                    "y_m": det["y_m"] if det else None,
                    "registered_step": reg["step"] if reg else None,
                    "registered_s": reg["t_s"] if reg else None,
                    "registered_at": reg["node"] if reg else None,
                    "detection_to_registry_steps": reg["step"] - det["step"] if det and reg else None,
                    "detection_to_registry_s": reg["t_s"] - det["t_s"] if det and reg else None,
                }
            )
        cfg = run.config
        return {
            "mission": run.mission,
            "label": run.label,
            "law": cfg.law,
            "t_back_setting": cfg.t_back,
            "start_unix_s": run.start_ns / 1e9,
            "duration_s": end_s,
            "steps": end_step,
            "files": [str(f.path) for f in run.files],
            "truncated_files": [f.truncation for f in run.files if f.truncated],
            "robots": [
                self.processes[p].to_json(run) for p in sorted(self.processes) if p.startswith("robot/")
            ],
            "nodes": [
                self.processes[p].to_json(run) for p in sorted(self.processes) if p.startswith("node/")
            ],
            "swarm": self.swarm(),
            "metrics_source": source,
            "cells_off_grid": self.off_grid,
            "final": final,
            "idleness": over_mission,
            "series": series,
            "targets": targets,
            "t_back": {r: v for r, v in sorted(self.t_back.items())},
        }


def analyse(
    run: Run,
    sample_steps: int = 1,
    max_samples: int = 500,
    start_cell: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """Read a run once and summarise it (see :class:`RunAnalysis`); the sample interval
    starts at ``sample_steps`` and doubles whenever ``max_samples`` are held."""
    analysis = RunAnalysis(run, sample_steps=sample_steps, max_samples=max_samples, start_cell=start_cell)
    for msg in run.messages():
        analysis.add(msg)
    for f in run.files:
        analysis.processes[f.process].truncated_files += int(f.truncated)
    return analysis.result()
