"""The robot agent's process: its one composition root, on :class:`runtime.lifecycle.Lifecycle`.

Configure opens, in order, the Zenoh session to the nodes (and a simulated mission's control
session), the recorder with its live telemetry sink, the link, the clock, the vehicle adapter
and the agent; each is entered into ``parts`` and closed in reverse: the agent seals its
ledger, the adapter lets the vehicle go, and the recorder (whose telemetry sink publishes on
the session) is closed before the session.

Activate starts the vehicle (:meth:`robot_agent.agent.Agent.start`: connect, read its state,
check the start, only then take control) on the main thread, keeping systemd informed of a
slow start, and then the mission loop as the stage ``agent``. The recorder's writer threads
and the MAVLink reader are supervised as stages too: if any of them dies, the process ends
with ``EXIT_STAGE_DIED`` and a journal line naming it, and the watchdog is fed only while
all of them are alive and the mission loop goes round. The stages are ``agent``, ``mavlink
reader`` (a MAVLink vehicle), ``sink-mcap`` and ``sink-telemetry`` (with ``telemetry_period_s``):
the names ``debug_kill_stage`` takes, as in every process on :mod:`runtime.lifecycle`.

READY=1 goes out once the agent is up, also when it waits for a person (an operator's arm,
a handover after a failsafe); STATUS= says what it waits for, and changes with it.
"""

from __future__ import annotations

import logging
import math
import threading
import time

from adapters.base import StartCancelled, Startup, VehicleAdapter
from adapters.sim import ScaledClock, SimTarget, SimVehicle
from protocol.config import MissionConfig
from protocol.records import MissionRecord, topic
from robot_agent.agent import Agent, Clock
from robot_agent.config import AgentConfig
from robot_agent.link import (
    ROUTE_WAIT_S,
    Link,
    RealTimeClock,
    SteppedClock,
    control_session,
    node_session,
)
from robot_agent.telemetry import RobotTelemetryPublisher, declare_telemetry
from runtime.lifecycle import Lifecycle
from runtime.settings import zenoh_config
from runtime.sinks import BATCH_LINGER_S
from runtime.systemd import Watchdog, notify_extend_timeout, notify_status

log = logging.getLogger(__name__)

STARTUP_EXTEND_S = 30.0
"""While the vehicle starts, each progress report asks systemd for this much more time."""
STARTUP_NOTIFY_S = 1.0
"""At most one EXTEND_TIMEOUT_USEC per this many seconds."""
MCAP_STAGE = "sink-mcap"
"""The stage name of the recorder's MCAP writer (the live sinks' are their threads')."""
STALL_MARGIN_S = 10.0
"""The mission loop may block this long beyond its longest call (an exchange's attempts)
before the process counts as stalled and stops feeding the watchdog."""


class RobotAgentProcess(Lifecycle):
    """``robot-agent``: one vehicle's process.

    :param doc: the mission document as loaded (recorded as the first message).
    """

    name = "robot-agent"

    def __init__(self, config: AgentConfig, mission: MissionConfig, doc: dict,
                 stop: threading.Event, *, watchdog: Watchdog | None = None) -> None:
        super().__init__(stop, watchdog=watchdog, kill_stage=config.debug_kill_stage)
        self.config = config
        self.mission = mission
        self.doc = doc
        self.agent: Agent | None = None
        self._status = ""
        self._last_startup_notify = -math.inf
        self._stall_s = config.exchange_attempts * (
            config.exchange_timeout_s + 2 * ROUTE_WAIT_S) + STALL_MARGIN_S

    @property
    def who(self) -> str:
        return f"robot {self.config.robot_id}"

    def on_configure(self) -> None:
        cfg, mission = self.config, self.mission
        conf = zenoh_config("client", [], cfg.connect, cfg.zenoh_config)
        session = self.parts.enter_context(node_session(conf, self.who, links=len(cfg.connect)))
        control = self.parts.enter_context(control_session(cfg.sim_control, self.who))
        recorder = cfg.open_recorder(mission.mission)
        self.parts.callback(recorder.close)
        recorder.record(topic("robot", cfg.robot_id, "mission"), MissionRecord(
            process="robot", process_id=cfg.robot_id, mission=mission.mission,
            mission_config=self.doc, started_unix_s=time.time()))
        if cfg.telemetry_period_s is not None:
            auv = cfg.mavlink is not None and cfg.adapter == "mavlink" \
                and cfg.mavlink.profile == "auv"
            recorder.add_sink(RobotTelemetryPublisher(
                declare_telemetry(session, mission.mission, cfg.robot_id), cfg.robot_id,
                cfg.telemetry_period_s, at_node_only=auv, file_health=recorder.file_health),
                max_items=1000, max_bytes=4 * 2**20, linger_s=BATCH_LINGER_S)
        mcap, *live = recorder.workers
        self.stages.watch(MCAP_STAGE, mcap.thread)  # its thread is named after the file
        for worker in live:
            self.stages.watch(worker.thread.name, worker.thread)
        link = self.parts.enter_context(Link(session, mission.mission, cfg.robot_id,
                                             control=control))
        clock, adapter = self._vehicle(link, session)
        self.parts.callback(adapter.close)
        self.agent = Agent(cfg, mission, adapter, link, clock, recorder, stop=self.stop)
        self.parts.callback(self.agent.shutdown)

    def _vehicle(self, link: Link, session) -> tuple[Clock, VehicleAdapter]:
        """The agent's clock and its vehicle adapter, as the settings say."""
        cfg, mission = self.config, self.mission
        if cfg.adapter == "mavlink":
            assert cfg.mavlink is not None, "checked at load"
            # Only a MAVLink vehicle's agent loads pymavlink (~10 MB resident).
            from adapters.mavlink import MavlinkAdapter

            # One fix-age limit: the agent's decides trust, the adapter's drives its log.
            mav = cfg.mavlink.model_copy(update={"max_fix_age_s": cfg.max_fix_age_s})
            return (RealTimeClock(link, cfg.poll_s, self.stop),
                    MavlinkAdapter(mav, mission, robot_id=cfg.robot_id, zenoh_session=session))
        s = cfg.sim
        assert s is not None, "checked at load"
        if cfg.clock == "stepped":
            stepped = self.parts.enter_context(
                SteppedClock(link, step_s(mission, s.speed_m_s), self.stop))
            return stepped, sim_vehicle(cfg, stepped.now_s)
        return (RealTimeClock(link, cfg.poll_s, self.stop),
                sim_vehicle(cfg, ScaledClock(s.time_scale, time.monotonic)))

    def on_activate(self) -> None:
        agent = self._agent()
        startup = Startup(stop=self.stop, progress=self._starting,
                          accept_radius_m=agent.accept_radius_m, watch=self.stages.watch)
        try:
            agent.start(startup)
        except StartCancelled as exc:
            log.info("%s: %s", self.who, exc)
            return
        self.stages.start("agent", agent.run_mission)

    def _starting(self, doing: str) -> None:
        """Progress of a slow start (a cold vehicle's EKF takes minutes): feed the watchdog
        while every stage so far lives, extend systemd's start timeout, so that it does not
        restart us in a loop; a stage that died (the MAVLink reader) ends the start."""
        self.stages.check()
        self.watchdog.ping()
        now = time.monotonic()
        if now - self._last_startup_notify >= STARTUP_NOTIFY_S:
            self._last_startup_notify = now
            notify_extend_timeout(STARTUP_EXTEND_S, f"{self.who} starting: {doing}")

    def healthy(self) -> bool:
        """The mission loop goes round (a loop stuck in a call would not)."""
        agent = self._agent()
        return time.monotonic() - agent.beat_s < self._stall_s

    def ready_status(self) -> str:
        self._status = self._status_text()
        return self._status

    def tick(self) -> None:
        text = self._status_text()
        if text != self._status:
            self._status = text
            notify_status(text)
            log.info("%s", text)

    def _status_text(self) -> str:
        waiting = self._agent().waiting_for
        return f"{self.who} waiting for {waiting}" if waiting else f"{self.who} monitoring"

    def _agent(self) -> Agent:
        assert self.agent is not None, "configured"
        return self.agent


def step_s(mission: MissionConfig, speed_m_s: float) -> float:
    """Simulated seconds per stepped tick: time to cross one cell diagonally, with margin."""
    return 1.01 * math.sqrt(2) * mission.cell_m / speed_m_s


def sim_vehicle(config: AgentConfig, clock) -> SimVehicle:
    """The sim adapter (``[sim]``) on ``clock``."""
    s = config.sim
    assert s is not None, "checked at load"
    return SimVehicle(start_x_m=s.start_x_m, start_y_m=s.start_y_m, speed_m_s=s.speed_m_s,
                      clock=clock, noise_m=s.noise_m, seed=config.seed,
                      targets=[SimTarget(target_id=t.id, x_m=t.x_m, y_m=t.y_m) for t in s.targets],
                      sensor_range_m=s.sensor_range_m)
