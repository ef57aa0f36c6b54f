"""The node server's work, in stages, so that no broken or hostile peer can stall the exchange
of the others:

1. **Ingress** (Zenoh's callbacks, :mod:`node_server.ingress`): bounded, deadline-aware,
   answers ``oversized``, ``busy`` and ``superseded`` at once.
2. **Admission** (its own stage, :mod:`node_server.admission`): the pure checks, cheapest
   first; a refused request is answered here and never reaches the state.
3. **State** (its own stage): admitted exchanges, status, sync answers and peers' replicas,
   in the order admitted; a delta is durable (SQLite, fsync) before it is acknowledged.

**Egress** (:mod:`node_server.egress`) publishes what the state produced: replication
(:mod:`node_server.replication`) and the recordings.

No stage reads another stage's state: admission answers a refusal with the map version the
state stage published last (:attr:`NodeServer.map_version`), and the counts both stages keep
are behind their own lock (:class:`~node_server.state.ExchangeCounts`). Any unexpected
exception while handling a query is answered ``internal`` and logged once per kind of failure
(then counted), so a bug is visible without a traceback per query; an exception outside the
handling of one query ends its stage, and so the process (``node_server.process``).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from node_server import memory
from node_server.admission import Admission, AdmittedExchange, AdmittedReplica, Refusal
from node_server.config import NodeConfig
from node_server.egress import Egress, OnceLog
from node_server.ingress import Ingress, Pending
from node_server.refusals import RefusalLog, refused_by_node
from node_server.replication import Replication
from node_server.state import NodeState, refusal_reply
from protocol import keys
from protocol.foxglove_records import map_grid
from protocol.messages import (
    Code,
    ExchangeReply,
    Replica,
    StatusRequest,
    SyncRequest,
    encode,
)
from protocol.records import ExchangeRecord, MapVersionRecord, TargetRecord, topic
from runtime.lifecycle import STAGE_POLL_S
from runtime.recording import Recorder

log = logging.getLogger("node_server")

TRIM_AFTER_BYTES = 16 * 1024 * 1024


class NodeServer:
    """The stages of one node over ``state``; ``session`` gives the node's current Zenoh
    session. Building one starts nothing: the owner (``node_server.process``) declares the
    queryables onto :attr:`ingress` and runs :meth:`run_admission`, :meth:`run_state` and
    ``egress.run`` as its stages."""

    def __init__(self, config: NodeConfig, state: NodeState, recorder: Recorder,
                 session: Callable[[], zenoh.Session], refusals: RefusalLog) -> None:
        self.config = config
        self.refusals = refusals
        """Who was refused what, by identity (``node_server.refusals``)."""
        self.state = state
        self.recorder = recorder
        self.mission = state.mission.mission
        self.node_id = config.node_id
        self.limits = state.limits
        self.admission = Admission(state.mission, self.node_id, state.fleet, self.limits)
        self.ingress = Ingress(self.limits, self.node_id, self.mission)
        self.failures = OnceLog()
        self.egress = Egress(self.failures)
        self.replication = Replication(self.mission, self.node_id, sorted(self.admission.peers),
                                       config.anti_entropy_s, config.anti_entropy_fanout,
                                       session, self.ingress, self.egress, recorder,
                                       self.failures)
        self._work: queue.Queue[tuple[Pending, Any]] = queue.Queue(self.limits.state_queue)
        self.map_version = state.version.count()
        """The state's map version as the state stage published it last (an int: read by
        the admission stage without a lock)."""
        self._last_map_record = 0.0
        self._map_dirty = True
        self._trimmed_at_bytes = 0
        self._trimmed_s = 0.0
        self._trim_again_s: float | None = None

    def _topic(self, kind: str) -> str:
        return topic("node", self.node_id, kind)

    # -- stage 2: admission ------------------------------------------------------------------

    def run_admission(self, stop: threading.Event) -> None:
        """Take from the ingress, decide, answer refusals, pass on the admitted."""
        while not stop.is_set():
            p = self.ingress.take(STAGE_POLL_S)
            if p is None:
                continue
            try:
                decided = self._admit(p)
                if isinstance(decided, AdmittedExchange):
                    p.caller_budget(decided.request.timeout_s)
                if isinstance(decided, Refusal):
                    if self.ingress.serve(p):  # unless superseded or given up meanwhile
                        self._refuse(p, decided)
                    continue
                if self.ingress.expired(p):  # its budget is known, or it was superseded
                    continue
                try:
                    self._work.put_nowait((p, decided))
                except queue.Full:
                    if self.ingress.serve(p):
                        self._refuse(p, Refusal(Code.BUSY, f"node {self.node_id} is busy: "
                                                           f"{self._work.qsize()} requests "
                                                           f"admitted"))
            except Exception as exc:  # a bug must not leave the query unanswered
                self.failures.failed(f"admitting a {p.kind}", exc)
                if self.ingress.serve(p):
                    self._refuse(p, Refusal(Code.INTERNAL, f"node {self.node_id} failed on "
                                                           f"this {p.kind}: "
                                                           f"{type(exc).__name__}"))

    def _admit(self, p: Pending) -> Any:
        raw = p.raw if p.raw is not None else _payload(p.query)
        p.raw = raw
        waited = time.monotonic() - p.arrived_s
        if p.kind == "exchange":
            return self.admission.exchange(p.key, raw, waited, time.time())
        if p.kind == "status":
            return self.admission.status(raw)
        if p.kind == "sync":
            return self.admission.sync(raw)
        return self.admission.replica(p.key, raw, time.time())

    def _refuse(self, p: Pending, r: Refusal) -> None:
        if r.code == Code.IDENTITY:
            refused_by_node(self.refusals, p.kind, p.key, r.reason)
        try:
            if p.query is None:
                log.warning("node %s: ignored a %s on %s: %s: %s", self.node_id, p.kind, p.key,
                            r.code.value, r.reason)
                return
            if p.kind == "exchange":
                self.state.counts.add(r.outcome)
                reply = refusal_reply(self.node_id, r, self.map_version)
                payload = encode(reply)
                self._reply(p, payload)
                self._record_exchange(p, r.request, reply, len(payload))
            elif p.kind == "status":
                self._reply(p, encode(self.state.status_error(r)))
            else:
                self._reply(p, encode(self.state.sync_error(r)))
        finally:
            self.ingress.done(p)

    def _reply(self, p: Pending, payload: bytes) -> None:
        assert p.query is not None
        self.ingress.done(p)  # before the reply: the robot may send its next at once
        try:
            key = p.key if p.kind == "exchange" else (
                keys.status if p.kind == "status" else keys.sync)(self.mission, self.node_id)
            p.query.reply(key, payload)  # the concrete key, never the wildcard
        except zenoh.ZError as exc:  # its session closed (reopened after a stall)
            log.debug("node %s: a reply on %s was not sent: %s", self.node_id, p.key, exc)
        finally:
            p.query.drop()

    # -- stage 3: the state ------------------------------------------------------------------

    def run_state(self, stop: threading.Event) -> None:
        """Serve the admitted requests in order; ask the peers for what this node lacks."""
        while not stop.is_set():
            wait_s = self.replication.tick(self.state.sync_request)
            try:
                p, decided = self._work.get(timeout=min(STAGE_POLL_S, wait_s))
            except queue.Empty:
                self._maybe_record_map()
                self._maybe_trim()
                continue
            if self.ingress.serve(p):  # it may have waited behind a slow state too long
                self._serve(p, decided)
            self._maybe_record_map()

    def _serve(self, p: Pending, decided: Any) -> None:
        """What the state does with an admitted request."""
        try:
            if p.kind == "exchange":
                self._exchange(p, decided)
            elif p.kind == "status":
                assert isinstance(decided, StatusRequest)
                counts = self.ingress.stats()
                status = self.state.status(decided).model_copy(update={
                    **{k: counts[k] for k in ("oversized", "busy", "dropped", "superseded")},
                    **self.replication.stats(), "refused": self.refusals.counts()})
                self._reply(p, encode(status))
            elif p.kind == "sync":
                assert isinstance(decided, SyncRequest)
                self.replication.answered()
                self._reply(p, encode(self.state.sync_answer(decided)))
            else:
                self._take_replica(p, decided)
            self.ingress.done(p)
        except Exception as exc:  # a bug must not stop the node serving the others
            self.failures.failed(f"serving a {p.kind}", exc)
            if p.query is not None:
                self._refuse(p, Refusal(Code.INTERNAL, f"node {self.node_id} failed on this "
                                                       f"{p.kind}: {type(exc).__name__}"))
            else:
                self.ingress.done(p)

    def _exchange(self, p: Pending, adm: AdmittedExchange) -> None:
        out = self.state.exchange(adm)
        payload = encode(out.reply)
        self._reply(p, payload)
        self._record_exchange(p, out.request, out.reply, len(payload))
        if out.new_deltas or out.new_sightings:
            self.replication.push(Replica(
                mission=self.mission, node_id=self.node_id, deltas=out.new_deltas,
                sightings=out.new_sightings, reports=out.new_reports))
            self._changed(bool(out.new_sightings))

    def _take_replica(self, p: Pending, adm: AdmittedReplica) -> None:
        new_d, new_s, _ = self.state.take_replica(adm)
        self.replication.received(p.kind, p.size, adm, new_d, bool(new_d or new_s))
        if new_d or new_s:
            self._changed(bool(new_s))

    def _record_exchange(self, p: Pending, request: dict, rep: ExchangeReply, bytes_down: int
                         ) -> None:
        rec = ExchangeRecord(
            side="node", robot_id=str(request.get("robot_id", p.robot)), node_id=self.node_id,
            exchange_id=rep.exchange_id, outcome=rep.outcome, reason=rep.reason,
            request=request, reply=rep.model_dump(mode="json"), bytes_up=p.size,
            bytes_down=bytes_down, latency_s=time.monotonic() - p.arrived_s,
            map_version=rep.map_version)
        self.egress.emit(lambda: self.recorder.record(self._topic("exchange"), rec))

    def _changed(self, targets_changed: bool) -> None:
        st = self.state
        self.map_version = st.version.count()
        registry = st.registry()
        recs: list[tuple[str, Any]] = [(self._topic("map_version"), MapVersionRecord(
            node_id=self.node_id, version=self.map_version, deltas_applied=len(st.deltas),
            robots_seen=sorted(st.robots_seen), targets=len(registry)))]
        if targets_changed:
            recs += [(self._topic("target"), TargetRecord(
                node_id=self.node_id, target_id=t.target_id, x_m=t.x_m, y_m=t.y_m,
                reported_by=t.reported_by, first_detected_step=t.first_step)) for t in registry]

        def job() -> None:
            for t, r in recs:
                self.recorder.record(t, r)
        self.egress.emit(job)
        self._map_dirty = True

    def _maybe_trim(self) -> None:
        """When idle after a burst (more than ``TRIM_AFTER_BYTES`` of queries since the last
        trim), give the freed heap back to the OS, at most once a second; and once more five
        seconds later, when the burst's buffers and links are gone."""
        now = time.monotonic()
        seen = self.ingress.bytes_seen
        burst = seen - self._trimmed_at_bytes > TRIM_AFTER_BYTES
        if (burst and now - self._trimmed_s > 1.0) or (
                self._trim_again_s is not None and now >= self._trim_again_s):
            self._trim_again_s = now + 5.0 if burst else None
            self._trimmed_at_bytes, self._trimmed_s = seen, now
            self.egress.emit(memory.trim)  # on the egress stage: never in the way of an exchange

    def _maybe_record_map(self, force: bool = False) -> None:
        now = time.monotonic()
        if self._map_dirty and (force or now - self._last_map_record >= self.config.map_record_s):
            self._last_map_record = now
            self._map_dirty = False
            grid = map_grid(self.state.map, self.state.mission.grid, time.time_ns())
            self.egress.emit(lambda: self.recorder.record(self._topic("map"), grid))

    def finish(self) -> None:
        """On the way out, once the stages have ended: the last map, then what egress holds."""
        self._maybe_record_map(force=True)
        self.egress.drain()


def _payload(query: zenoh.Query | None) -> bytes:
    return query.payload.to_bytes() if query is not None and query.payload is not None else b""
