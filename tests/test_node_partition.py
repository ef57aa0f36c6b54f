"""Two node servers linked through a TCP proxy: cut the link, give each node different
deltas, heal it; push replication and anti-entropy bring both to the same map."""

from __future__ import annotations

import json
import time

from helpers_proxy import TcpProxy
from helpers_wire import wire_delta

from protocol import keys
from protocol.messages import ExchangeReply, ExchangeRequest, Fix, decode, encode
from sim.mission_procs import endpoint, free_port
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-part", width_cells=10, height_cells=10, nodes=4, robots=2)


def _exchange(swarm, node, robot_id, seq, cell) -> ExchangeReply:
    req = ExchangeRequest(mission=SCENARIO.mission, robot_id=robot_id, exchange_id=f"{seq}",
                          fix=Fix(x_m=node["x_m"], y_m=node["y_m"], age_s=0.0),
                          have={robot_id: [(1, seq)]},
                          deltas=[wire_delta(robot_id, s, [cell + s], [1.0]) for s in range(1, seq + 1)])
    raw = swarm.query(keys.exchange(SCENARIO.mission, node["id"], robot_id), encode(req), timeout_s=5)
    assert raw is not None
    return decode(raw, ExchangeReply)


def _wait_same_map(swarms, timeout_s=20.0):
    deadline = time.monotonic() + timeout_s
    while True:
        st = [s.status(n, include_map=True) for s, n in swarms]
        if st[0].version == st[1].version and st[0].map == st[1].map:
            return st
        assert time.monotonic() < deadline, [s.version for s in st]
        time.sleep(0.1)  # polling the status replies until they agree


def test_partition_then_heal_converges(make_fleet):
    fleet = make_fleet(SCENARIO)
    nodes = {n["id"]: n for n in json.loads(fleet.mission_file.read_text())["nodes"]}
    proxy = TcpProxy(free_port(), fleet.ports["n01"])
    try:
        fleet.start_node("n01", connect=[])
        fleet.start_node("n02", connect=[endpoint(proxy.listen_port)], anti_entropy_s=0.3)
        a = fleet.client([endpoint(fleet.ports["n01"])])
        b = fleet.client([endpoint(fleet.ports["n02"])])
        a.wait_alive("node", ["n01", "n02"], timeout_s=20, procs=fleet.procs)
        assert _exchange(a, nodes["n01"], "r01", 1, 40).outcome == "ok"
        _wait_same_map([(a, "n01"), (b, "n02")])  # linked: replicated

        proxy.cut()
        a.wait_alive("node", ["n01"], timeout_s=5)
        a.wait_gone("node", ["n02"], timeout_s=10)  # the cut is seen when n02's token goes
        assert _exchange(a, nodes["n01"], "r01", 3, 40).outcome == "ok"
        assert _exchange(b, nodes["n02"], "r02", 2, 60).outcome == "ok"
        sa, sb = a.status("n01"), b.status("n02")
        assert sa.version == {"r01": [(1, 3)]}
        assert sb.version == {"r01": [(1, 1)], "r02": [(1, 2)]}

        proxy.heal()
        st = _wait_same_map([(a, "n01"), (b, "n02")])
        assert st[0].version == {"r01": [(1, 3)], "r02": [(1, 2)]}
        assert st[0].map_total == 5.0
    finally:
        proxy.close()
