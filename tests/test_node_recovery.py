"""SIGKILL a node server mid-mission and restart it: every delta it acknowledged is still in
its store, and at the end every node's map is the sum of the deltas it applied, each once,
a superset of all acknowledged deltas (the oracle: what the robots sent and were told)."""

from __future__ import annotations

import sqlite3
import time

import numpy as np

from protocol.config import load_mission
from sim.mission import MissionRunner
from sim.mission_scenario import Scenario
from sim.mission_summary import robot_records

SCENARIO = Scenario(mission="t-kill", width_cells=16, height_cells=16, nodes=4, robots=4,
                    steps=160, law="local", t_back=15.0, targets=0, record_decisions=False,
                    exchange_timeout_s=1.0)
KILL_AT, RESTART_AT = 80, 120


def test_node_killed_and_restarted_keeps_every_acknowledged_delta(tmp_path):
    durable_at_kill: set[tuple[str, int]] = set()
    killed_ns = []

    def on_step(step, fleet):
        if step == KILL_AT:
            fleet.procs.kill("n02")
            killed_ns.append(time.time_ns())
            db = sqlite3.connect(fleet.node_state_dir("n02") / "deltas.sqlite")
            durable_at_kill.update(db.execute("SELECT robot_id, seq FROM deltas").fetchall())
            db.close()
        elif step == RESTART_AT:
            fleet.start_node("n02")
            fleet.client().wait_alive("node", ["n02"], timeout_s=30, procs=fleet.procs)

    runner = MissionRunner(SCENARIO, tmp_path / "m", on_step=on_step)
    summary = runner.run()
    assert summary["converged"], summary["nodes"]
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]

    sent: dict[tuple[str, int], dict] = {}
    acked, acked_by_n02_before_kill = set(), set()
    for path in runner.fleet.recordings():
        for _kind, rec, log_ns in robot_records(path, {"exchange"}):
            for d in rec["request"]["deltas"]:
                sent[(d["robot_id"], d["seq"])] = d
            if rec["outcome"] == "ok":
                ids = {(rec["robot_id"], s) for s in rec["reply"]["acked"]}
                acked |= ids
                if rec["node_id"] == "n02" and log_ns < killed_ns[0]:
                    acked_by_n02_before_kill |= ids
    # Durable: all n02 acknowledged before its SIGKILL was in its store right after it.
    assert acked_by_n02_before_kill, "n02 acknowledged nothing before the kill"
    assert acked_by_n02_before_kill <= durable_at_kill

    grid = load_mission(SCENARIO.mission_document()).grid
    for node_id, status in runner.final_status.items():
        applied = {(r, s) for r, ranges in status.version.items()
                   for lo, hi in ranges for s in range(lo, hi + 1)}
        assert acked <= applied, (node_id, sorted(acked - applied)[:5])  # none lost
        expected = grid.initial_map()
        for ident in applied:  # none twice: the map is the sum over distinct identities
            d = sent[ident]
            np.add.at(expected.ravel(), d["cells"], d["values"])
        got = grid.initial_map()
        got.ravel()[status.map.cells] += status.map.values
        np.testing.assert_allclose(got, expected, err_msg=node_id)
