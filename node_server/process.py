"""The node-server process: its composition root (``runtime.lifecycle``).

:class:`NodeProcess` opens, in order, the store, the recorder (and the node's first record,
its :class:`~protocol.records.MissionRecord`), the telemetry sink, and the Zenoh session with
what is declared on it; it runs the stages (admission, state, egress, stall watch) and closes
everything in reverse: the stages end first, then the last map is recorded and egress drained
while the session is still open, then the session, the telemetry sink (before the session it
published on is gone for good), the recorder, the store.

A node that did not run for longer than its lease reopens its session, with the same state
(``runtime.stall``: Zenoh 1.10.2's routers do not reliably learn again a router that resumes
after its links expired): the supervision loop closes the session's part and opens a new one;
the stages run on, and queries of the old session are forgotten (their callers gave up).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import zenoh

from node_server.config import NodeConfig
from node_server.refusals import name_links, watch_refusals
from node_server.server import NodeServer
from node_server.state import NodeState
from node_server.store import Store
from node_server.telemetry import NodeTelemetryPublisher
from protocol import keys
from protocol.config import MissionConfig
from protocol.records import MissionRecord, topic
from runtime.lifecycle import Lifecycle
from runtime.security import LoginRefused
from runtime.settings import announced_lease_s, session_closed_quietly
from runtime.sinks import BATCH_LINGER_S
from runtime.stall import StallWatch
from runtime.systemd import Watchdog

log = logging.getLogger("node_server")

STALL_SHARE = 1.0
"""A stall longer than this share of the node's lease has expired its links at every peer
(each expires it a lease after the last message it heard): then the node reopens its
session. Shorter stalls may expire some too (measured: a 1.4 s freeze under a 2 s lease);
they are not taken for one, because a reopen is not free: closing a session with a link
that died with a reply unsent waits Zenoh's 10 s close timeout, and under a netns mission
(1 s lease, the runner on Unix sockets) the reopened node was not reached again."""
STALL_TICKS = 8
"""The stall watch looks this many times per stall threshold (0.25 s at a 2 s lease): a
stall is found within an eighth of the threshold of its end, and a pause of seven eighths
of it can already count as one."""
REOPEN_WAIT_S = 10.0
"""How long a reopen tries again to open its session. Zenoh releases a closed session's
listeners after ``close()`` returns (measured: the same port refused as in use right after,
under load), and the node's own ports are what it had: a node that exits there is lost."""


class NodeProcess(Lifecycle):
    """One node server, from its settings to its exit status (:meth:`run`).

    :param document: the mission file as read (recorded in the MissionRecord).
    :param open_store: opens the node's store (its errors reach the caller of :meth:`run`).
    """

    name = "node-server"

    def __init__(self, stop: threading.Event, config: NodeConfig, mission: MissionConfig,
                 document: dict[str, Any], open_store: Any, conf: zenoh.Config, *,
                 watchdog: Watchdog | None = None) -> None:
        super().__init__(stop, watchdog=watchdog, kill_stage=config.debug_kill_stage)
        self.config, self.mission, self.document = config, mission, document
        self._open_store, self._conf = open_store, conf
        self.lease_s = announced_lease_s(conf)
        threshold_s = STALL_SHARE * self.lease_s
        # the watch wakes the supervision loop, which reopens the session (tick)
        self.stall = StallWatch(threshold_s, tick_s=threshold_s / STALL_TICKS,
                                on_stall=self.stages.wake)
        self._session: zenoh.Session | None = None
        self._wire: contextlib.ExitStack | None = None
        """The session and what is declared on it: closed and opened again after a stall."""
        self._serving: contextlib.ExitStack | None = None
        """The queryables, the replica subscriber and the liveliness token: closed first, on
        the way out or before a reopen, so that no new query arrives."""
        self.server: NodeServer | None = None
        self.telemetry: NodeTelemetryPublisher | None = None

    def session(self) -> zenoh.Session:
        """The current session (the stages ask each time: it is replaced after a stall)."""
        if self._session is None:
            raise zenoh.ZError("the node's session is not open")
        return self._session

    # -- the lifecycle -----------------------------------------------------------------------

    def on_configure(self) -> None:
        cfg, parts = self.config, self.parts
        store: Store = parts.enter_context(contextlib.closing(self._open_store()))
        state = NodeState(self.mission, cfg.node_id, cfg.fleet, store, self.mission.limits)
        recorder = parts.enter_context(cfg.open_recorder(self.mission.mission))
        recorder.record(topic("node", cfg.node_id, "mission"), MissionRecord(
            process="node", process_id=cfg.node_id, mission=self.mission.mission,
            mission_config=self.document, started_unix_s=time.time()))
        # before the session opens: Zenoh's log of what its access control refused
        refusals = watch_refusals(cfg.node_id, self._conf)
        self.server = NodeServer(cfg, state, recorder, self.session, refusals)
        if cfg.telemetry_period_s is not None:
            self.telemetry = NodeTelemetryPublisher(
                self.mission.mission, cfg.node_id, cfg.telemetry_period_s, recorder=recorder,
                refusals=refusals, map_version=state.version.count(),
                deltas_applied=len(state.deltas))
            worker = recorder.add_sink(self.telemetry, max_items=1000, max_bytes=4 * 2**20,
                                       linger_s=BATCH_LINGER_S)
            parts.callback(recorder.remove_sink, worker)
        parts.callback(self._close_wire)
        parts.callback(self.server.finish)  # before the session closes: egress publishes
        self._open_wire()

    def on_activate(self) -> None:
        server, stop = self.server, self.stop
        assert server is not None
        self.stages.start("stall-watch", lambda: self.stall.run(stop))
        self.stages.start("admission", lambda: server.run_admission(stop))
        self.stages.start("state", lambda: server.run_state(stop))
        self.stages.start("egress", lambda: server.egress.run(stop))
        self._serve()

    def on_deactivate(self) -> None:
        if self._serving is not None:
            self._serving.close()

    def tick(self) -> None:
        if self.stall.stalled.is_set() and not self.stop.is_set():
            self._reopen()

    def ready_status(self) -> str:
        return f"node {self.config.node_id} serving"

    # -- the session -------------------------------------------------------------------------

    def _open_wire(self) -> None:
        cfg = self.config
        wire = contextlib.ExitStack()
        # Every robot of the fleet and every peer may vanish from this router at once.
        links = len(cfg.fleet) + len(cfg.connect)
        self._session = wire.enter_context(
            session_closed_quietly(self._conf, f"node {cfg.node_id}", links=links))
        name_links(self._session)  # the refusal log names refused sessions by their links
        if self.telemetry is not None:
            self.telemetry.bind(self._session)
            wire.callback(self.telemetry.unbind)
        self._wire = wire

    def _serve(self) -> None:
        """Declare what the node serves on the current session."""
        server, session = self.server, self.session()
        assert server is not None
        m, me = self.mission.mission, self.config.node_id
        held: list[zenoh.Query] = []

        def offer(kind: str, query: zenoh.Query) -> None:
            # Resumed from a stall: this session is being replaced, and a robot that reached
            # it again must not start an exchange on it, to see the exchange die in flight.
            # The query is held unanswered, and ends (at the robot) when the session closes.
            if self.stall.stalled_now():
                held.append(query)
                return
            server.ingress.offer_query(kind, query)

        serving = contextlib.ExitStack()
        for d in (session.declare_queryable(keys.exchange(m, me, keys.ANY),
                                            lambda q: offer("exchange", q)),
                  session.declare_queryable(keys.status(m, me), lambda q: offer("status", q)),
                  session.declare_queryable(keys.sync(m, me), lambda q: offer("sync", q)),
                  session.declare_subscriber(keys.replica(m, keys.ANY),
                                             server.replication.on_replica),
                  session.liveliness().declare_token(keys.node_alive(m, me))):
            serving.callback(_undeclare, d)
        self._serving = serving
        log.info("node %s serving %s", me, keys.exchange(m, me, keys.ANY))

    def _close_wire(self) -> None:
        if self._serving is not None:
            self._serving.close()
        if self._wire is not None:
            self._wire.close()
        self._session = None

    def _reopen(self) -> None:
        assert self.server is not None
        self._close_wire()
        self.server.ingress.clear()
        log.warning("node %s did not run for %.1f s, longer than %g x its lease of %g s: its "
                    "session is reopened so that its peers learn it again", self.config.node_id,
                    self.stall.take(), STALL_SHARE, self.lease_s)
        deadline = time.monotonic() + REOPEN_WAIT_S
        while True:
            try:
                self._open_wire()
                break
            except LoginRefused as exc:
                if time.monotonic() >= deadline:
                    raise
                if self.stop.wait(0.1):
                    return  # ending: nothing to serve
                log.info("node %s: reopening its session: %s", self.config.node_id, exc)
        self._serve()


def _undeclare(declared: Any) -> None:
    with contextlib.suppress(zenoh.ZError):
        declared.undeclare()
