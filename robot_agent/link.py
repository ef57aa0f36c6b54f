"""The agent's Zenoh side: the exchange query, its liveliness token, and the two clocks.

The link to the nodes comes and goes as at sea (a node is reachable only near it): an
exchange starts only once a route to the node exists, that is once the node's liveliness
token is seen, within ``route_wait_s``; without one no query is sent into the dead link.
A query whose reply does not come loses nothing: the deltas stay in the ledger for the next
node. Tokens are "last seen" marks, not life or death: a node out of range is not dead.

A simulated mission may give the agent a second session, ``control``, to the runner (its
stepped clock, the step reports, the robot's positions): the simulator's plumbing, which
stays up while the link to the nodes is down.

``RealTimeClock`` lets the agent poll its vehicle every ``poll_s`` and reports progress;
``SteppedClock`` follows the mission runner's ticks (``keys.clock``): the agent takes one step
per tick and acknowledges the last tick granted (``keys.robot_step``) when it asks for the
next, so a whole multiprocess mission keeps the batch simulator's order of exchanges.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import zenoh

from protocol import keys
from protocol.limits import MAX_SEQ
from protocol.messages import Fix, StatusRequest, StepDone, Tick, WireError, decode, encode
from runtime.security import Permissions, checked_get
from runtime.settings import open_session, session_closed_quietly, zenoh_config

log = logging.getLogger(__name__)

ROUTE_WAIT_S = 3.0
"""How long an exchange waits for a route to its node: a link that has just come up needs
the client's reconnection (Zenoh's retry period, at most 1 s) and the node's token."""
PROBE_S = 0.3
"""Timeout of the first status probe, doubled at each unanswered one. The node's token alone
is not a route: a client still holds its last router (until the lease, 1 s in a netns
mission) and sees the node's token through it, over a link already gone; a status reply is.
A probe into a dead link ends when the lease closes it. Doubling, because a loaded node
answers late: at load average 100 on two cores a fixed 0.3 s went unanswered through whole
3 s route waits at live nodes (measured: docs/MISSIONS.md)."""


FINALIZED_EARLY_S = 0.1
"""A query whose reply stream ends this much before its timeout was finalized by Zenoh: its
connection closed under it (the route died in flight), not the timeout."""


LinkEnd = Literal["reply", "no_token", "no_probe_answer", "no_reply", "route_died"]
"""How one :meth:`Link.exchange` ended (``protocol.records.ExchangeEnd`` explains each)."""


@dataclass(frozen=True)
class RouteWait:
    """How one route wait (:meth:`Link.wait_route`) went."""

    ok: bool
    token_s: float | None
    """From the start of the wait until the node's token was seen (0: already seen); None:
    not seen within the wait."""
    wait_s: float
    probes: int
    """Status probes sent (each into the route the token stood for)."""


@dataclass(frozen=True)
class Attempt:
    """One :meth:`Link.exchange`: the node's reply payload (None: no reply) and why it ended."""

    reply: bytes | None
    ended: LinkEnd
    route: RouteWait
    in_flight_s: float | None
    """How long the query was out (None: none was sent, no route)."""


class Link:
    def __init__(self, session: zenoh.Session, mission: str, robot_id: str,
                 control: zenoh.Session | None = None, route_wait_s: float = ROUTE_WAIT_S
                 ) -> None:
        self.session = session
        self.control = control if control is not None else session
        self.mission = mission
        self.robot_id = robot_id
        self.route_wait_s = route_wait_s
        self.permissions = Permissions.of("robot", mission, robot_id)
        """What the fleet ACL lets this robot do: a query it forbids fails here, loudly."""
        self.last_seen: dict[str, float] = {}
        """Node id -> when its token was last seen (monotonic s); ``inf`` while it is."""
        self._cond = threading.Condition()
        self._has_position = control is not None
        self._step_pub: zenoh.Publisher | None = None
        self._position_pub: zenoh.Publisher | None = None
        self._nodes: zenoh.Subscriber | None = None
        self._tokens: list[zenoh.LivelinessToken] = []
        self.route: RouteWait | None = None
        """How the latest :meth:`wait_route` went (for the exchange record)."""

    def open(self) -> Link:
        """Declare what the link uses on its sessions: the step and position publishers and
        the subscriber to the nodes' tokens (whose history fills :attr:`last_seen`). Building
        a Link declares nothing; its owner opens it and :meth:`close` undeclares it all."""
        block = zenoh.CongestionControl.BLOCK
        self._step_pub = self.control.declare_publisher(
            keys.robot_step(self.mission, self.robot_id), congestion_control=block)
        if self._has_position:
            self._position_pub = self.control.declare_publisher(
                keys.robot_position(self.mission, self.robot_id), congestion_control=block)
        self._nodes = self.session.liveliness().declare_subscriber(
            keys.node_alive(self.mission, keys.ANY), self._on_node, history=True)
        return self

    def __enter__(self) -> Link:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_node(self, sample: zenoh.Sample) -> None:
        node_id = keys.id_in(str(sample.key_expr), "node")
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.last_seen[node_id] = float("inf")
            else:
                self.last_seen[node_id] = time.monotonic()
            self._cond.notify_all()

    def announce(self) -> None:
        """Declare the liveliness token: the agent is ready (also to the runner, on the
        control session)."""
        key = keys.robot_alive(self.mission, self.robot_id)
        self._tokens = [s.liveliness().declare_token(key)
                        for s in {id(self.session): self.session, id(self.control): self.control
                                  }.values()]

    def wait_route(self, node_id: str, timeout_s: float) -> bool:
        """True once a route to ``node_id`` exists: its token is seen and it answers a status
        probe (``PROBE_S``, doubling); False after ``timeout_s``. How it went is kept in
        :attr:`route`."""
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        probe_s = PROBE_S
        probe = encode(StatusRequest(mission=self.mission))
        token_s: float | None = None
        probes = 0

        def done(ok: bool) -> bool:
            self.route = RouteWait(ok=ok, token_s=token_s, wait_s=time.monotonic() - t0,
                                   probes=probes)
            return ok

        while True:
            with self._cond:
                waited = False
                while self.last_seen.get(node_id) != float("inf"):
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return done(False)
                    self._cond.wait(left)
                    waited = True
            if token_s is None:
                token_s = time.monotonic() - t0 if waited else 0.0
            # A plain get: an unanswered probe is expected here, not a fault to log.
            timeout = max(0.05, min(probe_s, deadline - time.monotonic()))
            probes += 1
            for reply in self.session.get(keys.status(self.mission, node_id), payload=probe,
                                          timeout=timeout):
                if reply.ok is not None:
                    return done(True)
            probe_s *= 2
            if time.monotonic() >= deadline:
                return done(False)

    def at(self, x_m: float, y_m: float) -> None:
        """Where the vehicle is (a trusted fix): for a simulated mission's link driver, sent
        only while one listens (a loopback mission's runner does not: a message a tick)."""
        if self._position_pub is not None and _listened(self._position_pub):
            self._position_pub.put(encode(Fix(x_m=x_m, y_m=y_m, age_s=0.0)))

    def exchange(self, node_id: str, payload: bytes, timeout_s: float) -> Attempt:
        """Send the exchange once a route to the node exists (``route_wait_s``; without one
        nothing is sent) and wait for the reply within ``timeout_s``; say how it ended.

        A query whose route dies in flight ends then, not at ``timeout_s``: Zenoh (1.10)
        finalizes every query pending on a connection when that connection closes, the event
        that also takes the node's token away (measured, tests/test_agent_dead_link.py). A
        node killed closes it at once; a link taken down or a node frozen (SIGSTOP) closes it
        only at the lease the node announces (1 s in a netns mission, otherwise
        ``runtime.settings.LEASE_MS``, 2 s): until then the node's token stays too, so nothing
        here could tell it sooner."""
        routed = self.wait_route(node_id, self.route_wait_s)
        route = self.route if self.route is not None else RouteWait(routed, None, 0.0, 0)
        if not routed:
            log.info("%s: no route to node %s in %.1f s: no exchange", self.robot_id, node_id,
                     self.route_wait_s)
            return Attempt(None, "no_token" if route.token_s is None else "no_probe_answer",
                           route, None)
        key = keys.exchange(self.mission, node_id, self.robot_id)
        t0 = time.monotonic()
        for reply in checked_get(self.session, key, who=f"robot {self.robot_id}",
                                 timeout_s=timeout_s, payload=payload,
                                 permissions=self.permissions):
            if reply.ok is not None:
                return Attempt(reply.ok.payload.to_bytes(), "reply", route,
                               time.monotonic() - t0)
        in_flight_s = time.monotonic() - t0
        early = in_flight_s < timeout_s - FINALIZED_EARLY_S
        return Attempt(None, "route_died" if early else "no_reply", route, in_flight_s)

    def progress(self, step: int, no_exchange_before: int | None = None) -> None:
        """Say the agent finished ``step`` (to a simulated mission's runner), and the tick
        before which it will not exchange, if it knows one (``StepDone``); nothing once
        closed (a repeated tick's answer may race the shutdown)."""
        if self._step_pub is not None:
            self._step_pub.put(encode(StepDone(robot_id=self.robot_id, step=step,
                                               no_exchange_before=no_exchange_before)))

    def close(self) -> None:
        """Undeclare what :meth:`open` and :meth:`announce` declared, in reverse order."""
        for token in self._tokens:
            token.undeclare()
        self._tokens = []
        for declared in (self._nodes, self._position_pub, self._step_pub):
            if declared is not None:
                declared.undeclare()
        self._nodes = self._position_pub = self._step_pub = None


def _listened(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``pub`` (zenoh's stubs type the status as a bool)."""
    status: object = pub.matching_status
    return bool(getattr(status, "matching", status))


def node_session(conf: zenoh.Config, who: str, links: int = 1
                 ) -> contextlib.AbstractContextManager[zenoh.Session]:
    """The session to the nodes' routers (``links``: how many nodes it may reach, each link
    one that can die silently, ``runtime.settings.link_threads``), whose close may time out
    while the link is down (the client reconnecting): ``session_closed_quietly``."""
    return session_closed_quietly(conf, who, links=links)


@contextlib.contextmanager
def control_session(endpoints: list[str], who: str) -> Iterator[zenoh.Session | None]:
    """The session to a simulated mission's runner (``AgentConfig.sim_control``), or None."""
    if not endpoints:
        yield None
        return
    with open_session(zenoh_config("client", [], endpoints), f"{who} (control)") as session:
        yield session


class RealTimeClock:
    """Poll the vehicle every ``poll_s`` wall seconds; report each step reached."""

    def __init__(self, link: Link, poll_s: float, stop: threading.Event) -> None:
        self.link, self.poll_s, self.stop = link, poll_s, stop

    def wait(self) -> bool:
        return not self.stop.wait(self.poll_s)

    def stepped(self, step: int, steps_to_report: float) -> None:
        self.link.progress(step)


class SteppedClock:
    """Simulated time ``tick * step_s``: enough per tick for the vehicle to reach the next
    cell, so one tick is one step (docs/SPEC.md, simulation semantics).

    The runner may grant several ticks at once (a tick published lets the robot take every
    tick up to it): the agent takes them one after the other and acknowledges only the last,
    when it would wait, with the tick before which it will not exchange (``StepDone``)."""

    def __init__(self, link: Link, step_s: float, stop: threading.Event) -> None:
        self.link, self.step_s, self.stop = link, step_s, stop
        self._tick = -1  # the latest tick published
        self._taken = -1  # the tick the agent works on
        self._acked = -1  # the latest tick it finished
        self._quiet: int | None = None  # no exchange before this tick (None: no bound yet)
        self._acked_quiet: int | None = None  # the bound sent with the latest acknowledgement
        self._cond = threading.Condition()
        self._sub: zenoh.Subscriber | None = None

    def open(self) -> SteppedClock:
        """Subscribe to the runner's ticks (building the clock declares nothing)."""
        self._sub = self.link.control.declare_subscriber(keys.clock(self.link.mission),
                                                         self._on_tick)
        return self

    def __enter__(self) -> SteppedClock:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _on_tick(self, sample: zenoh.Sample) -> None:
        try:
            tick = decode(sample.payload.to_bytes(), Tick).step
        except WireError:
            return
        with self._cond:
            lost_ack = self._acked if 0 <= tick <= self._acked else None
            self._tick = max(self._tick, tick)
            self._cond.notify_all()
        if lost_ack is not None:  # the runner repeats a tick we finished: say so again
            threading.Thread(target=self.link.progress, args=(lost_ack, self._acked_quiet),
                             daemon=True).start()

    def now_s(self) -> float:
        return max(0, self._taken) * self.step_s

    def wait(self) -> bool:
        """Take the next tick granted; if there is none, first acknowledge the tick in hand,
        then block for one. False once stopped."""
        with self._cond:
            granted = self._tick > self._taken
        if not granted and self._taken > self._acked:
            self._acked_quiet = self._quiet
            self.link.progress(self._taken, self._quiet)
            self._acked = self._taken
        with self._cond:
            while self._tick <= self._taken:
                if self.stop.is_set():
                    return False
                self._cond.wait(timeout=0.2)
            self._taken += 1
        return not self.stop.is_set()

    def stepped(self, step: int, steps_to_report: float) -> None:
        """Step ``step`` ended in the tick in hand: the robot's next exchange is at least
        ``steps_to_report`` steps away, each a tick at least (a vehicle held takes ticks
        without steps). Progress is acknowledged in :meth:`wait`."""
        self._quiet = self._taken + int(min(steps_to_report, MAX_SEQ - self._taken))

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
