"""A real node-server under two faults of its own stages, over real Zenoh:

- its disk full (RLIMIT_FSIZE set on the running process; Python ignores SIGXFSZ, so SQLite
  gets EFBIG, "database or disk is full"): the exchange is answered ``internal``, nothing is
  acknowledged, the node keeps serving, and once the disk has room the robot's resend is
  applied exactly once;
- its state stage stalled (the store's write lock held by another process, a real SQLite
  lock): a query whose caller's budget (``timeout_s``) passes while it waits is dropped,
  never executed late; one without a budget (a robot of an earlier version) is executed
  when the stage resumes, although its caller has given up.
"""

from __future__ import annotations

import resource
import sqlite3

import pytest
from helpers_wire import wire_delta

from protocol import keys
from protocol.messages import ExchangeReply, ExchangeRequest, Fix, decode, encode
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-faults", width_cells=10, height_cells=10, nodes=1, robots=3)
M = SCENARIO.mission
CELL = 5 * 12 + 5  # an interior cell of the 12 x 12 grid


@pytest.fixture
def node(one_node):
    return one_node(SCENARIO)


def request(node: dict, robot: str, seq: int, timeout_s: float | None = None) -> bytes:
    return encode(ExchangeRequest(
        mission=M, robot_id=robot, exchange_id=f"{robot}-{seq}",
        fix=Fix(x_m=node["x_m"], y_m=node["y_m"], age_s=0.0), timeout_s=timeout_s,
        have={robot: [(1, seq)]}, deltas=[wire_delta(robot, s, [CELL + s], [1.0])
                                          for s in range(1, seq + 1)]))


def exchange(swarm, robot: str, payload: bytes, timeout_s: float = 10.0) -> ExchangeReply | None:
    raw = swarm.query(keys.exchange(M, "n01", robot), payload, timeout_s=timeout_s)
    return None if raw is None else decode(raw, ExchangeReply)


def stored(fleet) -> list[tuple[str, int]]:
    db = sqlite3.connect(fleet.node_state_dir("n01") / "deltas.sqlite")
    try:
        return db.execute("SELECT robot_id, seq FROM deltas ORDER BY robot_id, seq").fetchall()
    finally:
        db.close()


def test_a_full_disk_is_answered_internal_and_the_resend_applied_once(node):
    fleet, swarm, n = node
    assert exchange(swarm, "r01", request(n, "r01", 1)).acked == [1]
    pid = fleet.procs.children["n01"].popen.pid
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (1, hard))  # no file may grow past 1 byte
    try:
        reply = exchange(swarm, "r01", request(n, "r01", 2))
        assert reply is not None and reply.outcome == "error" and reply.code == "internal"
        assert "OperationalError" in reply.reason and reply.acked == []
        status = swarm.status("n01")  # still serving, nothing of delta 2 applied
        assert status.outcome == "ok" and status.version == {"r01": [(1, 1)]}
        assert status.errors == 1 and status.map_total == 1.0
        assert stored(fleet) == [("r01", 1)]
    finally:
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (soft, hard))
    for _ in range(2):  # the robot's resend, and once more (its reply lost): applied once
        reply = exchange(swarm, "r01", request(n, "r01", 2))
        assert reply is not None and reply.outcome == "ok" and reply.acked == [1, 2]
    status = swarm.status("n01")
    assert status.version == {"r01": [(1, 2)]} and status.map_total == 2.0
    assert stored(fleet) == [("r01", 1), ("r01", 2)]
    fleet.procs.check_running()


def test_a_query_whose_caller_gave_up_behind_a_stalled_state_is_dropped(node):
    fleet, swarm, n = node
    lock = sqlite3.connect(fleet.node_state_dir("n01") / "deltas.sqlite", isolation_level=None)
    try:
        lock.execute("BEGIN IMMEDIATE")  # the node's next write waits for it (5 s at most)
        # r01's exchange now stalls the state stage in its store write ...
        first = swarm.session.get(keys.exchange(M, "n01", "r01"), payload=request(n, "r01", 1),
                                  timeout=10.0)
        # ... and r02's, sent after it, waits behind it, past its caller's 0.5 s budget;
        # r03's, an earlier version's request without a budget, waits the same.
        assert exchange(swarm, "r02", request(n, "r02", 1, timeout_s=0.5), timeout_s=0.5) is None
        assert exchange(swarm, "r03", request(n, "r03", 1), timeout_s=0.5) is None
    finally:
        lock.execute("ROLLBACK")
        lock.close()
    replies = [decode(r.ok.payload.to_bytes(), ExchangeReply) for r in first if r.ok is not None]
    assert [r.acked for r in replies] == [[1]]
    status = swarm.status("n01")
    # r02's was dropped unanswered and not executed; r03's was executed late, unseen
    assert status.version == {"r01": [(1, 1)], "r03": [(1, 1)]}
    assert status.dropped == 1
    # r02 asks again, with a fresh budget: served
    assert exchange(swarm, "r02", request(n, "r02", 1, timeout_s=5.0)).acked == [1]
    assert swarm.status("n01").version == {"r01": [(1, 1)], "r02": [(1, 1)], "r03": [(1, 1)]}
