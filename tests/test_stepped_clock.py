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
            ticks.put(encode(Tick(step=0)))  # the runner repeats a tick finished long ago
            ticks.put(encode(Tick(step=2)))
            assert clock.wait() and clock.now_s() == 5.0
            assert [acks.get(timeout=5) for _ in range(2)] == [1, 1]  # and again, for the repeat

            ended: list[bool] = []
            waiter = threading.Thread(target=lambda: ended.append(clock.wait()))
            waiter.start()  # blocked on the channel: no tick 3 comes
            assert acks.get(timeout=5) == 2
            stop.set()
            waiter.join(timeout=5)
            assert ended == [False] and not waiter.is_alive()
            assert not clock.wait()  # and stays stopped
