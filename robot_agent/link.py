"""The agent's Zenoh side: the exchange query, its liveliness token, and the two clocks.

``RealTimeClock`` lets the agent poll its vehicle every ``poll_s`` and reports progress;
``SteppedClock`` follows the mission runner's ticks (``keys.clock``): the agent takes one step
per tick and acknowledges a tick (``keys.robot_step``) when it asks for the next, so a whole
multiprocess mission runs in lockstep as the batch simulator does.
"""

from __future__ import annotations

import threading

import zenoh

from protocol import keys
from protocol.messages import StepDone, Tick, WireError, decode, encode


class Link:
    def __init__(self, session: zenoh.Session, mission: str, robot_id: str) -> None:
        self.session = session
        self.mission = mission
        self.robot_id = robot_id
        self._step_pub = session.declare_publisher(
            keys.robot_step(mission, robot_id), congestion_control=zenoh.CongestionControl.BLOCK)
        self._token: zenoh.LivelinessToken | None = None

    def announce(self) -> None:
        """Declare the liveliness token: the agent is ready."""
        self._token = self.session.liveliness().declare_token(
            keys.robot_alive(self.mission, self.robot_id))

    def exchange(self, node_id: str, payload: bytes, timeout_s: float) -> bytes | None:
        """The node's reply payload, or None if none came within ``timeout_s``."""
        for reply in self.session.get(keys.exchange(self.mission, node_id, self.robot_id), payload=payload,
                                      timeout=timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def progress(self, step: int) -> None:
        self._step_pub.put(encode(StepDone(robot_id=self.robot_id, step=step)))

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        self._step_pub.undeclare()


class RealTimeClock:
    """Poll the vehicle every ``poll_s`` wall seconds; report each step reached."""

    def __init__(self, link: Link, poll_s: float, stop: threading.Event) -> None:
        self.link, self.poll_s, self.stop = link, poll_s, stop

    def wait(self) -> bool:
        return not self.stop.wait(self.poll_s)

    def stepped(self, step: int) -> None:
        self.link.progress(step)


class SteppedClock:
    """Simulated time ``tick * step_s``: enough per tick for the vehicle to reach the next
    cell, so one tick is one step (DESIGN.md, simulation semantics)."""

    def __init__(self, link: Link, step_s: float, stop: threading.Event) -> None:
        self.link, self.step_s, self.stop = link, step_s, stop
        self._tick = -1  # the latest tick published
        self._taken = -1  # the tick the agent works on
        self._acked = -1  # the latest tick it finished
        self._cond = threading.Condition()
        self._sub = link.session.declare_subscriber(keys.clock(link.mission), self._on_tick)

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
            threading.Thread(target=self.link.progress, args=(lost_ack,), daemon=True).start()

    def now_s(self) -> float:
        return max(0, self._taken) * self.step_s

    def wait(self) -> bool:
        """Acknowledge the tick in hand and block for the next; False once stopped."""
        if self._taken > self._acked:
            self.link.progress(self._taken)
            self._acked = self._taken
        with self._cond:
            while self._tick <= self._taken:
                if self.stop.is_set():
                    return False
                self._cond.wait(timeout=0.2)
            self._taken += 1
        return not self.stop.is_set()

    def stepped(self, step: int) -> None:
        """Progress is acknowledged tick by tick in :meth:`wait`."""

    def close(self) -> None:
        self._sub.undeclare()
