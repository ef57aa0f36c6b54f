"""One exchange's conversation with a node (``robot_agent.link`` sends each attempt): the
request sent again, with the same identity, while the node answers "busy", until an answer,
a refusal or the exchange timeout; what the agent records of it. The agent's state (its
ledger, map and t_back) is the agent's: it builds the request and settles the reply."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Literal, cast

from protocol.limits import MAX_CALLER_TIMEOUT_S
from protocol.messages import Code, ExchangeReply, ExchangeRequest, WireError, decode, encode
from protocol.records import ExchangeEnd
from robot_agent.link import Attempt, Link

Outcome = Literal["ok", "refused", "error", "timeout"]


@dataclass(frozen=True)
class Asked:
    """How an exchange went, for its record."""

    outcome: Outcome
    reason: str
    reply: ExchangeReply | None
    ended: ExchangeEnd
    last: Attempt
    """The last attempt (its reply's bytes, its time in flight)."""
    payload: bytes
    """The last request sent."""
    latency_s: float
    route_wait_s: float
    token_wait_s: float | None
    probes: int
    busy: int


def ask(link: Link, node_id: str, req: ExchangeRequest, timeout_s: float,
        stop: threading.Event) -> Asked:
    """Exchange ``req`` with ``node_id`` within ``timeout_s``, asking again while it is busy."""
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    backoff_s = 0.05
    busy = probes = 0
    route_wait_s = 0.0
    token_wait_s: float | None = None
    while True:
        # The node learns how long this attempt waits (the rest of the exchange timeout):
        # a query still queued there after that is dropped, not executed unseen.
        wait_s = min(max(0.1, deadline - time.monotonic()), MAX_CALLER_TIMEOUT_S)
        payload = encode(req.model_copy(update={"timeout_s": round(wait_s, 3)}))
        attempt = link.exchange(node_id, payload, wait_s)
        route_wait_s += attempt.route.wait_s
        probes += attempt.route.probes
        if token_wait_s is None and attempt.route.token_s is not None:
            token_wait_s = route_wait_s - attempt.route.wait_s + attempt.route.token_s
        raw = attempt.reply
        reply: ExchangeReply | None = None
        outcome: Outcome
        reason = ""
        ended: ExchangeEnd
        if raw is None:
            # before the timeout when the route died in flight (Link.exchange)
            assert attempt.ended != "reply", "a reply without a payload"
            ended = attempt.ended
            outcome, reason = "timeout", (f"no reply after {time.monotonic() - t0:.1f} s "
                                          f"(timeout {timeout_s:g} s): "
                                          f"{ended.replace('_', ' ')}")
        else:
            try:
                reply = decode(raw, ExchangeReply)
                outcome, reason = reply.outcome, reply.reason
                ended = ("acked" if outcome == "ok" else
                         "busy" if reply.code == Code.BUSY else cast(ExchangeEnd, outcome))
            except WireError as exc:
                outcome, reason, ended = "error", f"unreadable reply: {exc}", "error"
        # "busy" (the node's queue is full, or it is still on this robot's previous,
        # timed-out query) is the node asking to be asked again: the same request, with
        # the same identity, so that it is applied at most once whichever attempt lands.
        if reply is None or reply.code != Code.BUSY or time.monotonic() + backoff_s >= deadline:
            break
        busy += 1
        if stop.wait(backoff_s):
            break
        backoff_s = min(2 * backoff_s, 0.4)
    return Asked(outcome=outcome, reason=reason, reply=reply, ended=ended, last=attempt,
                 payload=payload, latency_s=time.monotonic() - t0, route_wait_s=route_wait_s,
                 token_wait_s=token_wait_s, probes=probes, busy=busy)
