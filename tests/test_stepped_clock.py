"""The stepped clock over a real Zenoh session: the agent's thread takes one tick at a time
from the runner, acknowledges each when it asks for the next, answers a repeated tick it
finished, and a stop ends a wait that is blocked on the channel."""

from __future__ import annotations

import queue
import threading

import zenoh

from protocol import keys
from protocol.messages import StepDone, Tick, decode, encode
from robot_agent.link import Link, SteppedClock
from runtime.settings import zenoh_config
from sim.mission_procs import endpoint, free_port

MISSION = "t-clock"


def _waiting(clock: SteppedClock) -> tuple[threading.Thread, list[bool]]:
    """``clock.wait()`` on a thread of its own, as the agent's; its result once it returns."""
    result: list[bool] = []
    thread = threading.Thread(target=lambda: result.append(clock.wait()))
    thread.start()
    return thread, result


def test_the_clock_takes_ticks_in_turn_acknowledges_them_and_ends_on_stop():
    stop = threading.Event()
    acks: queue.Queue[int] = queue.Queue()
    with zenoh.open(zenoh_config("peer", [endpoint(free_port())], [])) as session:
        session.declare_subscriber(
            keys.robot_step(MISSION, "r1"),
            lambda s: acks.put(decode(s.payload.to_bytes(), StepDone).step))
        ticks = session.declare_publisher(keys.clock(MISSION))
        with Link(session, MISSION, "r1", control=session) as link, \
                SteppedClock(link, 2.5, stop) as clock:
            ticks.put(encode(Tick(step=0)))
            assert clock.wait() and clock.now_s() == 0.0
            ticks.put(encode(Tick(step=1)))
            assert clock.wait() and clock.now_s() == 2.5
            assert acks.get(timeout=5) == 0  # tick 0, acknowledged on asking for tick 1

            waiter, result = _waiting(clock)
            assert acks.get(timeout=5) == 1  # tick 1, as the wait for tick 2 begins
            ticks.put(encode(Tick(step=0)))  # the runner repeats a tick finished long ago
            assert acks.get(timeout=5) in (0, 1)  # answered: a tick it has finished
            ticks.put(encode(Tick(step=2)))
            waiter.join(timeout=5)
            assert result == [True] and clock.now_s() == 5.0

            waiter, result = _waiting(clock)
            assert acks.get(timeout=5) == 2
            stop.set()  # while the wait is blocked: no tick 3 comes
            waiter.join(timeout=5)
            assert result == [False] and not waiter.is_alive()
            assert not clock.wait()  # and stays stopped
