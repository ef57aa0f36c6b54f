"""node-server over real Zenoh: exchanges, the proximity gate, exactly-once, bad input."""

from __future__ import annotations

import json
import sqlite3

import pytest
from helpers_wire import wire_delta

from protocol import keys
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    ExchangeReply,
    ExchangeRequest,
    Fix,
    TargetReport,
    WireDelta,
    decode,
    encode,
)
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-node", width_cells=10, height_cells=10, nodes=1, robots=2)


@pytest.fixture
def node(one_node):
    return one_node(SCENARIO)


def at_node(node, dx_m=0.0) -> Fix:
    return Fix(x_m=node["x_m"] + dx_m, y_m=node["y_m"], age_s=0.1)


def exchange(swarm, payload: bytes, robot: str = "r01") -> ExchangeReply:
    """The exchange as ``robot`` queries it: on its own key ``.../exchange/<robot>``."""
    raw = swarm.query(keys.exchange(SCENARIO.mission, "n01", robot), payload, timeout_s=5)
    assert raw is not None, "no reply"
    return decode(raw, ExchangeReply)


def request(fix: Fix, deltas=(), robot_id="r01", mission=SCENARIO.mission, **kw) -> bytes:
    return encode(ExchangeRequest(mission=mission, robot_id=robot_id, exchange_id="x1", fix=fix,
                                  deltas=list(deltas), **kw))


CELL = 5 * 12 + 5  # an interior cell of the 12 x 12 grid


def test_exchange_applies_each_delta_once_and_answers_what_the_robot_lacks(node):
    _, swarm, n = node
    d1 = wire_delta("r01", 1, [CELL, CELL + 1], [1.0, 2.0])
    reply = exchange(swarm, request(at_node(n), [d1], have={"r01": [(1, 1)]}))
    assert reply.outcome == "ok" and reply.acked == [1] and reply.map_version == 1
    assert reply.download.mode == "deltas" and reply.download.deltas == []
    # Resent (its ack was lost): acknowledged again, applied once.
    reply = exchange(swarm, request(at_node(n), [d1], have={"r01": [(1, 1)]}))
    assert reply.acked == [1] and reply.map_version == 1
    # Another robot that has nothing gets what it lacks: r01's delta (smaller than the map? the
    # node picks the smaller of the two encodings; both carry the same cells here).
    d2 = wire_delta("r02", 1, [CELL + 2], [1.0])
    reply = exchange(swarm, request(at_node(n, 3.0), [d2], robot_id="r02",
                                    have={"r02": [(1, 1)]},
                                    targets=[TargetReport(target_id="t1", x_m=1, y_m=2, step=3)]),
                     robot="r02")
    assert reply.outcome == "ok" and reply.map_version == 2
    got = {(c, v) for d in reply.download.deltas for c, v in zip(d.cells, d.values, strict=True)}
    got |= set(zip(reply.download.cells, reply.download.values, strict=True))
    assert (CELL, 1.0) in got and (CELL + 1, 2.0) in got
    status = swarm.status("n01", include_map=True)
    assert status.map_version == 2 and status.map_total == 4.0
    assert status.robots_seen == ["r01", "r02"]
    assert [t.target_id for t in status.targets] == ["t1"]
    assert status.version == {"r01": [(1, 1)], "r02": [(1, 1)]}


def test_outside_the_gate_is_refused_with_a_reason(node):
    _, swarm, n = node
    d1 = wire_delta("r01", 1, [CELL], [1.0])
    reply = exchange(swarm, request(at_node(n, 5.5), [d1]))
    assert reply.outcome == "refused" and reply.code == "outside_gate"
    assert "gate radius 5 m" in reply.reason
    stale = Fix(x_m=n["x_m"], y_m=n["y_m"], age_s=60.0)
    reply = exchange(swarm, request(stale, [d1]))
    assert reply.outcome == "refused" and reply.code == "stale_fix"
    assert swarm.status("n01").map_version == 0


def _good() -> dict:
    return json.loads(request(Fix(x_m=0, y_m=0, age_s=0),
                              [wire_delta("r01", 1, [CELL], [1.0])]))


def _with(path: str, value) -> bytes:
    doc = _good()
    *head, last = path.split(".")
    obj = doc
    for p in head:
        obj = obj[int(p)] if p.isdigit() else obj[p]
    obj[int(last) if last.isdigit() else last] = value
    return json.dumps(doc).encode()


def _target(x_m: float, y_m: float) -> bytes:
    return _with("targets", [{"target_id": "t1", "x_m": x_m, "y_m": y_m, "step": 1}])


BAD_INPUTS = {
    "malformed": (b'{"kind": "exchange", "mission": ', "malformed"),
    "not an object": (b"[1, 2, 3]", "invalid"),
    "not UTF-8": (b'{"mission": "\xff\xfe"}', "malformed"),
    "deep nesting": (b"[" * 100_000 + b"]" * 100_000, "malformed"),
    "oversized": (b" " * (MAX_MESSAGE_BYTES + 1), "oversized"),
    "missing field": (json.dumps({"kind": "exchange", "mission": "t-node"}).encode(), "invalid"),
    "unknown field": (_with("extra", 1), "invalid"),
    "cells and values differ": (_with("deltas.0.values", [1.0, 2.0]), "invalid"),
    "wrong mission": (_with("mission", "other"), "mission"),
    "NaN value": (_with("deltas.0.values", [1.0]).replace(b"[1.0]", b"[NaN]"), "invalid"),
    "inf value": (_with("deltas.0.values", [1.0]).replace(b"[1.0]", b"[1e999]"), "invalid"),
    "NaN position": (_with("fix.x_m", 0.0).replace(b'"x_m": 0.0', b'"x_m": NaN'), "invalid"),
    "negative value": (_with("deltas.0.values", [-1.0]), "invalid"),
    "negative seq": (_with("deltas.0.seq", -3), "invalid"),
    "seq of 2^63": (_with("deltas.0.seq", 2**63), "invalid"),
    "seq of 2^53": (_with("deltas.0.seq", 2**53), "invalid"),
    "cell of 2^63": (_with("deltas.0.cells", [2**63]), "invalid"),
    "cell of 2^64 + 1": (_with("deltas.0.cells", [2**64 + 1]), "invalid"),
    "cell off the map": (_with("deltas.0.cells", [10_000]), "invalid"),
    "cell on the +inf border": (_with("deltas.0.cells", [0]), "invalid"),
    "bad version ranges": (_with("have", {"r01": [[5, 2]]}), "invalid"),
    "version range to 2^63": (_with("have", {"r01": [[1, 2**63]]}), "invalid"),
    "another robot's delta": (_with("deltas.0.robot_id", "r02"), "invalid"),
    # a well-formed request of r02's, sent on r01's key: one robot uploading as another
    "uploading as another robot": (json.dumps({**_good(), "robot_id": "r02", "deltas": [
        {**_good()["deltas"][0], "robot_id": "r02"}]}).encode(), "identity"),
    "unknown robot on its own key": (json.dumps({**_good(), "robot_id": "r99", "deltas": []}
                                                ).encode(), "unknown_robot", "r99"),
    "unicode robot id": (_with("robot_id", "r\u00f801"), "invalid"),
    "accuracy of 1e308": (_with("fix.accuracy_m", 1e308), "gate"),
    "accuracy worse than the gate": (_with("fix.accuracy_m", 5.5), "gate"),
    "depth of 1e308": (_with("fix.depth_m", 1e308), "gate"),
    "deposit of 1e300": (_with("deltas.0.values", [1e300]), "implausible"),
    "deposit not a multiple of k": (_with("deltas.0.values", [0.5]), "implausible"),
    "more than k per step of its range": (_with("deltas.0.values", [20_000.0]), "implausible"),
    "step range backwards": (_with("deltas.0.first_step", 20_000), "invalid"),
    "step 0": (_with("deltas.0.first_step", 0), "invalid"),
    "last_step of 2^53": (_with("deltas.0.last_step", 2**53), "invalid"),
    "last_step beyond the mission": (_with("deltas.0.last_step", 10**8), "implausible"),
    "no step range": (json.dumps({**_good(), "deltas": [
        {k: v for k, v in _good()["deltas"][0].items() if k != "first_step"}]}).encode(),
        "invalid"),
    "seq as a string": (_with("deltas.0.seq", "1"), "invalid"),
    "value as a string": (_with("deltas.0.values", ["1.0"]), "invalid"),
    "accuracy as a bool": (_with("fix.accuracy_m", True), "invalid"),
    "timeout as a string": (_with("timeout_s", "5"), "invalid"),
    "timeout of 1e9 s": (_with("timeout_s", 1e9), "invalid"),
    "negative timeout": (_with("timeout_s", -1.0), "invalid"),
    "target at 1.7e308": (_target(1.7e308, 1.7e308), "implausible"),
    "target far outside the AOI": (_target(-1000.0, 50.0), "implausible"),
}


def test_each_kind_of_bad_input_gets_an_error_and_changes_nothing(node):
    fleet, swarm, n = node
    # Put the good request at the node, so only the named fault is wrong.
    for name, (payload, code, *robot) in BAD_INPUTS.items():
        payload = payload.replace(b'"x_m": 0.0, "y_m": 0.0',
                                  f'"x_m": {n["x_m"]}, "y_m": {n["y_m"]}'.encode())
        reply = exchange(swarm, payload, *robot)
        assert reply.outcome == ("refused" if code == "gate" else "error"), name
        assert reply.code == code, (name, reply.reason)
        assert reply.reason, name
    status = swarm.status("n01", include_map=True)
    assert status.map_version == 0 and status.map_total == 0.0
    assert status.errors + status.refusals + status.oversized == len(BAD_INPUTS)
    assert status.oversized == 1  # answered by the ingress, unread
    # ... and it keeps serving.
    good = json.dumps(_good()).replace('"x_m": 0.0, "y_m": 0.0',
                                       f'"x_m": {n["x_m"]}, "y_m": {n["y_m"]}').encode()
    assert exchange(swarm, good).outcome == "ok"
    fleet.procs.check_running()


def test_a_different_content_for_a_held_identity_is_a_conflict(node):
    fleet, swarm, n = node
    d1 = wire_delta("r01", 1, [CELL], [1.0])
    forged = wire_delta("r01", 1, [CELL + 1], [3.0])
    assert exchange(swarm, request(at_node(n), [d1])).acked == [1]
    reply = exchange(swarm, request(at_node(n), [forged]))
    assert reply.outcome == "error" and reply.code == "conflict" and "r01/1" in reply.reason
    assert exchange(swarm, request(at_node(n), [d1])).acked == [1]  # the same content: a duplicate
    status = swarm.status("n01", include_map=True)
    assert status.map_total == 1.0 and status.conflicts == 1
    db = sqlite3.connect(fleet.node_state_dir("n01") / "deltas.sqlite")
    try:
        assert db.execute("SELECT robot_id, seq FROM conflicts").fetchall() == [("r01", 1)]
    finally:
        db.close()


def test_every_error_reply_on_every_key_has_a_code(node):
    _, swarm, _ = node
    m = SCENARIO.mission
    for key in (keys.status(m, "n01"), keys.sync(m, "n01")):
        for payload in (b"{", b"[]", b'{"kind": "sync", "mission": "other"}', b"\x00" * 10):
            raw = swarm.query(key, payload, timeout_s=5)
            assert raw is not None, (key, payload)
            doc = json.loads(raw)
            assert doc["outcome"] == "error" and doc["code"], (key, payload, doc)
    # a wrong type is an error, not taken at a guess (pydantic's strict mode)
    raw = swarm.query(keys.status(m, "n01"), json.dumps(
        {"kind": "status", "mission": m, "include_map": "yes"}).encode(), timeout_s=5)
    assert raw is not None and json.loads(raw)["code"] == "invalid", raw
    # a sync from a node that is not the mission's
    raw = swarm.query(keys.sync(m, "n01"), json.dumps(
        {"kind": "sync", "mission": m, "node_id": "n99", "version": {}}).encode(), timeout_s=5)
    assert raw is not None and json.loads(raw)["code"] == "unknown_node"


def test_a_robots_deltas_cover_its_steps_in_seq_order_once(node):
    """Each delta names the steps it covers: at most deposit_k per step of them, one robot's
    ranges never overlapping, in seq order whatever order the deltas come in; the range is
    part of the content (another range for a held identity is a conflict)."""
    _, swarm, n = node

    def delta(seq, first, last, values=(1.0,)):
        return WireDelta(robot_id="r01", seq=seq, first_step=first, last_step=last,
                         cells=[CELL + i for i in range(len(values))], values=list(values))

    def send(*deltas):
        return exchange(swarm, request(at_node(n), deltas))

    assert send(delta(1, 1, 3, (2.0, 1.0))).acked == [1]  # three steps, three deposits
    reply = send(delta(2, 4, 4, (2.0,)))
    assert reply.code == "implausible" and "more than deposit_k=1 per step in its 1 steps 4-4" \
        in reply.reason
    assert send(delta(3, 10, 12)).acked == [3]  # a gap: steps lost with an agent's crash
    reply = send(delta(2, 3, 5))  # comes late, and claims step 3 again
    assert reply.code == "implausible" and "r01/1 covers 1-3" in reply.reason
    reply = send(delta(2, 4, 10))  # ... or step 10, which delta 3 covers
    assert reply.code == "implausible" and "r01/3 covers steps 10-12" in reply.reason
    assert send(delta(2, 4, 9)).acked == [2]  # out of order, and in its place: applied
    assert send(delta(1, 1, 3, (2.0, 1.0))).acked == [1]  # a resend: a duplicate
    reply = send(delta(1, 1, 4, (2.0, 1.0)))  # same cells, another range: another content
    assert reply.code == "conflict"
    status = swarm.status("n01")
    assert status.version == {"r01": [(1, 3)]} and status.map_total == 5.0
    assert status.conflicts == 1
