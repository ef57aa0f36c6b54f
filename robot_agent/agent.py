"""The robot agent: drives a ``VehicleAdapter`` through the FSM of :mod:`robot_agent.fsm`,
exchanges with the node servers inside the proximity gate, and records everything.

A step is one waypoint reached with a trusted fix (no older than ``max_fix_age_s``): only
then does the robot deposit (eq. 19-20) or exchange. A stale fix, or a vehicle that cannot
be commanded, holds the agent where it is until the fix is fresh again.

The start (:meth:`Agent.start`) takes control of the vehicle last: connect and read its state
(the adapter's ``start()``), check the start position against the grid and the AOI, and only
then ``take_control()``, so that a start the agent refuses leaves the vehicle as it was. The
mission (:meth:`Agent.run_mission`) is one stage of the process (``robot_agent.process``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Literal, Protocol, cast

import numpy as np

from adapters.base import (
    AdapterError,
    PositionFix,
    StartCancelled,
    Startup,
    VehicleAdapter,
    VehicleStatus,
    Waypoint,
)
from pheromone.errors import InvalidGrid
from protocol.config import MissionConfig
from protocol.foxglove_records import map_grid
from protocol.messages import (
    ExchangeReply,
    ExchangeRequest,
    Fix,
    TargetReport,
)
from protocol.records import (
    AlertKind,
    AlertRecord,
    DecisionRecord,
    DepositRecord,
    DetectionRecord,
    ExchangeRecord,
    FixRecord,
    HoldKind,
    StateRecord,
    TBackRecord,
    WaypointRecord,
    topic,
)
from robot_agent.config import AgentConfig
from robot_agent.exchange import ask
from robot_agent.fsm import REPORT, SEARCH, Brain, Plan
from robot_agent.ledger import Ledger
from robot_agent.link import Link
from robot_agent.supervision import Leg, LegSlack
from runtime.recording import Recorder

log = logging.getLogger(__name__)

GOTO_RETRY_S = 1.0
"""How often a refused waypoint is sent again."""


FsmState = Literal["search", "visit", "report"]


class Clock(Protocol):
    """The agent's clock, stepped or real time (``robot_agent.link``): one interface."""

    def wait(self) -> bool:
        """Block until the next poll (real time) or tick (stepped); False once stopped."""
        ...

    def stepped(self, step: int, steps_to_report: float) -> None:
        """Step ``step`` was reached; the next exchange is ``steps_to_report`` steps away
        at least (``Brain.steps_to_report``)."""
        ...


class AgentError(RuntimeError):
    """The agent cannot run its mission; the message says why."""


def _json_floats(values: np.ndarray | None) -> list[float | None] | None:
    if values is None:
        return None
    return [float(v) if math.isfinite(v) else None for v in values]


class Agent:
    def __init__(self, config: AgentConfig, mission: MissionConfig, adapter: VehicleAdapter,
                 link: Link, clock: Clock, recorder: Recorder,
                 stop: threading.Event | None = None) -> None:
        self.config = config
        self.stop = stop if stop is not None else threading.Event()
        self.mission = mission
        self.adapter = adapter
        self.link = link
        self.clock = clock
        self.recorder = recorder
        self.robot_id = config.robot_id
        self.grid = mission.grid
        self.brain = Brain(self.grid, mission.node_cells, mission.law, mission.t_back,
                           mission.t_back_params, mission.deposit_k,
                           np.random.default_rng(config.seed), reading=mission.reading,
                           roster=mission.roster_place(self.robot_id),
                           sector_centre=mission.sector_centre_cell
                           if mission.uses_sectors else None, water=mission.water)
        self.ledger = Ledger(self.robot_id, config.state_dir / "ledger.json", mission.deposit_k,
                             sync=config.durable_writes)
        self.accept_radius_m = config.accept_radius_m or min(self.grid.cell_m / 4,
                                                             mission.gate_radius_m / 2)
        self.initial = self.grid.initial_map()
        self.unreported: dict[str, TargetReport] = {}
        self.step = self.ledger.last_step  # a restart carries on from the last step
        self._exchanges = 0
        self._state = SEARCH
        self._holding = ""
        self._hold_kind: HoldKind | None = None
        self._off_course_tries = 0
        self.beat_s = time.monotonic()
        """When the mission loop last went round (the process's health)."""
        sup = config.supervision
        self.limits = LegSlack(min_speed_fraction=sup.min_speed_fraction, window_s=sup.window_s,
                             deadline_factor=sup.deadline_factor, grace_s=sup.grace_s,
                             aoi_slack_m=sup.aoi_slack_m)
        self.alerts: list[AlertRecord] = []
        """Every alert raised, in order (also in the journal and the recording)."""

    def _topic(self, kind: str) -> str:
        return topic("robot", self.robot_id, kind)

    @property
    def waiting_for(self) -> str:
        """Whom the agent waits for now ("" if for no one): an operator's arm, a handover."""
        return self._hold_kind.waits_for if self._hold_kind is not None else ""

    def run(self, stop: threading.Event | None = None) -> None:
        """Start and run the mission on this thread, then close the adapter (for tools and
        tests; the process runs :meth:`start` and :meth:`run_mission` as its own stages)."""
        if stop is not None:
            self.stop = stop
        try:
            self.start(Startup(stop=self.stop, accept_radius_m=self.accept_radius_m))
            self.run_mission()
        except StartCancelled as exc:
            log.info("%s: %s", self.robot_id, exc)
        finally:
            self.adapter.close()

    def start(self, startup: Startup) -> VehicleStatus:
        """Connect and read the vehicle (the adapter's ``start()``), check the start position,
        and only then take control; returns what the vehicle still waits for. Raises
        :class:`AgentError` or :class:`AdapterError` (the vehicle left as it was found),
        :class:`StartCancelled` once stopped."""
        self.adapter.start(startup)
        fix = self._start_fix(startup)
        self._start_cell(fix)
        startup.check("taking control")
        status = self.adapter.take_control()
        waiting = status.hold.waits_for if status.hold is not None else ""
        log.info("%s: started at (%.1f, %.1f) m%s", self.robot_id, fix.x_m, fix.y_m,
                 f"; waiting for {waiting}" if waiting else "")
        if not status.commandable:
            self._vehicle_held(status)
        self.link.announce()
        return status

    def _start_fix(self, startup: Startup) -> PositionFix:
        """The first fix no older than ``max_fix_age_s``, without commanding the vehicle."""
        while True:
            fix = self.adapter.position()
            if fix is not None and self.adapter.now_s() - fix.time_s <= self.config.max_fix_age_s:
                return fix
            startup.check("waiting for a trusted position fix")
            if not self.clock.wait():
                raise StartCancelled("stopped while waiting for a trusted position fix")

    def _start_cell(self, fix: PositionFix) -> tuple[int, int]:
        try:
            self.grid.cell_of(fix.x_m, fix.y_m)
        except InvalidGrid:
            raise AgentError(f"start position ({fix.x_m:.1f}, {fix.y_m:.1f}) m is outside the "
                             "grid of the AOI: move the vehicle into the area") from None
        try:
            return self.mission.start_cell("start position", fix.x_m, fix.y_m)
        except InvalidGrid as exc:
            raise AgentError(f"start position ({fix.x_m:.1f}, {fix.y_m:.1f}) m is {exc.reason}: "
                             "move the vehicle onto water of the AOI") from None

    def run_mission(self) -> None:
        """The mission loop, after :meth:`start`: until ``stop`` (SIGTERM) or ``max_steps``,
        then hold until ``stop``."""
        stop = self.stop
        fix = self._trusted_fix(stop, None)
        if fix is None:
            return
        cell = self._start_cell(fix)
        # Step 0 is the start, visited but without a deposit: the batch simulator's semantics
        # (sim.kernel); the first deposit follows the first move.
        self._detect()
        limit = self.config.max_steps
        while not stop.is_set() and (limit is None or self.step < limit):
            plan = self.brain.plan(cell)
            self._transition(plan.state, "")
            wp = self._command(plan, stop)
            if wp is None:
                return
            fix = self._trusted_fix(stop, wp)
            if fix is None:
                return
            self.step += 1
            cell = plan.cell
            if plan.state == REPORT:
                assert plan.node is not None, "a REPORT plan names its node"
                self._report(plan.node, fix)
            self.deposit(cell)
            self._detect()
            self.clock.stepped(self.step, self.brain.steps_to_report(cell))
        while self.clock.wait():  # hold: keep acknowledging the clock until stopped
            self.beat_s = time.monotonic()

    # -- moving ----------------------------------------------------------------------------

    def _command(self, plan: Plan, stop: threading.Event) -> Waypoint | None:
        """Send the plan's waypoint; while the vehicle refuses it, log and retry every
        ``GOTO_RETRY_S`` (the agent keeps its plan and its map). None once stopped."""
        if plan.state == REPORT:
            assert plan.node is not None, "a REPORT plan names its node"
            node = self.mission.nodes[plan.node]
            x, y = node.x_m, node.y_m
        else:
            x, y = (float(v) for v in self.grid.centre_of(*plan.cell))
        wp = Waypoint(x_m=x, y_m=y, depth_m=0.0, accept_radius_m=self.accept_radius_m)
        while True:
            try:
                self.adapter.goto(wp)
                break
            except AdapterError as exc:
                log.error("%s: waypoint (%.1f, %.1f) m refused: %s; retrying in %.0f s",
                          self.robot_id, x, y, exc, GOTO_RETRY_S)
                self.beat_s = time.monotonic()
                if stop.wait(GOTO_RETRY_S):
                    return None
        self.recorder.record(self._topic("waypoint"), WaypointRecord(
            robot_id=self.robot_id, step=self.step + 1, state=cast(FsmState, plan.state),
            cell_i=plan.cell[0],
            cell_j=plan.cell[1], x_m=x, y_m=y))
        p_local = _json_floats(plan.p_local)
        if plan.state == SEARCH and self.config.record_decisions and plan.chosen is not None \
                and p_local is not None:
            i, j = plan.cell[0] - (plan.chosen // 3 - 1), plan.cell[1] - (plan.chosen % 3 - 1)
            self.recorder.record(self._topic("decision"), DecisionRecord(
                robot_id=self.robot_id, step=self.step + 1, law=self.brain.law.name, cell_i=i,
                cell_j=j, p_local=p_local, p_global=_json_floats(plan.p_global),
                chosen=plan.chosen))
        return wp

    def _trusted_fix(self, stop: threading.Event, wp: Waypoint | None) -> PositionFix | None:
        """Wait for a trusted fix (at ``wp``, if given, supervising the way there); None once
        stopped. Holding for a fix or a commandable vehicle keeps the loop going round
        (``beat_s``), so the process stays healthy: a restart would not help there."""
        leg = self._leg(wp)
        paused = True  # the leg's clock starts with the first trusted fix
        while not stop.is_set():
            self.beat_s = time.monotonic()
            if not self.clock.wait():
                return None
            status = self.adapter.status()
            if not status.commandable:
                self._vehicle_held(status)
                paused = True
                continue
            fix = self.adapter.position()
            if fix is None:
                self._hold("no position fix yet", HoldKind.NO_FIX)
                continue
            age_s = self.adapter.now_s() - fix.time_s
            if age_s > self.config.max_fix_age_s:
                if self._hold_kind is not HoldKind.STALE_FIX:
                    self._record_fix(fix, age_s, trusted=False)
                self._hold(f"stale fix ({age_s:.1f} s old)", HoldKind.STALE_FIX)
                paused = True
                continue
            self._moving()
            if wp is None or math.hypot(fix.x_m - wp.x_m, fix.y_m - wp.y_m) <= wp.accept_radius_m:
                self._record_fix(fix, age_s, trusted=True)
                return fix
            if leg is not None:
                now_s = self.adapter.now_s()
                if paused:
                    leg.restart(now_s, fix.x_m, fix.y_m)
                    paused = False
                why = leg.check(now_s, fix.x_m, fix.y_m)
                if why is not None:
                    paused = self._off_course(wp, why)
        return None

    def _leg(self, wp: Waypoint | None) -> Leg | None:
        if wp is None or not self.config.supervision.enabled:
            return None
        self._off_course_tries = 0
        return Leg((wp.x_m, wp.y_m), wp.accept_radius_m, self.adapter.cruise_speed_m_s(),
                   self.mission.aoi_polygon, self.limits)

    def _off_course(self, wp: Waypoint, why: str) -> bool:
        """The vehicle is not getting to ``wp``: command it again; if that already failed,
        hold the vehicle and raise an alert. True: the leg starts afresh."""
        self._off_course_tries += 1
        if self._off_course_tries == 1:
            log.warning("%s: %s; commanding the waypoint again", self.robot_id, why)
            try:
                self.adapter.goto(wp)
                return True
            except AdapterError as exc:
                why = f"{why}; commanding it again failed: {exc}"
        else:
            why = f"{why}, again after commanding the waypoint once more"
        self._off_course_tries = 0
        try:
            self.adapter.hold(why)
            self._alert(AlertKind.OFF_COURSE,
                        f"{why}: holding the vehicle until an operator hands it back")
        except AdapterError as exc:
            self._alert(AlertKind.HOLD_FAILED, f"{why}; holding the vehicle failed too: {exc}")
        return True

    def _alert(self, kind: AlertKind, reason: str) -> None:
        """The one place alerts go: the journal at warning, an AlertRecord in the recording,
        which the live telemetry takes to the station."""
        log.warning("%s: ALERT (%s): %s", self.robot_id, kind.value, reason)
        alert = AlertRecord(robot_id=self.robot_id, step=self.step, kind=kind, reason=reason)
        self.alerts.append(alert)
        self.recorder.record(self._topic("alert"), alert)

    def _vehicle_held(self, status: VehicleStatus) -> None:
        """The vehicle is not commandable: hold; a failsafe of the vehicle that took it over
        (a fence breach's RTL) is an alert, once."""
        kind = status.hold or HoldKind.VEHICLE
        if kind is HoldKind.FAILSAFE and self._hold_kind is not HoldKind.FAILSAFE:
            self._alert(AlertKind.VEHICLE_FAILSAFE, f"the vehicle's failsafe took it over "
                        f"({status.reason}): waiting for {kind.waits_for}")
        self._hold(f"vehicle not commandable: {status.reason}", kind)

    def _hold(self, reason: str, kind: HoldKind) -> None:
        if kind is not self._hold_kind:
            log.info("%s: holding (%s): %s", self.robot_id, kind.value, reason)
            self.recorder.record(self._topic("state"), StateRecord(
                robot_id=self.robot_id, step=self.step, state_from=self._state,
                state_to=self._state, reason=f"holding: {reason}", hold=kind))
        self._holding, self._hold_kind = reason, kind

    def _moving(self) -> None:
        if self._hold_kind is not None:
            log.info("%s: moving on (was holding: %s)", self.robot_id, self._holding)
        self._holding, self._hold_kind = "", None

    def _record_fix(self, fix: PositionFix, age_s: float, trusted: bool) -> None:
        if trusted:
            self.link.at(fix.x_m, fix.y_m)  # a simulated mission's links follow the vehicle
        self.recorder.record(self._topic("fix"), FixRecord(
            robot_id=self.robot_id, x_m=fix.x_m, y_m=fix.y_m, depth_m=fix.depth_m,
            accuracy_m=fix.accuracy_m, age_s=age_s, source=fix.source, trusted=trusted))

    def _transition(self, state: str, reason: str) -> None:
        if state != self._state:
            self.recorder.record(self._topic("state"), StateRecord(
                robot_id=self.robot_id, step=self.step, state_from=self._state, state_to=state,
                reason=reason))
            self._state = state

    def deposit(self, cell: tuple[int, int]) -> None:
        """Eq. 19-20 after the step into ``cell``, recorded, and kept for the next delta. The
        record names the cell the pheromone went to: the one left under ``deposit=left``."""
        flat = self.brain.deposit(cell)
        self.ledger.deposited(flat)
        i, j = divmod(flat, self.brain.n)
        self.recorder.record(self._topic("deposit"), DepositRecord(
            robot_id=self.robot_id, step=self.step, cell_i=i, cell_j=j,
            k=self.mission.deposit_k))

    def _detect(self) -> None:
        for d in self.adapter.detections():
            if d.target_id in self.unreported:
                continue
            self.unreported[d.target_id] = TargetReport(target_id=d.target_id, x_m=d.x_m,
                                                        y_m=d.y_m, step=self.step)
            self.recorder.record(self._topic("detection"), DetectionRecord(
                robot_id=self.robot_id, target_id=d.target_id, x_m=d.x_m, y_m=d.y_m,
                step=self.step))

    # -- the exchange ----------------------------------------------------------------------

    def _report(self, node_index: int, fix: PositionFix) -> None:
        """REPORT (Algorithm 2 with delta semantics) at node ``node_index``, inside the gate."""
        node = self.mission.nodes[node_index]
        dist_m = math.hypot(fix.x_m - node.x_m, fix.y_m - node.y_m)
        if dist_m > self.mission.gate_radius_m:
            self._transition(SEARCH, f"outside the gate of {node.id} ({dist_m:.1f} m)")
            self.brain.report_failed()
            return
        self.ledger.seal(self.mission.deposit_k)
        for _ in range(self.config.exchange_attempts):
            outcome = self.exchange(node.id, fix)
            if outcome == "ok":
                self._transition(SEARCH, f"reported to {node.id}")
                return
            if outcome != "timeout":
                break
        self._transition(SEARCH, f"no exchange with {node.id}")
        self.brain.report_failed()

    def exchange(self, node_id: str, fix: PositionFix) -> str:
        """One exchange with ``node_id`` (every unacknowledged delta, the targets not yet
        reported); returns the outcome: ``ok``, ``refused``, ``error`` or ``timeout``."""
        self._exchanges += 1
        sent_targets = list(self.unreported.values())
        req = ExchangeRequest(
            mission=self.mission.mission, robot_id=self.robot_id,
            exchange_id=f"{self.robot_id}-{self._exchanges}",
            fix=Fix(x_m=fix.x_m, y_m=fix.y_m, depth_m=max(0.0, fix.depth_m),
                    accuracy_m=max(0.0, fix.accuracy_m),
                    age_s=max(0.0, self.adapter.now_s() - fix.time_s)),
            have=self.ledger.have.to_wire(), deltas=self.ledger.outgoing(), targets=sent_targets,
            t_back=self.brain.t_back if self.brain.swarm else None)
        asked = ask(self.link, node_id, req, self.config.exchange_timeout_s, self.stop)
        reply, attempt = asked.reply, asked.last
        self.recorder.record(self._topic("exchange"), ExchangeRecord(
            side="robot", robot_id=self.robot_id, node_id=node_id, exchange_id=req.exchange_id,
            outcome=asked.outcome, reason=asked.reason, request=req.model_dump(mode="json"),
            reply=reply.model_dump(mode="json") if reply is not None else None,
            bytes_up=len(asked.payload), bytes_down=len(attempt.reply or b""),
            latency_s=asked.latency_s,
            map_version=reply.map_version if reply is not None else None, ended=asked.ended,
            route_wait_s=round(asked.route_wait_s, 4),
            token_wait_s=None if asked.token_wait_s is None else round(asked.token_wait_s, 4),
            probes=asked.probes,
            in_flight_s=None if attempt.in_flight_s is None else round(attempt.in_flight_s, 4),
            busy_replies=asked.busy))
        if reply is not None and asked.outcome == "ok":
            self._settle(reply)
            for t in sent_targets:
                self.unreported.pop(t.target_id, None)
        return asked.outcome

    def _settle(self, reply: ExchangeReply) -> None:
        before = self.brain.map
        cells, values, full = self.ledger.settle(reply, self.initial)
        if full is not None:
            finite = np.isfinite(full.ravel())
            others = np.flatnonzero(finite & (full.ravel() > before.ravel()))
        else:
            others = np.unique(cells)
        self.brain.downloaded(cells, values, full)
        update = self.brain.reported(others, reply.swarm)
        if update is not None:
            self.recorder.record(self._topic("t_back"), TBackRecord(
                robot_id=self.robot_id, report=self.brain.reports, p_back=update.p_back,
                k=update.k, t_back=update.t_back,
                scheme="swarm" if self.brain.swarm else "stale" if self.brain.stale else "dynamic",
                t_back_used=update.t_back_used))
        if self.config.record_map:
            self.recorder.record(self._topic("map"),
                                 map_grid(self.brain.map, self.grid, time.time_ns()))

    def shutdown(self) -> None:
        """Seal the deposits not yet in a delta, so that a restarted agent sends them."""
        self.ledger.seal(self.mission.deposit_k)
        self.ledger.close()
