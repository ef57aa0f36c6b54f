"""The robots' step reports of a running mission (``keys.robot_step``): what the stepped
clock waits for before its next tick, and what the progress bar and a lost robot's report
show."""

from __future__ import annotations

import threading
import time
from contextlib import suppress
from typing import Any

import zenoh

from protocol import keys
from protocol.messages import StepDone, WireError, decode


class Progress:
    """The latest step each robot reported (``keys.robot_step``).

    One subscriber per robot, on its concrete key: under the fleet ACL a robot learns only of
    subscriptions within its own keys, and its publisher sends nothing to a wildcard one
    (declared by :meth:`subscribe`, undeclared by :meth:`close`)."""

    def __init__(self, mission: str, robots: list[str]) -> None:
        self.mission = mission
        self.steps = dict.fromkeys(robots, -1)
        self.quiet: dict[str, int | None] = dict.fromkeys(robots)
        """Each robot's latest ``StepDone.no_exchange_before`` (None: no bound)."""
        self._cond = threading.Condition()
        self._subs: list[Any] = []

    def subscribe(self, session: zenoh.Session) -> None:
        self._subs = [session.declare_subscriber(keys.robot_step(self.mission, r), self._on)
                      for r in self.steps]

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            done = decode(sample.payload.to_bytes(), StepDone)
        except WireError:
            return
        with self._cond:
            if done.robot_id in self.steps and done.step > self.steps[done.robot_id]:
                self.steps[done.robot_id] = done.step
                self.quiet[done.robot_id] = done.no_exchange_before
                self._cond.notify_all()

    def wait_all(self, step: int, timeout_s: float) -> bool:
        """True once every robot reported ``step``; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while min(self.steps.values(), default=step) < step:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def horizon(self, step: int) -> int:
        """The last tick the runner may grant at once after ``step``, every robot having
        finished it: the earliest at which one of them may exchange (its bound, or the next
        tick). No robot exchanges on the ticks before it, so each exchange still follows those
        of every earlier tick, as in lockstep (docs/SPEC.md, simulation semantics)."""
        with self._cond:
            bounds = [step + 1 if q is None else q for q in self.quiet.values()]
        return max(step + 1, min(bounds, default=step + 1))

    def drop(self, robot_id: str) -> int:
        """Stop waiting for a lost robot; the last step it reported."""
        with self._cond:
            self.quiet.pop(robot_id, None)
            last = self.steps.pop(robot_id, -1)
            self._cond.notify_all()
            return last

    def least(self) -> int:
        """The step every robot still running has reported (-1: not all have started)."""
        with self._cond:
            return min(self.steps.values(), default=-1)

    def behind(self, step: int) -> list[str]:
        with self._cond:
            return sorted(r for r, s in self.steps.items() if s < step)

    def close(self) -> None:
        subs, self._subs = self._subs, []
        for sub in subs:
            with suppress(zenoh.ZError):
                sub.undeclare()
