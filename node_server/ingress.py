"""Stage 1 of the node (Zenoh's callbacks): the bounded, deadline-aware queue in front of
admission.

A query larger than ``limits.max_message_bytes`` is answered ``oversized`` at once, unread;
one that would overflow the bounded queue (``ingress_queue`` queries, ``ingress_queued_bytes``
bytes) is answered ``busy``, and so is a second exchange of a robot whose first is being
served. A newer exchange of a robot replaces its older one not yet served, which is answered
``superseded``: its caller may still wait (an outside client, a robot that retried), and no
query the node takes is left without a reply while its caller waits. A query whose caller has
given up is dropped unanswered, wherever it waits (ingress, admission, the state's queue):
after ``ingress_deadline_s``, or sooner after the exchange's own ``timeout_s`` (the robot's
budget, counted from the query's receipt).
"""

from __future__ import annotations

import collections
import functools
import logging
import math
import threading
import time
from dataclasses import dataclass

import zenoh

from protocol.limits import Limits
from protocol.messages import Code, ExchangeReply, Message, Replica, StatusReply, encode

log = logging.getLogger("node_server")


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
    """A newer exchange of the same robot arrived: this one is answered ``superseded``."""
    serving: bool = False
    """The state stage has begun serving it (a newer exchange of its robot is ``busy``)."""
    finished: bool = False
    """Answered or dropped by the ingress itself: no stage does anything more with it."""

    def caller_budget(self, timeout_s: float | None) -> None:
        """The caller said how long it waits (``ExchangeHead.timeout_s``, from receipt)."""
        if timeout_s is not None:
            self.deadline_s = min(self.deadline_s, self.arrived_s + timeout_s)


@functools.lru_cache(maxsize=4096)
def error_payload(kind: str, node_id: str, mission: str, code: Code, reason: str,
                  exchange_id: str = "") -> bytes:
    """The error reply of a query of ``kind``: every key's reply carries a code (cached: a
    flood is answered ``busy`` with a few distinct sentences)."""
    msg: Message
    if kind == "exchange":
        msg = ExchangeReply(node_id=node_id, exchange_id=exchange_id,
                            outcome="refused" if code in (Code.BUSY, Code.SUPERSEDED) else "error",
                            reason=reason, code=code.value)
    elif kind == "status":
        msg = StatusReply(node_id=node_id, mission=mission, outcome="error", reason=reason,
                          code=code.value)
    else:
        msg = Replica(mission=mission, node_id=node_id, outcome="error", reason=reason,
                      code=code.value)
    return encode(msg)


def answer(query: zenoh.Query, payload: bytes) -> None:
    """Reply once on the query's own key and release it. A session closed meanwhile (the node
    reopened it after a stall) took the caller with it: nothing to answer, not a failure."""
    try:
        query.reply(query.key_expr, payload)
    except zenoh.ZError as exc:
        log.debug("a reply on %s was not sent: %s", query.key_expr, exc)
    finally:
        query.drop()


class Ingress:
    """The bounded, deadline-aware queue in front of admission (stage 1).

    Its condition's lock is re-entrant, and must be: :meth:`expired` and :meth:`done` take
    it, and are called both by the stages (without it) and from :meth:`take`, :meth:`serve`
    and :meth:`_supersede` (with it held)."""

    def __init__(self, limits: Limits, node_id: str, mission: str) -> None:
        self.limits = limits
        self.node_id, self.mission = node_id, mission
        self._items: collections.deque[Pending] = collections.deque()
        self._bytes = 0
        self._current: dict[str, Pending] = {}
        """Each robot's exchange in the node (queued, admitted or served): one at a time."""
        self._cond = threading.Condition(threading.RLock())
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
        replaced: Pending | None = None
        with self._cond:
            why = self._full(size)
            older = self._current.get(robot) if robot else None
            if not why and older is not None and older.serving:
                why = f"robot {robot} already has an exchange in flight at node {self.node_id}"
            if not why:
                if older is not None:
                    replaced = self._supersede(older)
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
        if replaced is not None:
            self._finish(replaced)

    def _supersede(self, older: Pending) -> Pending | None:
        """A robot sends one exchange at a time, so when a newer one arrives while its older
        one is still queued or being admitted (both come at once after the node stalled), the
        robot has given up on the older: it is answered ``superseded``, at once if still
        queued (returned, to be answered outside the lock), else at the next stage. Left to
        run it would hold the robot's slot, and the query the robot waits for would be
        answered ``busy``. Called with ``_cond`` held."""
        older.superseded = True
        self.superseded += 1
        self._release(older)
        if older in self._items:
            self._items.remove(older)
            self._bytes -= older.size
            return older
        return None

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
        """The next item whose caller still waits; the others are answered or dropped."""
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
        """The state is about to serve ``p``: False if it is done with already (as by
        :meth:`expired`); else from now on a newer exchange of its robot waits (``busy``)."""
        with self._cond:
            if self.expired(p):
                return False
            p.serving = True
            return True

    def expired(self, p: Pending) -> bool:
        """True if nothing more is to be done with ``p``: it was superseded (then answered
        ``superseded`` here), or its caller has given up (``p.deadline_s`` passed: dropped
        unanswered and counted, and nothing of it is done)."""
        if p.query is None:
            return False
        with self._cond:
            if p.finished:
                return True
            if not p.superseded and time.monotonic() <= p.deadline_s:
                return False
            self._release(p)
            if not p.superseded:
                self.dropped += 1
                log.info("node %s: dropped a %s on %s: its caller gave up %.2f s after it "
                         "arrived", self.node_id, p.kind, p.key, p.deadline_s - p.arrived_s)
        self._finish(p)
        return True

    def _finish(self, p: Pending) -> None:
        """Answer a superseded query ``superseded``; drop one whose caller gave up."""
        with self._cond:
            if p.finished:
                return
            p.finished = True
        assert p.query is not None
        if p.superseded:
            self._answer_now(p.kind, p.query, Code.SUPERSEDED,
                             f"a newer exchange of robot {p.robot} arrived at node "
                             f"{self.node_id} before this one was served")
        else:
            p.query.drop()  # no reply, no work

    def done(self, p: Pending) -> None:
        """The item is answered (or dropped): its robot may send its next exchange."""
        if p.robot:
            with self._cond:
                self._release(p)

    def _release(self, p: Pending) -> None:
        if self._current.get(p.robot) is p:
            del self._current[p.robot]

    def clear(self) -> None:
        """Forget every queued item (their session was closed: no reply can reach them)."""
        with self._cond:
            items, self._items = list(self._items), collections.deque()
            self._bytes = 0
            self._current.clear()
        for p in items:
            if p.query is not None:
                p.finished = True
                p.query.drop()

    def _answer_now(self, kind: str, query: zenoh.Query, code: Code, reason: str) -> None:
        answer(query, error_payload(kind, self.node_id, self.mission, code, reason))

    def stats(self) -> dict[str, int]:
        with self._cond:
            return {"queued": len(self._items), "queued_bytes": self._bytes, "busy": self.busy,
                    "dropped": self.dropped, "oversized": self.oversized,
                    "superseded": self.superseded}
