"""Swarm t_back in the field (``t_back = "swarm"``): a multiprocess mission whose robots'
t_backs are what ``pheromone.tback.evolve_swarm`` gives from the windows their nodes returned,
each window being the node's own history (its store) up to the robot's report, and whose
search spans follow those t_backs. Everything is read back from the MCAP recordings and the
nodes' SQLite stores."""

from __future__ import annotations

import sqlite3
from collections import defaultdict

from pheromone.tback import evolve_swarm, swarm_window
from sim.mission import MissionRunner
from sim.mission_scenario import Scenario
from sim.mission_summary import robot_records

T_BACK0, DELTA_T = 10.0, 5.0
SCENARIO = Scenario(mission="t-swarm", width_cells=16, height_cells=16, nodes=4, robots=4,
                    steps=150, law="local", t_back="swarm", t_back0=T_BACK0, delta_t=DELTA_T,
                    targets=0, seed=5)


def node_history(state_dir) -> list[tuple[str, int, float, float]]:
    db = sqlite3.connect(state_dir / "deltas.sqlite")
    try:
        return db.execute("SELECT robot_id, seq, t_back, gain FROM reports ORDER BY n").fetchall()
    finally:
        db.close()


def test_robots_t_back_follows_the_swarm_history_their_nodes_returned(tmp_path):
    runner = MissionRunner(SCENARIO, tmp_path / "m")
    summary = runner.run()
    assert summary["converged"] and summary["errors"] == 0 and summary["refusals"] == 0
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    history = {n: node_history(runner.fleet.node_state_dir(n)) for n in SCENARIO.node_ids}
    # Each node holds each report once, and every node holds every report (replicated).
    for rows in history.values():
        assert len({(r, s) for r, s, _, _ in rows}) == len(rows)
    assert len({frozenset((r, s) for r, s, _, _ in rows) for rows in history.values()}) == 1

    exchanges: dict[str, list[dict]] = defaultdict(list)
    updates: dict[str, list[dict]] = defaultdict(list)
    events: dict[str, list[tuple[int, str, dict]]] = defaultdict(list)
    for path in runner.fleet.recordings():
        for kind, rec, log_ns in robot_records(path, {"exchange", "t_back", "decision"}):
            events[rec["robot_id"]].append((log_ns, kind, rec))
            if kind == "exchange" and rec["outcome"] == "ok":
                exchanges[rec["robot_id"]].append(rec)
            elif kind == "t_back":
                updates[rec["robot_id"]].append(rec)
    assert sorted(exchanges) == SCENARIO.robot_ids

    evolved = 0
    window = SCENARIO.robots  # the nodes' window: one report per robot of the fleet
    for robot in SCENARIO.robot_ids:
        t_back, k, gain_prev = T_BACK0, 1.0, 0.0
        expected = []
        for rec in sorted(exchanges[robot], key=lambda r: int(r["exchange_id"].split("-")[1])):
            req, swarm = rec["request"], rec["reply"]["swarm"]
            assert req["t_back"] == t_back  # the robot reports the t_back it searched with
            if swarm["gain"] is None:
                continue
            # The window is the node's own history as it was then: its last reports, up to
            # the robot's own (made at this exchange; after it, only where the robot's delta
            # had reached the node before, by another node, its reply there lost).
            rows = history[rec["node_id"]]
            newest = max(d["seq"] for d in req["deltas"])
            mine = [(r, s) for r, s, _, _ in rows].index((robot, newest))
            got = list(zip(swarm["t_backs"], swarm["gains"], strict=True))
            values = [(t, g) for _, _, t, g in rows]
            starts = [a for a in range(max(0, mine - window + 1), mine + 1)
                      if values[a:a + len(got)] == got
                      and len(got) == min(window, a + len(got))]
            assert starts, (robot, rec["exchange_id"], got)
            assert swarm["gain"] == rows[mine][3]
            ts, gs = swarm_window(swarm["t_backs"], swarm["gains"])
            t_back, k = evolve_swarm(ts, gs, ts.size, ts.size, t_back, k, gain_prev,
                                     swarm["gain"], DELTA_T)
            gain_prev = swarm["gain"]
            expected.append((t_back, int(k)))
            evolved += 1
        assert [(u["t_back"], u["k"]) for u in updates[robot]] == expected
        assert all(u["scheme"] == "swarm" for u in updates[robot])
    assert evolved >= 2 * SCENARIO.robots, evolved

    # The t_backs drove the robots: each run of search steps (one decision record each)
    # before an exchange is as long as the t_back that exchange reports.
    checked = 0
    for robot in SCENARIO.robot_ids:
        span: list[int] = []
        for _, kind, rec in sorted(events[robot], key=lambda e: e[0]):
            if kind == "decision":
                assert not span or rec["step"] == span[-1] + 1, (robot, span, rec["step"])
                span.append(rec["step"])
            elif kind == "exchange" and span:
                assert len(span) == rec["request"]["t_back"], (robot, span, rec["request"])
                span = []
                checked += 1
    assert checked >= 3 * SCENARIO.robots, checked

