"""The node's live health for the shore station (``keys.node_telemetry``).

A sink of the node's :class:`~runtime.recording.Recorder`, like the robot's
(``robot_agent.telemetry``): it reads the exchange, replication and map-version records the
node makes anyway, on its own writer thread, and puts a :class:`~protocol.records.NodeTelemetry`
every ``telemetry_period_s`` (also the station's heartbeat of the node), congestion control
DROP and low priority, so it never slows the node's work. It says where and when each robot
was last seen at this node: all a station knows of an AUV between its visits.
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import TYPE_CHECKING, Any

import zenoh

from protocol import keys
from protocol.records import (
    ExchangeRecord,
    MapVersionRecord,
    NodeTelemetry,
    ReplicationRecord,
    RobotSeen,
)
from runtime.recording import Entry, Recorder

if TYPE_CHECKING:
    from node_server.refusals import RefusalLog
    from node_server.server import NodeServer

log = logging.getLogger(__name__)


class NodeTelemetryPublisher:
    """Builds :class:`NodeTelemetry` from the node's records; publishes every ``period_s``."""

    name = "telemetry"

    def __init__(self, session: zenoh.Session, mission: str, node_id: str, period_s: float,
                 map_version: int = 0, deltas_applied: int = 0) -> None:
        self.tick_s: float | None = period_s
        self._key = keys.node_telemetry(mission, node_id)
        self._pub = self._declare(session)
        self._now: dict[str, Any] = {"node_id": node_id, "map_version": map_version,
                                     "deltas_applied": deltas_applied}
        self._seen: dict[str, RobotSeen] = {}
        self.sent = 0
        self.sent_bytes = 0
        self.recorder: Recorder | None = None
        """Whose MCAP file's health the telemetry reports (set by ``attach_telemetry``)."""
        self.refusals: RefusalLog | None = None
        """Whose refusals by identity it reports (set by ``attach_telemetry``)."""

    def _declare(self, session: zenoh.Session) -> zenoh.Publisher:
        return session.declare_publisher(self._key, congestion_control=zenoh.CongestionControl.DROP,
                                         priority=zenoh.Priority.DATA_LOW)

    def rebind(self, session: zenoh.Session) -> None:
        """Publish on ``session`` from now on (the node reopened its session), keeping the
        counts so far."""
        old, self._pub = self._pub, self._declare(session)
        with contextlib.suppress(zenoh.ZError):
            old.undeclare()

    def write(self, entry: Entry) -> None:
        m, now = entry.message, self._now
        if isinstance(m, ExchangeRecord):
            now["exchanges"] = now.get("exchanges", 0) + 1
            if m.outcome != "ok":
                now["refusals"] = now.get("refusals", 0) + 1
            fix = m.request.get("fix") if isinstance(m.request, dict) else None
            if isinstance(fix, dict) and m.robot_id:
                # a malformed request: the node refused it, and there is nothing to show
                with contextlib.suppress(KeyError, TypeError, ValueError):
                    self._seen[m.robot_id] = RobotSeen(
                        robot_id=m.robot_id, x_m=float(fix["x_m"]), y_m=float(fix["y_m"]),
                        unix_s=entry.log_time_ns / 1e9, outcome=m.outcome)
            if m.map_version is not None:
                now["map_version"] = max(now["map_version"], m.map_version)
        elif isinstance(m, MapVersionRecord):
            now.update(map_version=m.version, deltas_applied=m.deltas_applied,
                       robots_seen=m.robots_seen, targets=m.targets)
        elif isinstance(m, ReplicationRecord):
            if m.direction == "received":
                now.update(replicas_received=now.get("replicas_received", 0) + 1,
                           last_replica_unix_s=entry.log_time_ns / 1e9)
            else:
                now["replicas_sent"] = now.get("replicas_sent", 0) + 1

    def tick(self) -> None:
        refused = self.refusals.counts() if self.refusals else {}
        msg = NodeTelemetry(time_unix_s=time.time(), last_seen=list(self._seen.values()),
                            refused=refused, **self._now,
                            **(self.recorder.file_health() if self.recorder else {}))
        # left off while empty: a station of an earlier version reads it
        payload = msg.model_dump_json(exclude=set() if refused else {"refused"}).encode()
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:  # best effort: a closed session at shutdown
            log.debug("telemetry not sent: %s", exc)
            return
        self.sent += 1
        self.sent_bytes += len(payload)

    def flush(self) -> None: ...

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._pub.undeclare()


def attach_telemetry(server: NodeServer, previous: NodeTelemetryPublisher | None = None
                     ) -> NodeTelemetryPublisher | None:
    """Publish ``server``'s health (the one call site: ``NodeServer.__init__``); None when its
    settings turn telemetry off (``telemetry_period_s = None``). ``previous``: the publisher
    of the same node before it reopened its session, moved onto the new one."""
    period_s = getattr(server.config, "telemetry_period_s", None)
    if period_s is None:
        return None
    if previous is not None:
        previous.rebind(server.session)
        return previous
    st = server.state
    publisher = NodeTelemetryPublisher(server.session, server.mission, server.node_id, period_s,
                                       map_version=st.version.count(),
                                       deltas_applied=len(st.deltas))
    publisher.recorder = server.recorder
    publisher.refusals = server.refusals
    server.recorder.add_sink(publisher, max_items=1000, max_bytes=4 * 2**20)
    return publisher

