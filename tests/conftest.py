"""Shared fixtures of the process tests: a mission's processes (real node servers and robot
agents on 127.0.0.1 free ports), stopped in ``finally`` with SIGTERM, then SIGKILL."""

from __future__ import annotations

import pytest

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
