"""A query into a link that dies mid-flight ends when Zenoh learns the link is gone, not at
the exchange timeout, and its deltas stay in the ledger for the next node, which applies
them exactly once. Real node servers; the robot's Link and Agent in this process.

Which failure can be seen: a node killed (SIGKILL) closes its sockets, so the robot's router
connection ends at once and Zenoh finalizes every query pending on it (the same event takes
the node's liveliness token away). A node merely stopped (SIGSTOP) keeps its connection open:
nothing tells it from a slow node until the lease it announced expires (2 s,
runtime.settings.LEASE_MS; 1 s in a netns mission), so the first test freezes the node (the
query surely in flight, unanswered) and then kills it; the second shows the robot leaving a
frozen node's router for another one's."""

from __future__ import annotations

import json
import signal
import threading
import time

from helpers_agent import agent_with_one_delta
from helpers_oracle import RobotExchanges, applied, assert_exactly_once

from adapters.base import PositionFix
from protocol.config import load_document, load_mission
from protocol.records import MissionRecord, topic
from robot_agent.config import AgentConfig, SimSettings
from robot_agent.link import ROUTE_WAIT_S, Link
from runtime.recording import Recorder
from runtime.settings import open_session, zenoh_config
from sim.mission_scenario import Scenario
from sim.mission_summary import robot_records

SCENARIO = Scenario(mission="t-dead-link", width_cells=10, height_cells=10, nodes=4, robots=1)
TIMEOUT_S = 10.0
KILL_AFTER_S = 1.0
"""How long the query waits at the frozen node before the node dies: long enough that it
was sent (it is sent right after the route check, in milliseconds)."""


def _fix(x_m, y_m) -> PositionFix:
    return PositionFix(x_m=x_m, y_m=y_m, depth_m=0.0, accuracy_m=0.0, time_s=0.0, source="sim")


def two_nodes_and_r01(make_fleet, tmp_path, view: slice = slice(None), **agent_settings):
    """Nodes n01 and n02 running and seen alive by a client of the routers ``view``
    (endpoints), the mission, the two nodes' entries of the mission file, and robot r01's
    config (linked to both routers, starting at the scenario's start) with ``agent_settings``."""
    fleet = make_fleet(SCENARIO)
    for node_id in ("n01", "n02"):
        fleet.start_node(node_id)
    swarm = fleet.client(fleet.endpoints[view])
    swarm.wait_alive("node", ["n01", "n02"], timeout_s=20, procs=fleet.procs)
    mission = load_mission(load_document(fleet.mission_file))
    x, y = SCENARIO.start_xy_m()
    config = AgentConfig(robot_id="r01", mission_file=fleet.mission_file,
                         connect=fleet.endpoints[:2], state_dir=tmp_path / "r01",
                         record=tmp_path / "r01.mcap", sim=SimSettings(start_x_m=x, start_y_m=y),
                         **agent_settings)
    return fleet, swarm, mission, json.loads(fleet.mission_file.read_text())["nodes"][:2], config


def test_an_exchange_into_a_node_killed_mid_flight_ends_early_and_loses_nothing(
        make_fleet, tmp_path):
    fleet, swarm, mission, (n01, n02), config = two_nodes_and_r01(
        make_fleet, tmp_path, exchange_timeout_s=TIMEOUT_S)
    x, y = SCENARIO.start_xy_m()
    recorder = _recorder(config, fleet, mission)
    killer: list[threading.Timer] = []
    with open_session(zenoh_config("client", [], config.connect), "test") as session:
        link = Link(session, mission.mission, "r01").open()
        # n01's token arrives with the subscriber's history a few ms after the link opens:
        # seen before the exchange, so that the exchange's own route check finds it at once.
        assert link.wait_route("n01", 20.0), "no route to n01 before the exchange"
        route_to = link.wait_route

        def route_then_freeze(node_id: str, timeout_s: float) -> bool:
            """The real route check; once it passed for n01, the node freezes (the query
            goes into a node that will not answer) and dies KILL_AFTER_S later."""
            ok = route_to(node_id, timeout_s)
            if ok and node_id == "n01" and not killer:
                fleet.procs.freeze("n01")
                killer.append(threading.Timer(KILL_AFTER_S, fleet.procs.kill, ("n01",)))
                killer[0].start()
            return ok

        link.wait_route = route_then_freeze  # type: ignore[method-assign]
        agent = agent_with_one_delta(config, mission, link, recorder, x, y)
        try:
            t0 = time.monotonic()
            outcome = agent.exchange("n01", _fix(n01["x_m"], n01["y_m"]))
            took_s = time.monotonic() - t0
        finally:
            for timer in killer:
                timer.join()
        assert killer, "the route check to n01 never passed: no query was sent"
        assert outcome == "timeout"
        assert KILL_AFTER_S <= took_s < TIMEOUT_S / 2, took_s
        assert list(agent.ledger.pending) == [1]  # kept for the next node

        assert agent.exchange("n02", _fix(n02["x_m"], n02["y_m"])) == "ok"
        assert agent.ledger.pending == {}
        link.close()
    recorder.close()
    status = swarm.status("n02", include_map=True)
    log = RobotExchanges.read([config.record])
    assert [e.outcome for e in log.exchanges] == ["timeout", "ok"]
    # The record says why: the query was out from the route check until the node died.
    dead, ok = _link_records(config.record)
    assert (dead["ended"], ok["ended"]) == ("route_died", "acked")
    assert KILL_AFTER_S <= dead["in_flight_s"] < TIMEOUT_S / 2, dead
    assert dead["token_wait_s"] == 0.0 and dead["probes"] >= 1, dead  # n01 was seen, answered
    assert applied(status) == {("r01", 1)} == log.acked()
    assert_exactly_once({"n02": status}, mission.grid, log, must_hold=log.acked())
    assert status.map_total == 3.0  # every deposit once



def _link_records(recording) -> list[dict]:
    """The robot's exchange records, as written (``ended``, the route wait, the flight)."""
    return [rec for _kind, rec, _t in robot_records(recording, {"exchange"})]


def _recorder(config: AgentConfig, fleet, mission) -> Recorder:
    """The robot's recorder, opened as the agent's main does (its MissionRecord first)."""
    recorder = config.open_recorder(mission.mission)
    recorder.record(topic("robot", "r01", "mission"), MissionRecord(
        process="robot", process_id="r01", mission=mission.mission,
        mission_config=load_document(fleet.mission_file), started_unix_s=time.time()))
    return recorder


def test_a_robot_notices_a_frozen_node_within_its_exchange_bounds_and_goes_to_another(
        make_fleet, tmp_path):
    """The robot's client holds n01's router when n01 freezes (SIGSTOP: its sockets stay
    open, nothing says it is gone). By the end of the exchange it then tries with n01 (no
    route within ``route_wait_s``), the robot knows n01 gone: n01's lease
    (runtime.settings.LEASE_MS) is shorter; with Zenoh's default 10 s it would still hold
    the frozen router. The next exchange, with n02, gets there (the client reopens on n02's
    router past the frozen one) and delivers the delta n01 never got, once."""
    fleet, swarm, mission, (n01, n02), config = two_nodes_and_r01(
        make_fleet, tmp_path, view=slice(1, 2), exchange_attempts=1)  # the test's view: n02
    x, y = SCENARIO.start_xy_m()
    recorder = _recorder(config, fleet, mission)
    with open_session(zenoh_config("client", [], config.connect), "test") as session:
        link = Link(session, mission.mission, "r01").open()
        assert link.wait_route("n02", 20.0), "no route to n02 before the freeze"
        assert [str(k.dst) for k in session.info.links()] == [config.connect[0]]  # n01's
        agent = agent_with_one_delta(config, mission, link, recorder, x, y)
        fleet.procs.freeze("n01")
        try:
            assert agent.exchange("n01", _fix(n01["x_m"], n01["y_m"])) == "timeout"
            assert link.last_seen["n01"] < float("inf"), "n01's token still held"
            assert list(agent.ledger.pending) == [1]
            assert agent.exchange("n02", _fix(n02["x_m"], n02["y_m"])) == "ok"
        finally:
            fleet.procs.signal("n01", signal.SIGCONT)
        assert agent.ledger.pending == {}
        link.close()
    recorder.close()
    assert applied(swarm.status("n02", include_map=True)) == {("r01", 1)}
    # n01's token was held (over the frozen router) and its probes went unanswered until
    # the route wait ended: nothing was sent into the frozen link.
    frozen, ok = _link_records(config.record)
    assert (frozen["ended"], ok["ended"]) == ("no_probe_answer", "acked")
    assert frozen["token_wait_s"] == 0.0 and frozen["probes"] >= 2, frozen
    assert frozen["in_flight_s"] is None and frozen["route_wait_s"] >= ROUTE_WAIT_S, frozen
