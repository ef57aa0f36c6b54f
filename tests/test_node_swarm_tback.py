"""The swarm's t_back history at the nodes (``t_back = "swarm"``): real node servers over Zenoh
keep each report once, measure its gain themselves, bound what a robot states, replicate the
reports with their deltas, and keep them across a SIGKILL and restart (SQLite on disk)."""

from __future__ import annotations

import json
import sqlite3
import time

from protocol import keys
from protocol.messages import ExchangeReply, ExchangeRequest, Fix, WireDelta, decode, encode
from sim.mission_procs import endpoint
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-swarm-node", width_cells=10, height_cells=10, nodes=4, robots=3,
                    t_back="swarm")


def delta(robot: str, seq: int, first: int, last: int, cells: list[int], values: list[float]
          ) -> WireDelta:
    return WireDelta(robot_id=robot, seq=seq, first_step=first, last_step=last, cells=cells,
                     values=values)


def exchange(swarm, node: dict, robot: str, deltas: list[WireDelta], t_back: float | None
             ) -> tuple[ExchangeReply, bytes]:
    req = ExchangeRequest(mission=SCENARIO.mission, robot_id=robot, exchange_id=f"{robot}-x",
                          fix=Fix(x_m=node["x_m"], y_m=node["y_m"], age_s=0.0),
                          have={robot: [(1, max(d.seq for d in deltas))]}, deltas=deltas,
                          t_back=t_back)
    raw = swarm.query(keys.exchange(SCENARIO.mission, node["id"], robot), encode(req), timeout_s=5)
    assert raw is not None, "no reply"
    reply = decode(raw, ExchangeReply)
    assert reply.outcome == "ok", reply.reason
    return reply, raw


def window(reply: ExchangeReply) -> list[tuple[float, float]]:
    assert reply.swarm is not None
    return list(zip(reply.swarm.t_backs, reply.swarm.gains, strict=True))


def wait_until(check, what: str, timeout_s: float = 20.0):
    deadline = time.monotonic() + timeout_s
    while not (got := check()):
        assert time.monotonic() < deadline, f"not in {timeout_s} s: {what}"
        time.sleep(0.05)  # polling real nodes' status replies until they say so
    return got


def stored_reports(fleet, node_id: str) -> list[tuple[str, int, float, float]]:
    db = sqlite3.connect(fleet.node_state_dir(node_id) / "deltas.sqlite")
    try:
        return db.execute("SELECT robot_id, seq, t_back, gain FROM reports ORDER BY n").fetchall()
    finally:
        db.close()


def test_history_is_measured_bounded_replicated_once_and_survives_a_restart(make_fleet):
    fleet = make_fleet(SCENARIO)
    nodes = {n["id"]: n for n in json.loads(fleet.mission_file.read_text())["nodes"]}
    fleet.start_node("n01", connect=[], anti_entropy_s=0.3)
    fleet.start_node("n02", connect=[endpoint(fleet.ports["n01"])], anti_entropy_s=0.3)
    a = fleet.client([endpoint(fleet.ports["n01"])])
    b = fleet.client([endpoint(fleet.ports["n02"])])
    a.wait_alive("node", ["n01", "n02"], timeout_s=20, procs=fleet.procs)

    # r01 at n01: 3 cells new to the network in 4 steps; the node measures the gain.
    d_r01 = delta("r01", 1, 1, 4, [40, 41, 42], [1.0, 1.0, 2.0])
    reply, _ = exchange(a, nodes["n01"], "r01", [d_r01], t_back=3.0)
    assert reply.swarm is not None and reply.swarm.gain == 0.75
    assert window(reply) == [(3.0, 0.75)]

    # r02 at n02, once r01's delta is there: cell 41 is no longer new (1 of 2 in 2 steps),
    # and r01's report came with its delta.
    wait_until(lambda: "r01" in b.status("n02").version, "r01's delta at n02")
    d_r02 = delta("r02", 1, 1, 2, [41, 50], [1.0, 1.0])
    reply, _ = exchange(b, nodes["n02"], "r02", [d_r02], t_back=2.0)
    assert reply.swarm is not None and reply.swarm.gain == 0.5
    assert window(reply) == [(3.0, 0.75), (2.0, 0.5)]

    # A robot stating a t_back longer than its deltas' steps adds nothing to the history.
    reply, _ = exchange(a, nodes["n01"], "r03", [delta("r03", 1, 1, 2, [65], [1.0])],
                        t_back=100.0)
    assert reply.swarm is not None and reply.swarm.gain is None
    # Resends (a lost ack) at either node: the report held is returned, none added.
    wait_until(lambda: "r02" in a.status("n01").version, "r02's delta at n01")
    for client, node_id in ((a, "n01"), (b, "n02")):
        reply, _ = exchange(client, nodes[node_id], "r01", [d_r01], t_back=3.0)
        assert reply.swarm is not None and reply.swarm.gain == 0.75
        assert window(reply) == [(3.0, 0.75), (2.0, 0.5)]

    # Anti-entropy rounds go on; each node still holds each report once, in its order.
    asked = b.status("n02").sync_asked
    wait_until(lambda: b.status("n02").sync_asked >= asked + 3, "three more sync rounds")
    expected = [("r01", 1, 3.0, 0.75), ("r02", 1, 2.0, 0.5)]
    assert stored_reports(fleet, "n01") == expected
    assert stored_reports(fleet, "n02") == expected

    # SIGKILL n01 and restart it on the same store: the same history, in the same order.
    fleet.procs.kill("n01")
    fleet.start_node("n01", connect=[], anti_entropy_s=0.3)
    a.wait_alive("node", ["n01"], timeout_s=30, procs=fleet.procs)
    reply, _ = exchange(a, nodes["n01"], "r01", [d_r01], t_back=3.0)
    assert window(reply) == [(3.0, 0.75), (2.0, 0.5)]
    assert stored_reports(fleet, "n01") == expected

    # A robot of an earlier version states no t_back: the reply carries no "swarm" key (its
    # model forbids unknown keys), and the exchange adds no report.
    _, raw = exchange(a, nodes["n01"], "r03", [delta("r03", 2, 3, 4, [66], [1.0])], t_back=None)
    assert b'"swarm"' not in raw
    assert stored_reports(fleet, "n01") == expected
