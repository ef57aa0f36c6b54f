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

from typing import Literal, NamedTuple

from pydantic import BaseModel

from pheromone.errors import InvalidGrid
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
from review.coverage import CoverageState
from review.process_stats import ExchangeView, ProcessStats, swarm_exchanges
from review.reader import LogMessage, Run
from review.results import CoverageMetrics, RunSummary, TargetTimeline, TBackPoint
from review.sampler import Sampler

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


class Detection(NamedTuple):
    """A target's first detection."""

    t_s: float
    step: int
    robot: str
    x_m: float
    y_m: float


class Registration(NamedTuple):
    """A target's first entry in a node's registry."""

    t_s: float
    step: int
    node: str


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
        self.keeps_series = max_samples > 0
        """False (``max_samples`` 0): no series, only the final metrics; each sample costs a
        pass over the grid (about 1.5 ms at 200 x 200) and a mission of 2000 steps takes about
        a thousand."""
        self.sampler: Sampler[CoverageMetrics] = Sampler(sample_steps, max_samples)
        self.waypoint_samples: Sampler[CoverageMetrics] = Sampler(sample_steps, max_samples)
        self.processes: dict[str, ProcessStats] = {}
        for f in run.files:
            ps = self._process(f.process)
            ps.files += 1
        self.detections: dict[str, Detection] = {}
        self.registry: dict[str, Registration] = {}
        self.t_back: dict[str, list[TBackPoint]] = {}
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
        log_ns = msg.log_time_ns
        ps = self._process(msg.file.process)
        ps.messages[msg.schema] += 1
        if ps.first_ns is None:
            ps.first_ns = log_ns
        ps.last_ns = log_ns
        if msg.schema not in DECODED or (rec is None and self._needless(msg)):
            if log_ns > self.last_ns:  # most messages: kept cheap
                self.last_ns = log_ns
            return
        t_s = self.run.seconds(log_ns)
        if rec is None:
            rec = msg.decode(ExchangeView if msg.schema == "ExchangeRecord" else None)
        record_step = step_of(rec)
        if record_step is not None:
            self._advance(record_step)
        self.last_ns = max(self.last_ns, log_ns)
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
            ps.count_exchange(rec)
        elif isinstance(rec, TBackRecord):
            self.t_back.setdefault(rec.robot_id, []).append(
                TBackPoint(
                    step=step, t_s=t_s, report=rec.report, p_back=rec.p_back, k=rec.k, t_back=rec.t_back
                )
            )
        elif isinstance(rec, DetectionRecord):
            seen = self.detections.get(rec.target_id)
            # the first by log time, then step: steps are each robot's own count, which do not
            # order robots in real time nor an agent whose state directory was lost
            if seen is None or (t_s, rec.step) < (seen.t_s, seen.step):
                self.detections[rec.target_id] = Detection(t_s, rec.step, rec.robot_id, rec.x_m, rec.y_m)
        elif isinstance(rec, TargetRecord):
            self.registry.setdefault(rec.target_id, Registration(t_s, step, rec.node_id))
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
        if self.keeps_series:
            t_s = self.run.seconds(self.last_ns)
            for state, sampler in ((self.deposits, self.sampler),
                                   (self.waypoints, self.waypoint_samples)):
                at = sampler.due(self.step, step)
                if at is not None and state.visits and (state is self.deposits
                                                        or not self.deposit_records):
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
    def source(self) -> tuple[Literal["deposits", "waypoints"], CoverageState, Sampler[CoverageMetrics]]:
        """The visits coverage is computed from: deposits (ground truth), else waypoints
        (both with the robots' starts)."""
        if self.deposit_records or not self.waypoint_records:
            return "deposits", self.deposits, self.sampler
        return "waypoints", self.waypoints, self.waypoint_samples

    def result(self) -> RunSummary:
        """The summary of what was fed so far."""
        run = self.run
        end_s = run.seconds(self.last_ns)
        end_step = self.step
        source, state, sampler = self.source
        final = state.metrics(end_step, end_s) if state.visits else None
        over_mission = state.over_mission(end_step, end_s) if state.visits else None
        series = list(sampler.samples)
        if final is not None and (not series or series[-1].step < end_step):
            series.append(final)
        cfg = run.config
        return RunSummary(
            mission=run.mission,
            label=run.label,
            law=cfg.law,
            t_back_setting=cfg.t_back,
            start_unix_s=run.start_ns / 1e9,
            duration_s=end_s,
            steps=end_step,
            files=[str(f.path) for f in run.files],
            truncated_files=[f.truncation for f in run.files if f.truncated],
            robots=[self.processes[p].summary(run) for p in sorted(self.processes) if p.startswith("robot/")],
            nodes=[self.processes[p].summary(run) for p in sorted(self.processes) if p.startswith("node/")],
            swarm=swarm_exchanges(self.processes),
            metrics_source=source,
            cells_off_grid=self.off_grid,
            final=final,
            idleness=over_mission,
            series=series,
            targets=[self._target(tid) for tid in sorted(set(self.detections) | set(self.registry))],
            t_back=dict(sorted(self.t_back.items())),
        )

    def _target(self, target_id: str) -> TargetTimeline:
        """A target's detection and registration side by side (either may be missing: a node's
        or a robot's log left out, or a target never reported)."""
        det, reg = self.detections.get(target_id), self.registry.get(target_id)
        return TargetTimeline(
            target_id=target_id,
            detected_step=det.step if det else None,
            detected_s=det.t_s if det else None,
            detected_by=det.robot if det else None,
            x_m=det.x_m if det else None,
            y_m=det.y_m if det else None,
            registered_step=reg.step if reg else None,
            registered_s=reg.t_s if reg else None,
            registered_at=reg.node if reg else None,
            detection_to_registry_steps=reg.step - det.step if det and reg else None,
            detection_to_registry_s=reg.t_s - det.t_s if det and reg else None,
        )

def analyse(
    run: Run,
    sample_steps: int = 1,
    max_samples: int = 500,
    start_cell: tuple[int, int] | None = None,
) -> RunSummary:
    """Read a run once and summarise it (see :class:`RunAnalysis`); the sample interval
    starts at ``sample_steps`` and doubles whenever ``max_samples`` are held (0: no series,
    only the final metrics)."""
    analysis = RunAnalysis(run, sample_steps=sample_steps, max_samples=max_samples, start_cell=start_cell)
    for msg in run.messages():
        analysis.add(msg)
    for f in run.files:
        analysis.processes[f.process].truncated_files += int(f.truncated)
    return analysis.result()
