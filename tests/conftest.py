"""Shared fixtures of the process tests: a mission's processes (real node servers and robot
agents on 127.0.0.1 free ports), stopped in ``finally`` with SIGTERM, then SIGKILL."""

from __future__ import annotations

import json
import os
from typing import Any

import pytest

from sim import netns
from sim.mission_fleet import Fleet
from sim.mission_scenario import Scenario


@pytest.fixture
def make_fleet(tmp_path):
    """``make_fleet(scenario) -> Fleet``; every process and client of it is stopped and
    closed at the end of the test, whatever happened."""
    made: list[Fleet] = []

    def make(scenario: Scenario) -> Fleet:
        fleet = Fleet(scenario, tmp_path / f"fleet{len(made)}")
        made.append(fleet)
        return fleet

    try:
        yield make
    finally:
        for fleet in made:
            fleet.close(grace_s=5.0)


@pytest.fixture
def one_node(make_fleet):
    """``one_node(scenario) -> (fleet, swarm client, node n01's entry of the mission file)``:
    node n01 of ``scenario`` running and seen alive by the client."""

    def start(scenario: Scenario) -> tuple[Fleet, Any, dict]:
        fleet = make_fleet(scenario)
        fleet.start_node("n01")
        swarm = fleet.client()
        swarm.wait_alive("node", ["n01"], timeout_s=20, procs=fleet.procs)
        return fleet, swarm, json.loads(fleet.mission_file.read_text())["nodes"][0]

    return start


@pytest.fixture(scope="session", autouse=True)
def no_namespace_left_behind():
    """After the whole suite: no network namespace of this process's missions remains (each
    removes its own at its end, passed or failed; sim/netns.py)."""
    yield
    left = netns.namespaces(f"{netns.PREFIX}{os.getpid()}-")
    assert not left, f"network namespaces left behind: {left}"


LONGEST_FILES = (
    "test_mission_netns.py", "test_sim_sweep_cluster.py", "test_mavlink_faults.py",
    "test_mission_file.py", "test_mavlink_ardupilot.py", "test_deploy_faults.py",
    "test_review_memory.py", "test_sim_plan.py", "test_deploy_acl.py", "test_station.py",
)
"""The files that take longest (``pytest --durations=0``, summed by file), longest first."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The longest files first, the rest in their order: the workers take whole files
    (``--dist loadfile``), and one of these started last would keep the suite waiting on a
    single worker while the others are done."""
    rank = {name: i for i, name in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
