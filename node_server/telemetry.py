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
import threading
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

log = logging.getLogger(__name__)


class NodeTelemetryPublisher:
    """Builds :class:`NodeTelemetry` from the node's records; publishes every ``period_s``
    on the session it is bound to (:meth:`bind`; none: it only counts).

    :param recorder: whose MCAP file's health the telemetry reports (None: not reported).
    :param refusals: whose refusals by identity it reports (None: not reported).
    """

    name = "telemetry"

    def __init__(self, mission: str, node_id: str, period_s: float, *,
                 recorder: Recorder | None = None, refusals: RefusalLog | None = None,
                 map_version: int = 0, deltas_applied: int = 0) -> None:
        self.tick_s: float | None = period_s
        self._key = keys.node_telemetry(mission, node_id)
        self._pub: zenoh.Publisher | None = None
        # The node binds and unbinds on its main thread (a reopened session) while the
        # recorder's writer thread puts: zenoh-python refuses to undeclare a publisher that
        # another thread is putting on ("Already borrowed"), which ended the node.
        self._pub_lock = threading.Lock()
        self._now: dict[str, Any] = {"node_id": node_id, "map_version": map_version,
                                     "deltas_applied": deltas_applied}
        self._seen: dict[str, RobotSeen] = {}
        self.sent = 0
        self.sent_bytes = 0
        self.recorder = recorder
        self.refusals = refusals

    def bind(self, session: zenoh.Session) -> None:
        """Publish on ``session`` from now on (the node opened or reopened it), keeping the
        counts so far."""
        self.unbind()
        pub = session.declare_publisher(
            self._key, congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_LOW)
        with self._pub_lock:
            self._pub = pub

    def unbind(self) -> None:
        """Stop publishing (before the session closes)."""
        with self._pub_lock:
            pub, self._pub = self._pub, None
            if pub is not None:
                with contextlib.suppress(zenoh.ZError):
                    pub.undeclare()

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
        if self._pub is None:
            return
        refused = self.refusals.counts() if self.refusals else {}
        msg = NodeTelemetry(time_unix_s=time.time(), last_seen=list(self._seen.values()),
                            refused=refused, **self._now,
                            **(self.recorder.file_health() if self.recorder else {}))
        # left off while empty: a station of an earlier version reads it
        payload = msg.model_dump_json(exclude=set() if refused else {"refused"}).encode()
        with self._pub_lock:
            if self._pub is None:  # unbound while the message was made
                return
            try:
                self._pub.put(payload)
            except zenoh.ZError as exc:  # best effort: a closed session at shutdown
                log.debug("telemetry not sent: %s", exc)
                return
        self.sent += 1
        self.sent_bytes += len(payload)

    def flush(self) -> None: ...

    def close(self) -> None:
        self.unbind()
