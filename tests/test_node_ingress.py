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

import signal
import time
from pathlib import Path

from protocol import keys
from protocol.messages import ExchangeReply, ExchangeRequest, Fix, WireDelta, decode, encode
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-ingress", width_cells=10, height_cells=10, nodes=1, robots=1)
CELL = 5 * 12 + 5  # an interior cell of the 12 x 12 grid


def test_a_robots_newer_exchange_replaces_its_older_one_queued_during_a_stall(one_node):
    fleet, swarm, n = one_node(SCENARIO)
    key = keys.exchange(SCENARIO.mission, "n01", "r01")
    d1 = WireDelta(robot_id="r01", seq=1, first_step=1, last_step=1, cells=[CELL], values=[1.0])

    def request(exchange_id: str) -> bytes:
        return encode(ExchangeRequest(mission=SCENARIO.mission, robot_id="r01",
                                      exchange_id=exchange_id, deltas=[d1],
                                      fix=Fix(x_m=n["x_m"], y_m=n["y_m"], age_s=0.1)))

    fleet.procs.signal("n01", signal.SIGSTOP)
    port = fleet.ports["n01"]
    try:
        # The robot's first try times out against the stopped node (its query stays in the
        # node's socket); the robot then tries again with the same unacknowledged delta.
        assert swarm.query(key, request("old"), timeout_s=0.3) is None
        queued = bytes_waiting(port)
        newer = request("new")
        pending = swarm.session.get(key, payload=newer, timeout=10)
        wait_until(lambda: bytes_waiting(port) >= queued + len(newer))
    finally:
        fleet.procs.signal("n01", signal.SIGCONT)
    replies = [r.ok.payload.to_bytes() for r in pending if r.ok is not None]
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


def wait_until(ready, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        assert time.monotonic() < deadline, "the newer query never reached the node's socket"
        time.sleep(0.01)
