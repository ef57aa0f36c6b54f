"""The stepped clock over a real Zenoh session: the agent's thread takes the ticks the runner
grants one at a time, acknowledges the last granted, with the bound of its next exchange, when
it asks for the next, answers a repeated tick it finished, and a stop ends a wait that is
blocked on the channel; the runner grants up to the earliest tick a robot may exchange at."""

from __future__ import annotations

import math
import queue
import threading

import zenoh

from protocol import keys
from protocol.limits import MAX_SEQ
from protocol.messages import StepDone, Tick, decode, encode
from robot_agent.link import Link, SteppedClock
from runtime.settings import zenoh_config
from sim.mission_procs import endpoint, free_port
from sim.mission_steps import Progress

MISSION = "t-clock"


def _waiting(clock: SteppedClock) -> tuple[threading.Thread, list[bool]]:
    """``clock.wait()`` on a thread of its own, as the agent's; its result once it returns."""
    result: list[bool] = []
    thread = threading.Thread(target=lambda: result.append(clock.wait()))
    thread.start()
    return thread, result


def test_the_clock_takes_ticks_in_turn_acknowledges_them_and_ends_on_stop():
    stop = threading.Event()
    acks: queue.Queue[StepDone] = queue.Queue()
    with zenoh.open(zenoh_config("peer", [endpoint(free_port())], [])) as session:
        session.declare_subscriber(keys.robot_step(MISSION, "r1"),
                                   lambda s: acks.put(decode(s.payload.to_bytes(), StepDone)))
        ticks = session.declare_publisher(keys.clock(MISSION))
        with Link(session, MISSION, "r1", control=session) as link, \
                SteppedClock(link, 2.5, stop) as clock:
            ticks.put(encode(Tick(step=0)))
            assert clock.wait() and clock.now_s() == 0.0
            waiter, result = _waiting(clock)
            ack = acks.get(timeout=5)  # tick 0, as the wait for tick 1 begins: no bound yet
            assert (ack.step, ack.no_exchange_before) == (0, None)
            ticks.put(encode(Tick(step=1)))
            waiter.join(timeout=5)
            assert result == [True] and clock.now_s() == 2.5
            clock.stepped(1, 2)  # the agent's next exchange: two steps away at least

            waiter, result = _waiting(clock)
            ack = acks.get(timeout=5)
            assert (ack.step, ack.no_exchange_before) == (1, 3)
            ticks.put(encode(Tick(step=0)))  # the runner repeats a tick finished long ago
            assert acks.get(timeout=5).step in (0, 1)  # answered: a tick it has finished
            ticks.put(encode(Tick(step=3)))  # ticks 2 and 3 at once
            waiter.join(timeout=5)
            assert result == [True] and clock.now_s() == 5.0
            clock.stepped(2, math.inf)  # it never exchanges again
            assert clock.wait() and clock.now_s() == 7.5  # tick 3 was granted: no wait
            clock.stepped(3, math.inf)

            waiter, result = _waiting(clock)
            ack = acks.get(timeout=5)  # tick 2 was never acknowledged: only the last granted
            assert (ack.step, ack.no_exchange_before) == (3, MAX_SEQ)
            stop.set()  # while the wait is blocked: no tick 4 comes
            waiter.join(timeout=5)
            assert result == [False] and not waiter.is_alive()
            assert not clock.wait()  # and stays stopped


class _Sample:
    def __init__(self, done: StepDone) -> None:
        self.payload = self
        self._raw = encode(done)

    def to_bytes(self) -> bytes:
        return self._raw


def test_the_runner_grants_up_to_the_earliest_tick_a_robot_may_exchange_at():
    progress = Progress(MISSION, ["r1", "r2", "r3"])
    for robot, bound in (("r1", 9), ("r2", 7), ("r3", MAX_SEQ)):
        progress._on(_Sample(StepDone(robot_id=robot, step=4, no_exchange_before=bound)))
    assert progress.wait_all(4, 0.0) and progress.horizon(4) == 7
    progress._on(_Sample(StepDone(robot_id="r2", step=5)))  # no bound: the next tick only
    assert progress.horizon(4) == 5
    progress.drop("r2")
    assert progress.horizon(4) == 9
    progress._on(_Sample(StepDone(robot_id="r1", step=9, no_exchange_before=3)))  # stale bound
    assert progress.horizon(9) == 10  # never a tick already granted
