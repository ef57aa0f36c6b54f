"""Zenoh's RX threads (runtime.settings.link_threads): a real node server runs one per link
that may die silently at once (each robot of its fleet, each peer it links to) plus two, so
that closes blocked in Zenoh's 10 s TCP linger cannot stall its router; an operator's
ZENOH_RUNTIME wins; and the variable set while a session opens does not leak into the
processes a runner starts afterwards."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-rx-threads", width_cells=10, height_cells=10, nodes=4, robots=5)


def _rx_threads(pid: int) -> int:
    """Threads of process ``pid`` named as Zenoh's RX runtime names its workers."""
    task = Path(f"/proc/{pid}/task")
    names = []
    for t in os.listdir(task):
        # a thread (not Zenoh's RX) that ended: gone from the listing, or its comm unreadable
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):
            names.append((task / t / "comm").read_text())
    return sum(name.startswith("rx-") for name in names)


def _started(fleet) -> None:
    for node_id in SCENARIO.node_ids:
        fleet.start_node(node_id)
    # The runner's own session opens here (Fleet.client), before the nodes are counted.
    fleet.client().wait_alive("node", SCENARIO.node_ids, timeout_s=30, procs=fleet.procs)


def test_a_node_server_runs_an_rx_thread_per_robot_and_peer_plus_two(make_fleet):
    fleet = make_fleet(SCENARIO)
    _started(fleet)
    assert "ZENOH_RUNTIME" not in os.environ
    for node_id in SCENARIO.node_ids:
        peers = len(fleet.links(node_id))
        pid = fleet.procs.children[node_id].popen.pid
        assert _rx_threads(pid) == SCENARIO.robots + peers + 2, (node_id, peers)


def test_an_operators_zenoh_runtime_wins(make_fleet, monkeypatch):
    monkeypatch.setenv("ZENOH_RUNTIME", "(rx: (worker_threads: 3))")
    fleet = make_fleet(SCENARIO)
    _started(fleet)
    assert os.environ["ZENOH_RUNTIME"] == "(rx: (worker_threads: 3))"
    assert {_rx_threads(fleet.procs.children[n].popen.pid) for n in SCENARIO.node_ids} == {3}
