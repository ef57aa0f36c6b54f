"""The node's ingress after a stall, over real Zenoh: a robot's newer exchange replaces its
older one still queued, so the robot is not refused ``busy`` by a query it gave up on.

A node that was stopped (SIGSTOP, a hung disk, a loaded buoy computer) receives, when it
resumes, every query sent meanwhile at once. A robot sends one exchange at a time, so an older
query of the same robot still waiting in the queue is one whose caller has timed out; before
this, it held the robot's "one exchange in flight" slot and the newer exchange, the one the
robot waits for, was answered ``busy`` (seen as a refusal in tests/test_deploy_faults.py under
load).
"""

from __future__ import annotations

import collections
import signal
import time
from pathlib import Path

from protocol import keys
from protocol.messages import (
    ExchangeReply,
    ExchangeRequest,
    Fix,
    StatusRequest,
    WireDelta,
    decode,
    encode,
)
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-ingress", width_cells=10, height_cells=10, nodes=1, robots=1)
CELL = 5 * 12 + 5  # an interior cell of the 12 x 12 grid
BACKLOG = 40
"""Status queries sent to the stopped node ahead of the robot's (below ``ingress_queue``)."""


def test_a_robots_newer_exchange_replaces_its_older_one_queued_during_a_stall(one_node):
    fleet, swarm, n = one_node(SCENARIO)
    key = keys.exchange(SCENARIO.mission, "n01", "r01")
    d1 = WireDelta(robot_id="r01", seq=1, first_step=1, last_step=1, cells=[CELL], values=[1.0])

    def request(exchange_id: str) -> bytes:
        return encode(ExchangeRequest(mission=SCENARIO.mission, robot_id="r01",
                                      exchange_id=exchange_id, deltas=[d1],
                                      fix=Fix(x_m=n["x_m"], y_m=n["y_m"], age_s=0.1)))

    fleet.procs.freeze("n01")
    port = fleet.ports["n01"]
    try:
        # Other work queued first (status queries), as at a node that stalled with a backlog:
        # the robot's older exchange is then still waiting when its newer one arrives.
        backlog = [swarm.session.get(keys.status(SCENARIO.mission, "n01"), timeout=10,
                                     payload=encode(StatusRequest(mission=SCENARIO.mission)))
                   for _ in range(BACKLOG)]
        # The robot's first try times out against the stopped node (its query stays in the
        # node's socket); the robot then tries again with the same unacknowledged delta.
        assert swarm.query(key, request("old"), timeout_s=0.3) is None
        queued = bytes_waiting(port)
        newer = request("new")
        pending = swarm.session.get(key, payload=newer, timeout=10)
        wait_until(lambda: bytes_waiting(port) >= queued + len(newer),
                   "the newer query never reached the node's socket")
    finally:
        fleet.procs.signal("n01", signal.SIGCONT)
    replies = [r.ok.payload.to_bytes() for r in pending if r.ok is not None]
    assert all(any(r.ok is not None for r in b) for b in backlog), "a status got no reply"
    assert replies, "the newer exchange got no reply"
    reply = decode(replies[0], ExchangeReply)
    assert (reply.outcome, reply.code, reply.exchange_id) == ("ok", "", "new"), reply
    assert reply.acked == [1]
    status = swarm.status("n01")
    assert status.map_version == 1 and status.map_total == 1.0  # applied once
    assert status.superseded == 1 and status.busy == 0


def bytes_waiting(port: int) -> int:
    """Bytes received but not yet read by the sockets listening side of ``port`` on this
    machine (``rx_queue`` of /proc/net/tcp): the stopped node's unread queries."""
    total = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, _remote, _state, queues = line.split()[1:5]
            if int(local.rsplit(":", 1)[1], 16) == port:
                total += int(queues.split(":")[1], 16)
    return total


def wait_until(ready, what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_every_one_of_16_concurrent_exchanges_of_one_robot_is_answered(one_node):
    """An outside client sends 16 exchanges on one robot's key at once: the node serves one
    at a time per robot, and answers each of the others ``superseded`` (a newer one came
    before it was served) or ``busy`` (one was being served): never silence."""
    fleet, swarm, n = one_node(SCENARIO)
    key = keys.exchange(SCENARIO.mission, "n01", "r01")
    d1 = WireDelta(robot_id="r01", seq=1, first_step=1, last_step=1, cells=[CELL], values=[1.0])
    pending = [swarm.session.get(key, timeout=10, payload=encode(ExchangeRequest(
        mission=SCENARIO.mission, robot_id="r01", exchange_id=f"x{k}", deltas=[d1],
        fix=Fix(x_m=n["x_m"], y_m=n["y_m"], age_s=0.1)))) for k in range(16)]
    replies = [[decode(r.ok.payload.to_bytes(), ExchangeReply) for r in p if r.ok is not None]
               for p in pending]
    assert [len(r) for r in replies] == [1] * 16, "an exchange got no reply"
    codes = collections.Counter(r[0].code for r in replies)
    assert set(codes) <= {"", "busy", "superseded"} and codes[""] >= 1, codes
    status = swarm.status("n01")
    assert status.superseded == codes["superseded"] and status.map_version == 1
