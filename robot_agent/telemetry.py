"""The robot's live telemetry for the shore station (``keys.robot_telemetry``).

A sink of the agent's :class:`~runtime.recording.Recorder`: it reads the records the agent
makes anyway (fixes, states, exchanges, t_back, deposits) on its own writer thread and puts a
:class:`~protocol.records.RobotTelemetry` at most every ``telemetry_period_s``, with
congestion control DROP and low priority: telemetry never slows an exchange, and a message
that cannot go is lost, not queued (the next one says everything again). A USV publishes
over the node radio while anything changes (and a heartbeat every ``HEARTBEAT_PERIODS``
periods); an AUV is heard only near a node, so it publishes once right after each exchange.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import zenoh

from protocol import keys
from protocol.records import (
    AlertRecord,
    DepositRecord,
    DetectionRecord,
    ExchangeRecord,
    FixRecord,
    RobotTelemetry,
    StateRecord,
    TBackRecord,
)
from runtime.recording import Entry

log = logging.getLogger(__name__)

HEARTBEAT_PERIODS = 10
"""A robot whose state does not change still says it is alive every this many periods."""


def declare_telemetry(session: zenoh.Session, mission: str, robot_id: str) -> zenoh.Publisher:
    """The publisher of a robot's telemetry: congestion control DROP, low priority."""
    return session.declare_publisher(
        keys.robot_telemetry(mission, robot_id),
        congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_LOW)


def _no_file_health() -> dict[str, Any]:
    return {}


class RobotTelemetryPublisher:
    """Builds :class:`RobotTelemetry` from the agent's records; publishes rate-limited.

    :param publisher: from :func:`declare_telemetry`; undeclared when the sink closes.
    :param file_health: the MCAP file's health as telemetry carries it
        (``Recorder.file_health``).
    """

    name = "telemetry"

    def __init__(self, publisher: zenoh.Publisher, robot_id: str, period_s: float, *,
                 at_node_only: bool = False,
                 file_health: Callable[[], dict[str, Any]] = _no_file_health) -> None:
        self.period_s = period_s
        self.at_node_only = at_node_only
        self.tick_s: float | None = None if at_node_only else period_s
        self._pub = publisher
        self._file_health = file_health
        self._now: dict[str, Any] = {"robot_id": robot_id}
        self._alerts: list[AlertRecord] = []
        self._dirty = True
        self._last_put = float("-inf")
        self._heard = False
        """Someone subscribed to the last telemetry put."""
        self.sent = 0
        self.sent_bytes = 0

    # -- Sink ------------------------------------------------------------------------------

    def write(self, entry: Entry) -> None:
        m, now = entry.message, self._now
        if isinstance(m, FixRecord):
            now.update(x_m=m.x_m, y_m=m.y_m, depth_m=m.depth_m, fix_age_s=m.age_s,
                       fix_trusted=m.trusted)
        elif isinstance(m, StateRecord):
            now.update(step=m.step, state=m.state_to, hold=m.hold,
                       holding=m.reason.removeprefix("holding: ") if m.hold else "",
                       waiting_for=m.hold.waits_for if m.hold else "")
        elif isinstance(m, AlertRecord):
            self._alerts.append(m)
        elif isinstance(m, DepositRecord):
            now.update(step=m.step, deposits=now.get("deposits", 0) + 1)
        elif isinstance(m, DetectionRecord):
            now["detections"] = now.get("detections", 0) + 1
        elif isinstance(m, TBackRecord):
            now["t_back"] = m.t_back
        elif isinstance(m, ExchangeRecord):
            refusals = 0 if m.outcome == "ok" else now.get("refusals_in_row", 0) + 1
            now.update(exchanges=now.get("exchanges", 0) + 1, last_exchange_node=m.node_id,
                       last_exchange_outcome=m.outcome, last_exchange_reason=m.reason[:200],
                       last_exchange_unix_s=entry.log_time_ns / 1e9, refusals_in_row=refusals)
            if m.outcome == "ok":
                now.update(last_ok_unix_s=entry.log_time_ns / 1e9, last_ok_step=now.get("step", 0))
            if self.at_node_only:  # heard only now, near the node
                self._dirty = True
                self._put()
                return
        else:
            return
        self._dirty = True
        if not self.at_node_only and time.monotonic() - self._last_put >= self.period_s:
            self._put()

    def tick(self) -> None:
        since = time.monotonic() - self._last_put
        if since >= self.period_s and (self._dirty or since >= HEARTBEAT_PERIODS * self.period_s
                                       or self._newly_heard()):
            self._put()

    def flush(self) -> None: ...

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):  # a session closed early: nothing to undo
            self._pub.undeclare()

    # -- internals -------------------------------------------------------------------------

    def _newly_heard(self) -> bool:
        """The last telemetry went to no one and a subscriber (the station) is there now: the
        station subscribes once it sees the robot's token, after the robot said where it
        starts, and a robot waiting (a stepped clock, a hold) would say it again only at
        its next heartbeat. An AUV is not heard away from the nodes, subscriber or not."""
        return not self.at_node_only and not self._heard and self._matching()

    def _matching(self) -> bool:
        try:
            # zenoh-python 1.x returns a MatchingStatus (its stub says bool)
            return bool(self._pub.matching_status.matching)  # type: ignore[attr-defined]
        except zenoh.ZError:  # a closed session at shutdown
            return False

    def _put(self) -> None:
        self._heard = self._matching()
        msg = RobotTelemetry(time_unix_s=time.time(), alerts=self._alerts, **self._now,
                             **self._file_health())
        payload = msg.model_dump_json().encode()
        self._last_put, self._dirty, self._alerts = time.monotonic(), False, []
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:  # best effort: a closed session at shutdown, no route
            log.debug("telemetry not sent: %s", exc)
            return
        self.sent += 1
        self.sent_bytes += len(payload)
