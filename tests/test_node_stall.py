"""A node frozen past its lease (SIGSTOP: a hung host) comes back on the backbone.

Its peers expire its links while it is frozen; Zenoh 1.10.2's routers do not reliably learn
again a router that resumes after that (``runtime.stall`` says what was measured), so the
node notices the stall on resuming and reopens its session with the same state. Real nodes
(four routers in a ring), a real client on another node's router, real SIGSTOP/SIGCONT.
"""

from __future__ import annotations

import json
import signal
import time

from helpers_wire import wire_delta

from protocol import keys
from protocol.messages import ExchangeReply, ExchangeRequest, Fix, decode, encode
from runtime.settings import LEASE_MS
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-stall", width_cells=21, height_cells=21, nodes=4, robots=1)
FROZEN = "n02"


def test_a_node_frozen_past_its_lease_reopens_its_session_and_is_reached_again(make_fleet):
    fleet = make_fleet(SCENARIO)
    for n in SCENARIO.node_ids:
        fleet.start_node(n)
    swarm = fleet.client(fleet.endpoints[:1])  # n01's router: n02 is reached over the backbone
    swarm.wait_alive("node", SCENARIO.node_ids, timeout_s=30, procs=fleet.procs)
    swarm.status(FROZEN, timeout_s=10.0)  # its queryables are routed from n01, not only its token
    node = next(n for n in json.loads(fleet.mission_file.read_text())["nodes"]
                if n["id"] == FROZEN)
    raw = swarm.query(keys.exchange(SCENARIO.mission, FROZEN, "r01"), encode(ExchangeRequest(
        mission=SCENARIO.mission, robot_id="r01", exchange_id="r01-1",
        fix=Fix(x_m=node["x_m"], y_m=node["y_m"], age_s=0.0), have={"r01": [(1, 1)]},
        deltas=[wire_delta("r01", 1, [5 * 23 + 5], [1.0])])), timeout_s=10.0)
    assert raw is not None and decode(raw, ExchangeReply).acked == [1]
    before = swarm.status(FROZEN, timeout_s=10.0)

    for _ in range(2):  # each freeze: the resumed router is otherwise lost about one time in 4
        fleet.procs.freeze(FROZEN)
        stopped = time.monotonic()
        try:
            swarm.wait_gone("node", [FROZEN], timeout_s=20)  # its peers expired its links
            # past the lease, the threshold of a stall (node_server.process.STALL_SHARE)
            time.sleep(max(0.0, 1.5 * LEASE_MS / 1000 - (time.monotonic() - stopped)))
        finally:
            fleet.procs.signal(FROZEN, signal.SIGCONT)
        after = swarm.status(FROZEN, timeout_s=20.0)  # asked until it answers
        swarm.wait_alive("node", [FROZEN], timeout_s=20, procs=fleet.procs)
        assert after.map_version == before.map_version == 1  # the same state, kept
    log = fleet.procs.children[FROZEN].log_path.read_text()
    assert log.count("its session is reopened") == 2, log[-2000:]
