"""What ``swarm-review summary`` and ``plot`` compute, fed one message at a time in log-time
order: per-process exchange statistics, coverage / MSE / idleness over time (from the
robots' DepositRecords against the mission grid, with ``pheromone.metrics``), targets and the
time from detection to a node's registry, and the t_back evolution.

Memory is bounded: a few grid-sized arrays, a fixed-size latency sketch per process, at most
``max_samples`` time samples (the interval doubles when they fill up), and per-robot t_back
series (one point per report).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from pheromone.errors import InvalidGrid
from pheromone.metrics import coverage, density_mse, idleness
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

    def quantile(self, q: float) -> float | None:
        if self.count == 0:
            return None
        rank = q * (self.count - 1)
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
    latency_s: QuantileSketch = field(default_factory=QuantileSketch)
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
    """Visited cells, pheromone sum and last visit times of one source of visits."""

    def __init__(self, accessible: np.ndarray, initial_map: np.ndarray) -> None:
        self.accessible = accessible
        self.visited = np.zeros(accessible.shape, dtype=bool)
        self.pheromone = initial_map.copy()
        self.last_visit_s = np.full(accessible.shape, -1.0)
        self.events = 0

    def visit(self, i: int, j: int, t_s: float, k: float) -> None:
        self.visited[i, j] = True
        self.pheromone[i, j] += k
        self.last_visit_s[i, j] = t_s
        self.events += 1

    def metrics(self, t_s: float) -> dict[str, float]:
        idle_mean, idle_max = idleness(self.last_visit_s, self.accessible, t_s)
        return {
            "t_s": t_s,
            "coverage": coverage(self.visited, self.accessible),
            "mse": density_mse(self.pheromone, self.accessible),
            "idleness_mean_s": idle_mean,
            "idleness_max_s": idle_max,
        }


class Sampler:
    """Samples at multiples of ``interval_s``; when ``max_samples`` are held, the interval
    doubles and every other sample goes, so a long mission keeps a bounded series."""

    def __init__(self, interval_s: float, max_samples: int) -> None:
        self.interval_s = interval_s
        self.max_samples = max_samples
        self.samples: list[dict[str, float]] = []
        self.next_s = 0.0

    def due(self, t_s: float) -> bool:
        return t_s >= self.next_s

    def add(self, sample: dict[str, float]) -> None:
        self.samples.append(sample)
        if len(self.samples) >= self.max_samples:
            self.interval_s *= 2
            self.samples = [s for s in self.samples if _multiple(s["t_s"], self.interval_s)] or self.samples[
                :1
            ]
        self.next_s = (math.floor(sample["t_s"] / self.interval_s) + 1) * self.interval_s


def _multiple(t: float, interval: float) -> bool:
    r = t / interval
    return abs(r - round(r)) < 1e-9


class RunAnalysis:
    """Feed :meth:`add` every message of a run in log-time order, then call :meth:`result`."""

    def __init__(self, run: Run, sample_s: float = 1.0, max_samples: int = 500) -> None:
        self.run = run
        cfg = run.config
        grid = cfg.grid
        self.shape = grid.shape
        self.deposits = CoverageState(grid.accessible, grid.initial_map())
        self.waypoints = CoverageState(grid.accessible, grid.initial_map())
        self.sampler = Sampler(sample_s, max_samples)
        self.waypoint_samples = Sampler(sample_s, max_samples)
        self.processes: dict[str, ProcessStats] = {}
        for f in run.files:
            ps = self._process(f.process)
            ps.files += 1
        self.detections: dict[str, dict[str, Any]] = {}
        self.registry: dict[str, dict[str, Any]] = {}
        self.t_back: dict[str, list[dict[str, float]]] = {}
        self.off_grid = 0
        self.started: set[str] = set()
        """Robots whose start cell is known (first trusted fix, or first deposit)."""
        self.last_ns = run.start_ns

    def _process(self, name: str) -> ProcessStats:
        if name not in self.processes:
            self.processes[name] = ProcessStats(process=name)
        return self.processes[name]

    def add(self, msg: LogMessage) -> None:
        t_s = self.run.seconds(msg.log_time_ns)
        self._sample_until(t_s)
        self.last_ns = max(self.last_ns, msg.log_time_ns)
        ps = self._process(msg.file.process)
        ps.messages[msg.schema] += 1
        if ps.first_ns is None:
            ps.first_ns = msg.log_time_ns
        ps.last_ns = msg.log_time_ns
        if msg.schema not in DECODED:
            return
        rec = msg.decode(ExchangeView if msg.schema == "ExchangeRecord" else None)
        if isinstance(rec, DepositRecord):
            self.started.add(rec.robot_id)
            self._visit(self.deposits, rec.cell_i, rec.cell_j, t_s, rec.k)
        elif isinstance(rec, FixRecord):
            if rec.trusted and rec.robot_id not in self.started:
                # the start: visited at step 0 without a deposit (DESIGN.md semantics 3-4,
                # the agent and sim.kernel); a robot's first trusted fix says where it was
                self.started.add(rec.robot_id)
                self._visit_position(rec.x_m, rec.y_m, t_s)
        elif isinstance(rec, WaypointRecord):
            self._visit(self.waypoints, rec.cell_i, rec.cell_j, t_s, 1.0)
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
            if rec.latency_s is not None:
                ps.latency_s.add(rec.latency_s)
        elif isinstance(rec, TBackRecord):
            self.t_back.setdefault(rec.robot_id, []).append(
                {
                    "t_s": t_s,
                    "report": rec.report,
                    "p_back": rec.p_back,
                    "k": rec.k,
                    "t_back": rec.t_back,
                }
            )
        elif isinstance(rec, DetectionRecord):
            self.detections.setdefault(
                rec.target_id,
                {
                    "t_s": t_s,
                    "robot": rec.robot_id,
                    "x_m": rec.x_m,
                    "y_m": rec.y_m,
                    "step": rec.step,
                },
            )
        elif isinstance(rec, TargetRecord):
            self.registry.setdefault(
                rec.target_id, {"t_s": t_s, "node": rec.node_id, "reported_by": rec.reported_by}
            )
        elif isinstance(rec, StateRecord):
            ps.state_changes += 1
        elif isinstance(rec, ReplicationRecord):
            ps.replication[rec.direction] += 1
            ps.replication_bytes += rec.bytes
        elif isinstance(rec, MapVersionRecord):
            ps.map_version = rec.version
            ps.deltas_applied = rec.deltas_applied

    def _visit_position(self, x_m: float, y_m: float, t_s: float) -> None:
        grid = self.run.config.grid
        try:
            i, j = (int(v) for v in grid.cell_of(x_m, y_m))
        except InvalidGrid:
            self.off_grid += 1
            return
        if grid.accessible[i, j]:
            for state in (self.deposits, self.waypoints):
                state.visit(i, j, t_s, 0.0)

    def _visit(self, state: CoverageState, i: int, j: int, t_s: float, k: float) -> None:
        m, n = self.shape
        if not (0 <= i < m and 0 <= j < n):
            self.off_grid += 1
            return
        state.visit(i, j, t_s, k)

    def _sample_until(self, t_s: float) -> None:
        """Take the samples due before a message at ``t_s`` changes the state."""
        prev_s = self.run.seconds(self.last_ns)
        for state, sampler in (
            (self.deposits, self.sampler),
            (self.waypoints, self.waypoint_samples),
        ):
            if sampler.due(t_s) and state.events:
                # the state is that of the previous message, unchanged since: at the
                # boundary too, unless the previous message came after it (the first sample)
                boundary = math.floor(t_s / sampler.interval_s) * sampler.interval_s
                sampler.add(state.metrics(max(boundary, prev_s)))

    def result(self) -> dict[str, Any]:
        """The summary as plain JSON-able data."""
        run = self.run
        end_s = run.seconds(self.last_ns)
        if self.deposits.events:
            source, state, sampler = "deposits", self.deposits, self.sampler
        else:
            source, state, sampler = "waypoints", self.waypoints, self.waypoint_samples
        final = state.metrics(end_s) if state.events else None
        series = list(sampler.samples)
        if final is not None and (not series or series[-1]["t_s"] < end_s):
            series.append(final)
        targets = []
        for tid in sorted(set(self.detections) | set(self.registry)):
            det, reg = self.detections.get(tid), self.registry.get(tid)
            targets.append(
                {
                    "target_id": tid,
                    "detected_s": det["t_s"] if det else None,
                    "detected_by": det["robot"] if det else None,
                    "x_m": det["x_m"] if det else None,
                    "y_m": det["y_m"] if det else None,
                    "registered_s": reg["t_s"] if reg else None,
                    "registered_at": reg["node"] if reg else None,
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
            "files": [str(f.path) for f in run.files],
            "truncated_files": [f.truncation for f in run.files if f.truncated],
            "robots": [
                self.processes[p].to_json(run) for p in sorted(self.processes) if p.startswith("robot/")
            ],
            "nodes": [
                self.processes[p].to_json(run) for p in sorted(self.processes) if p.startswith("node/")
            ],
            "metrics_source": source,
            "cells_off_grid": self.off_grid,
            "final": final,
            "series": series,
            "targets": targets,
            "t_back": {r: v for r, v in sorted(self.t_back.items())},
        }


def analyse(run: Run, sample_s: float | None = None, max_samples: int = 500) -> dict[str, Any]:
    """Read a run once and summarise it; ``sample_s`` defaults to about ``max_samples / 2``
    samples over the run's span, as the closed files' summaries give it."""
    if sample_s is None:
        from review.info import summary_info

        ends = [i.end_ns for i in map(summary_info, run.files) if i is not None and i.end_ns]
        span_s = (max(ends) - run.start_ns) / 1e9 if ends else 0.0
        sample_s = span_s / (max_samples // 2) if span_s > 0 else 0.01
    analysis = RunAnalysis(run, sample_s=sample_s, max_samples=max_samples)
    for msg in run.messages():
        analysis.add(msg)
    for f in run.files:
        analysis.processes[f.process].truncated_files += int(f.truncated)
    return analysis.result()
