"""Stale t_back in the field (``t_back = "stale"``): in a multiprocess mission every robot
sets its t_back from the map it downloads (``pheromone.tback.stale_t_back``), searches that
long, and leaves for a node at mission steps on the common lattice, so the swarm's syncs
stay together. Read back from the MCAP recordings."""

from __future__ import annotations

import argparse
from collections import defaultdict

import pytest

from pheromone.tback import ADAPTIVE, RENDEZVOUS
from protocol.config import load_mission
from sim.mission import MissionRunner
from sim.mission_cli import _arguments, scenario_from_args
from sim.mission_scenario import Scenario
from sim.mission_summary import robot_records

T_BACK0, DELTA_T = 10.0, 5.0
SCENARIO = Scenario(mission="t-stale", width_cells=16, height_cells=16, nodes=4, robots=4,
                    steps=150, law="local", t_back="stale", t_back0=T_BACK0, delta_t=DELTA_T,
                    targets=0, seed=5)


def test_robots_search_as_long_as_their_map_says_and_leave_together(tmp_path):
    runner = MissionRunner(SCENARIO, tmp_path / "m")
    summary = runner.run()
    assert summary["converged"] and summary["errors"] == 0 and summary["refusals"] == 0
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    events: dict[str, list[tuple[int, str, dict]]] = defaultdict(list)
    for path in runner.fleet.recordings():
        for kind, rec, log_ns in robot_records(path, {"exchange", "t_back", "decision"}):
            events[rec["robot_id"]].append((log_ns, kind, rec))
    assert sorted(events) == SCENARIO.robot_ids

    lattice = RENDEZVOUS * DELTA_T
    checked, t_backs = 0, set()
    for robot in SCENARIO.robot_ids:
        t_back, after_ok, span = T_BACK0, False, []
        for _, kind, rec in sorted(events[robot], key=lambda e: e[0]):
            if kind == "decision":  # one a search step; step counts from 1
                assert not span or rec["step"] == span[-1] + 1, (robot, span, rec["step"])
                span.append(rec["step"])
            elif kind == "exchange" and span:
                assert len(span) == t_back, (robot, span, t_back)
                if after_ok:  # the search began at a report: it ended on the lattice
                    assert span[-1] % lattice == 0, (robot, span)
                    checked += 1
                after_ok, span = rec["outcome"] == "ok", []
            elif kind == "t_back":
                assert rec["scheme"] == "stale" and 0 <= rec["p_back"] <= 1
                assert rec["t_back_used"] == t_back
                t_back = rec["t_back"]
                t_backs.add(t_back)
    assert checked >= 2 * SCENARIO.robots, checked
    assert len(t_backs) > 1, t_backs  # the maps set them: not one constant


@pytest.mark.parametrize("kind", ADAPTIVE)
def test_the_mission_flag_and_config_take_every_adaptive_t_back(kind):
    parser = argparse.ArgumentParser()
    _arguments(parser)
    scenario = scenario_from_args(parser.parse_args(["--t-back", kind]))
    assert scenario.t_back == kind
    assert load_mission(scenario.mission_document()).t_back == kind
