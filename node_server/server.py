"""The node server: Zenoh wiring around :class:`Admission` and :class:`NodeState`, in three
stages, so that no broken or hostile peer can stall the exchange of the others:

1. **Ingress** (Zenoh's callbacks, :class:`Ingress`): a query larger than
   ``limits.max_message_bytes`` is answered ``oversized`` at once, unread; one that would
   overflow the bounded queue (``ingress_queue`` queries, ``ingress_queued_bytes`` bytes) is
   answered ``busy``, and so is a second exchange of a robot whose first is being served (a
   newer exchange replaces the robot's older one not yet served). A query whose caller has given
   up is dropped unanswered, wherever it waits (ingress, admission, the state's queue): after
   ``ingress_deadline_s``, or sooner after the exchange's own ``timeout_s`` (the robot's
   budget, counted from the query's receipt).
2. **Admission** (one thread, :mod:`node_server.admission`): the pure checks, cheapest first;
   a refused request is answered here and never reaches the state.
3. **State** (the main thread): admitted exchanges, status, sync answers and peers' replicas,
   in the order admitted; a delta is durable (SQLite, fsync) before it is acknowledged.

**Egress** (one more thread) publishes what the state produced: replication ``put`` with
congestion control DROP (a slow buoy link cannot stall the exchange; anti-entropy repairs what
is lost), and the recordings. Anti-entropy asks each peer on its own key, at most one sync
outstanding per peer; an answer with ``more`` is followed up with that peer only.

Any unexpected exception while handling a query is answered ``internal`` and logged once per
kind of failure (then counted), so a bug is visible without a traceback per query.
"""

from __future__ import annotations

import collections
import functools
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from node_server import memory
from node_server.admission import Admission, AdmittedExchange, AdmittedReplica, Refusal
from node_server.config import NodeConfig
from node_server.refusals import refusal_log, refused_by_node
from node_server.state import NodeState
from node_server.telemetry import NodeTelemetryPublisher, attach_telemetry
from protocol import keys
from protocol.limits import Limits
from protocol.messages import (
    Code,
    ExchangeReply,
    Message,
    Replica,
    StatusReply,
    StatusRequest,
    SyncRequest,
    encode,
)
from protocol.records import (
    ExchangeRecord,
    MapVersionRecord,
    ReplicationRecord,
    TargetRecord,
    map_grid,
    topic,
)
from runtime.recording import Recorder
from runtime.stall import StallWatch
from runtime.systemd import Watchdog, notify_ready, notify_stopping

log = logging.getLogger("node_server")

TRIM_AFTER_BYTES = 16 * 1024 * 1024


@dataclass(eq=False)  # identity: the ingress finds and removes one query among many
class Pending:
    """A query (or a peer's sample) waiting at the ingress."""

    kind: str
    """``exchange``, ``status``, ``sync``; or ``replica`` / ``sync_reply`` (no query)."""
    key: str
    size: int
    arrived_s: float
    query: zenoh.Query | None = None
    raw: bytes | None = None
    robot: str = ""
    deadline_s: float = math.inf
    """When (monotonic s) the caller gives up: ``arrived_s`` plus ``ingress_deadline_s``, or
    plus the caller's own ``timeout_s`` once its head is read, if sooner."""
    superseded: bool = False
    """A newer exchange of the same robot arrived: this one's caller gave up on it."""
    serving: bool = False
    """The state stage has begun serving it (a newer exchange of its robot is ``busy``)."""

    def caller_budget(self, timeout_s: float | None) -> None:
        """The caller said how long it waits (``ExchangeHead.timeout_s``, from receipt)."""
        if timeout_s is not None:
            self.deadline_s = min(self.deadline_s, self.arrived_s + timeout_s)


class OnceLog:
    """Log the first failure of each kind with its traceback, then only count them."""

    def __init__(self) -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def failed(self, where: str, exc: BaseException) -> None:
        what = f"{where}: {type(exc).__name__}"
        with self._lock:
            self.counts[what] += 1
            first = self.counts[what] == 1
        if first:
            log.error("%s (logged once; later ones are counted)", what, exc_info=exc)


@functools.lru_cache(maxsize=4096)
def error_payload(kind: str, node_id: str, mission: str, code: Code, reason: str,
                  exchange_id: str = "") -> bytes:
    """The error reply of a query of ``kind``: every key's reply carries a code (cached: a
    flood is answered ``busy`` with a few distinct sentences)."""
    msg: Message
    if kind == "exchange":
        msg = ExchangeReply(node_id=node_id, exchange_id=exchange_id,
                            outcome="refused" if code == Code.BUSY else "error",
                            reason=reason, code=code.value)
    elif kind == "status":
        msg = StatusReply(node_id=node_id, mission=mission, outcome="error", reason=reason,
                          code=code.value)
    else:
        msg = Replica(mission=mission, node_id=node_id, outcome="error", reason=reason,
                      code=code.value)
    return encode(msg)


class Ingress:
    """The bounded, deadline-aware queue in front of admission (stage 1)."""

    def __init__(self, limits: Limits, node_id: str, mission: str) -> None:
        self.limits = limits
        self.node_id, self.mission = node_id, mission
        self._items: collections.deque[Pending] = collections.deque()
        self._bytes = 0
        self._current: dict[str, Pending] = {}
        """Each robot's exchange in the node (queued, admitted or served): one at a time."""
        self._cond = threading.Condition()
        self.busy = self.dropped = self.oversized = self.superseded = 0
        self.bytes_seen = 0
        """Payload bytes of every query offered (a burst of them is worth a heap trim)."""

    def offer_query(self, kind: str, query: zenoh.Query) -> None:
        """Called on Zenoh's thread: queue the query or answer it at once."""
        key = str(query.key_expr)
        size = len(query.payload) if query.payload is not None else 0
        self.bytes_seen += size
        robot = key.rsplit("/", 1)[-1] if kind == "exchange" else ""
        if size > self.limits.max_message_bytes:
            self.oversized += 1
            self._answer_now(kind, query, Code.OVERSIZED,
                             f"{size} bytes, more than {self.limits.max_message_bytes}")
            return
        with self._cond:
            why = self._full(size)
            older = self._current.get(robot) if robot else None
            if not why and older is not None and older.serving:
                why = f"robot {robot} already has an exchange in flight at node {self.node_id}"
            if not why:
                if older is not None:
                    self._supersede(older)
                now = time.monotonic()
                p = Pending(kind, key, size, now, query=query, robot=robot,
                            deadline_s=now + self.limits.ingress_deadline_s)
                if robot:
                    self._current[robot] = p
                self._push(p)
            else:
                self.busy += 1
        if why:
            self._answer_now(kind, query, Code.BUSY, why)

    def _supersede(self, older: Pending) -> None:
        """A robot sends one exchange at a time, so when a newer one arrives while its older
        one is still queued or being admitted (both come at once after the node stalled), the
        robot has given up on the older: it is dropped unanswered, at once if still queued,
        else at the next stage. Left to run it would hold the robot's slot, and the query the
        robot waits for would be answered ``busy``. Called with ``_cond`` held."""
        older.superseded = True
        older.deadline_s = -math.inf
        self.superseded += 1
        if older in self._items:
            self._items.remove(older)
            self._bytes -= older.size
            self.expired(older)

    def offer_sample(self, kind: str, key: str, raw: bytes) -> bool:
        """A peer's replica or sync reply; dropped (False) when the queue is full."""
        with self._cond:
            if self._full(len(raw)):
                self.dropped += 1
                return False
            self._push(Pending(kind, key, len(raw), time.monotonic(), raw=raw))
            return True

    def _full(self, size: int) -> str:
        lim = self.limits
        if len(self._items) >= lim.ingress_queue:
            return f"node {self.node_id} is busy: {len(self._items)} queries queued"
        if self._bytes + size > lim.ingress_queued_bytes:
            return f"node {self.node_id} is busy: {self._bytes} bytes queued"
        return ""

    def _push(self, p: Pending) -> None:
        self._items.append(p)
        self._bytes += p.size
        self._cond.notify()

    def take(self, timeout_s: float) -> Pending | None:
        """The next item whose caller still waits; older queries are dropped unanswered."""
        with self._cond:
            while True:
                if not self._items and not self._cond.wait(timeout_s):
                    return None
                if not self._items:
                    return None
                p = self._items.popleft()
                self._bytes -= p.size
                if not self.expired(p):
                    return p

    def serve(self, p: Pending) -> bool:
        """The state is about to serve ``p``: False if its caller has given up (dropped as by
        :meth:`expired`); else from now on a newer exchange of its robot waits (``busy``)."""
        with self._cond:
            if self.expired(p):
                return False
            p.serving = True
            return True

    def expired(self, p: Pending) -> bool:
        """True if the caller of ``p`` has given up (``p.deadline_s`` passed): the query is then
        dropped unanswered and counted, and nothing of it is done."""
        if p.query is None or time.monotonic() <= p.deadline_s:
            return False
        with self._cond:
            self._release(p)
            if not p.superseded:
                self.dropped += 1
                log.info("node %s: dropped a %s on %s: its caller gave up %.2f s after it "
                         "arrived", self.node_id, p.kind, p.key, p.deadline_s - p.arrived_s)
        p.query.drop()  # no reply, no work
        return True

    def done(self, p: Pending) -> None:
        """The item is answered (or dropped): its robot may send its next exchange."""
        if p.robot:
            with self._cond:
                self._release(p)

    def _release(self, p: Pending) -> None:
        if self._current.get(p.robot) is p:
            del self._current[p.robot]

    def _answer_now(self, kind: str, query: zenoh.Query, code: Code, reason: str) -> None:
        try:
            query.reply(query.key_expr, error_payload(kind, self.node_id, self.mission, code,
                                                      reason))
        finally:
            query.drop()

    def stats(self) -> dict[str, int]:
        with self._cond:
            return {"queued": len(self._items), "queued_bytes": self._bytes, "busy": self.busy,
                    "dropped": self.dropped, "oversized": self.oversized,
                    "superseded": self.superseded}


class NodeServer:
    def __init__(self, config: NodeConfig, state: NodeState, session: zenoh.Session,
                 recorder: Recorder, admission: Admission | None = None,
                 telemetry: NodeTelemetryPublisher | None = None) -> None:
        self.config = config
        self.state = state
        self.session = session
        self.recorder = recorder
        self.mission = state.mission.mission
        self.node_id = config.node_id
        self.limits = state.limits
        self.admission = admission or Admission(state.mission, self.node_id, state.fleet,
                                                self.limits)
        self.ingress = Ingress(self.limits, self.node_id, self.mission)
        self._work: queue.Queue[tuple[Pending, Any]] = queue.Queue(self.limits.state_queue)
        self._egress: queue.Queue[Callable[[], None]] = queue.Queue(4096)
        self.egress_dropped = 0
        self.failures = OnceLog()
        self._peers = sorted(self.admission.peers)
        self._outstanding: set[str] = set()
        self._follow_up: set[str] = set()
        self._sync_lock = threading.Lock()
        self.sync_queries: collections.Counter[str] = collections.Counter()
        self.sync_answered = 0
        self._last_map_record = 0.0
        self._map_dirty = True
        self._trimmed_at_bytes = 0
        self._trimmed_s = 0.0
        self._trim_again_s: float | None = None
        self.refusals = refusal_log(self.node_id, session)  # who was refused what, by identity
        # live health for the shore station (issue 13); ``telemetry``: the same node's, before
        # it reopened its session
        self.telemetry = attach_telemetry(self, telemetry)

    def _topic(self, kind: str) -> str:
        return topic("node", self.node_id, kind)

    # -- the stages --------------------------------------------------------------------------

    def run(self, stop: threading.Event, stall: StallWatch | None = None) -> None:
        """Serve until ``stop`` is set, or until ``stall`` says the process stalled (its
        session is then to be reopened: ``node_server.__main__.serve``)."""
        until = stall.stalled if stall is not None else stop
        end = threading.Event()  # either of them: the stages' threads stop on it
        m, me = self.mission, self.node_id
        held: list[zenoh.Query] = []

        def offer(kind: str, query: zenoh.Query) -> None:
            # Resumed from a stall: this session is being replaced, and a robot that reached
            # it again must not start an exchange on it, to see the exchange die in flight.
            # The query is held unanswered, and ends (at the robot) when the session closes.
            if stall is not None and stall.stalled_now():
                held.append(query)
                return
            self.ingress.offer_query(kind, query)

        declared: list[Any] = [
            self.session.declare_queryable(keys.exchange(m, me, keys.ANY),
                                           lambda q: offer("exchange", q)),
            self.session.declare_queryable(keys.status(m, me), lambda q: offer("status", q)),
            self.session.declare_queryable(keys.sync(m, me), lambda q: offer("sync", q)),
            self.session.declare_subscriber(keys.replica(m, keys.ANY), self._on_replica),
        ]
        threads = [threading.Thread(target=self._admit_loop, args=(end,), daemon=True,
                                    name="admission"),
                   threading.Thread(target=self._egress_loop, args=(end,), daemon=True,
                                    name="egress")]
        for t in threads:
            t.start()
        declared.append(self.session.liveliness().declare_token(keys.node_alive(m, me)))
        log.info("node %s serving %s", me, keys.exchange(m, me, keys.ANY))
        notify_ready(f"node {me} serving")
        watchdog = Watchdog.from_env()
        next_sync = time.monotonic()
        try:
            while not (stop.is_set() or until.is_set()):
                watchdog.ping()  # only a loop that turns keeps systemd's watchdog fed
                now = time.monotonic()
                if now >= next_sync:
                    self._ask_peers(self._peers)
                    next_sync = now + self.config.anti_entropy_s
                elif self._follow_up:
                    self._ask_peers(sorted(self._follow_up))
                try:
                    p, decided = self._work.get(timeout=max(0.0, min(0.1, next_sync - now)))
                except queue.Empty:
                    self._maybe_record_map()
                    self._maybe_trim()
                    continue
                if self.ingress.serve(p):  # it may have waited behind a slow state too long
                    self._serve(p, decided)
                self._maybe_record_map()
        finally:
            end.set()
            if stop.is_set():
                notify_stopping(f"node {me} stopping")
            for d in reversed(declared):
                d.undeclare()
            self._maybe_record_map(force=True)
            for t in threads:
                t.join(timeout=2.0)
            self._drain_egress()

    def _on_replica(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if keys.id_in(key, "node") != self.node_id:
            self.ingress.offer_sample("replica", key, sample.payload.to_bytes())

    def _admit_loop(self, stop: threading.Event) -> None:
        """Stage 2: take from the ingress, decide, answer refusals, pass on the admitted."""
        while not stop.is_set():
            p = self.ingress.take(0.2)
            if p is None:
                continue
            try:
                decided = self._admit(p)
                if isinstance(decided, AdmittedExchange):
                    p.caller_budget(decided.request.timeout_s)
                if self.ingress.expired(p):  # its budget is known, or it was superseded
                    continue
                if isinstance(decided, Refusal):
                    self._refuse(p, decided)
                    continue
                try:
                    self._work.put_nowait((p, decided))
                except queue.Full:
                    self._refuse(p, Refusal(Code.BUSY, f"node {self.node_id} is busy: "
                                                       f"{self._work.qsize()} requests admitted"))
            except Exception as exc:  # a bug must not leave the query unanswered
                self.failures.failed(f"admitting a {p.kind}", exc)
                self._refuse(p, Refusal(Code.INTERNAL, f"node {self.node_id} failed on this "
                                                       f"{p.kind}: {type(exc).__name__}"))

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
                reply = self.state.refusal(r)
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
        finally:
            p.query.drop()

    def _serve(self, p: Pending, decided: Any) -> None:
        """Stage 3: what the state does with an admitted request."""
        try:
            if p.kind == "exchange":
                self._exchange(p, decided)
            elif p.kind == "status":
                assert isinstance(decided, StatusRequest)
                counts = self.ingress.stats()
                status = self.state.status(decided).model_copy(update={
                    **{k: counts[k] for k in ("oversized", "busy", "dropped", "superseded")},
                    "sync_asked": sum(self.sync_queries.values()),
                    "sync_answered": self.sync_answered, "refused": self.refusals.counts()})
                self._reply(p, encode(status))
            elif p.kind == "sync":
                assert isinstance(decided, SyncRequest)
                self.sync_answered += 1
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
            push = Replica(mission=self.mission, node_id=self.node_id, deltas=out.new_deltas,
                           sightings=out.new_sightings, reports=out.new_reports)
            self._publish(push)
            self._changed(bool(out.new_sightings))

    def _record_exchange(self, p: Pending, request: dict, rep: ExchangeReply, bytes_down: int
                         ) -> None:
        rec = ExchangeRecord(
            side="node", robot_id=str(request.get("robot_id", p.robot)), node_id=self.node_id,
            exchange_id=rep.exchange_id, outcome=rep.outcome, reason=rep.reason,
            request=request, reply=rep.model_dump(mode="json"), bytes_up=p.size,
            bytes_down=bytes_down, latency_s=time.monotonic() - p.arrived_s,
            map_version=rep.map_version)
        self._emit(lambda: self.recorder.record(self._topic("exchange"), rec))

    # -- egress --------------------------------------------------------------------------------

    def _emit(self, job: Callable[[], None]) -> None:
        try:
            self._egress.put_nowait(job)
        except queue.Full:
            self.egress_dropped += 1

    def _egress_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                job = self._egress.get(timeout=0.2)
            except queue.Empty:
                continue
            self._run_job(job)

    def _drain_egress(self) -> None:
        while True:
            try:
                job = self._egress.get_nowait()
            except queue.Empty:
                return
            self._run_job(job)

    def _run_job(self, job: Callable[[], None]) -> None:
        try:
            job()
        except Exception as exc:
            self.failures.failed("egress", exc)

    def _publish(self, push: Replica) -> None:
        def job() -> None:
            payload = encode(push)
            self.session.put(keys.replica(self.mission, self.node_id), payload,
                             congestion_control=zenoh.CongestionControl.DROP)
            self.recorder.record(self._topic("replication"), ReplicationRecord(
                node_id=self.node_id, peer_id="*", direction="sent",
                delta_ids=[f"{d.robot_id}/{d.seq}" for d in push.deltas], bytes=len(payload)))
        self._emit(job)

    # -- anti-entropy ------------------------------------------------------------------------

    def _ask_peers(self, peers: list[str]) -> None:
        """Ask each of ``peers`` without a sync outstanding for what this node lacks."""
        with self._sync_lock:
            ask = [p for p in peers if p not in self._outstanding]
            self._outstanding.update(ask)
            self._follow_up.difference_update(ask)
        if not ask:
            return
        payload = encode(self.state.sync_request())
        for peer in ask:
            self.sync_queries[peer] += 1
            key = keys.sync(self.mission, peer)

            def on_reply(reply: zenoh.Reply, key: str = key) -> None:
                ok = reply.ok
                if ok is not None:
                    self.ingress.offer_sample("sync_reply", key, ok.payload.to_bytes())

            def on_done(peer: str = peer) -> None:
                with self._sync_lock:
                    self._outstanding.discard(peer)

            try:
                self.session.get(key, zenoh.handlers.Callback(on_reply, on_done), payload=payload,
                                 timeout=max(1.0, self.config.anti_entropy_s * 4))
            except zenoh.ZError as exc:
                on_done()
                self.failures.failed("asking a peer", exc)

    def _take_replica(self, p: Pending, adm: AdmittedReplica) -> None:
        new_d, new_s, _ = self.state.take_replica(adm)
        if new_d or new_s:
            rec = ReplicationRecord(node_id=self.node_id, peer_id=adm.sender,
                                    direction="received",
                                    delta_ids=[f"{d.robot_id}/{d.seq}" for d in new_d],
                                    bytes=p.size)
            self._emit(lambda: self.recorder.record(self._topic("replication"), rec))
            self._changed(bool(new_s))
        if adm.replica.more and p.kind == "sync_reply":
            with self._sync_lock:
                self._follow_up.add(adm.sender)  # asked again once its answer is complete

    def _changed(self, targets_changed: bool) -> None:
        st = self.state
        registry = st.registry()
        recs: list[tuple[str, Any]] = [(self._topic("map_version"), MapVersionRecord(
            node_id=self.node_id, version=st.version.count(), deltas_applied=len(st.deltas),
            robots_seen=sorted(st.robots_seen), targets=len(registry)))]
        if targets_changed:
            recs += [(self._topic("target"), TargetRecord(
                node_id=self.node_id, target_id=t.target_id, x_m=t.x_m, y_m=t.y_m,
                reported_by=t.reported_by, first_detected_step=t.first_step)) for t in registry]

        def job() -> None:
            for t, r in recs:
                self.recorder.record(t, r)
        self._emit(job)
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
            self._emit(memory.trim)  # on the egress thread: never in the way of an exchange

    def _maybe_record_map(self, force: bool = False) -> None:
        now = time.monotonic()
        if self._map_dirty and (force or now - self._last_map_record >= self.config.map_record_s):
            self._last_map_record = now
            self._map_dirty = False
            grid = map_grid(self.state.map, self.state.mission.grid, time.time_ns())
            self._emit(lambda: self.recorder.record(self._topic("map"), grid))


def _payload(query: zenoh.Query | None) -> bytes:
    return query.payload.to_bytes() if query is not None and query.payload is not None else b""
