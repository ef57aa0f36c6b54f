"""swarm-station against real simulated missions, from the client side of the Foxglove
WebSocket protocol (subprotocol foxglove.sdk.v1: serverInfo, advertise, subscribe, binary
message data): valid messages for the advertised schemas, moving robots, rising coverage,
targets once found; a node killed shows down within 2 s and up after its restart; the station
outlives every node; a client that stops reading stalls nothing."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jsonschema
import pytest
from helpers_station import FoxgloveClient, StationProcess, connect_station, schema_of

from review.reader import open_log
from sim.mission import MissionRunner
from sim.mission_procs import free_port
from sim.mission_scenario import Scenario

STATION_FLAGS = ["--poll-s", "0.3", "--map-period-s", "1"]
PACE_S = 0.06
"""Wall time added to each tick, so that a small mission spans many telemetry periods (1 s)
after the station has started: at 0.03 s a run on a quiet machine (120 ticks, 3.6 s) left
the station, which takes a second or two to start, with only two fixes of one robot."""


LAYOUT = Path(__file__).parents[1] / "deploy" / "foxglove-layout.json"


def _station_topics(node) -> set[str]:
    """The station topics a layout's panels name (``/station/map_version.coverage`` ...)."""
    if isinstance(node, dict):
        return set().union(*(_station_topics(k) | _station_topics(v) for k, v in node.items()))
    if isinstance(node, list):
        return set().union(*(_station_topics(v) for v in node)) if node else set()
    if isinstance(node, str) and node.startswith("/station/"):
        return {node.split(".")[0].split("{")[0]}
    return set()


def _recorded_fixes(station_log: Path, robot_id: str) -> str:
    """What the station itself recorded of a robot's fixes: tells a client that missed them
    from a station that never had them (a rare failure, seen once in a full suite)."""
    topic, log = f"/robot/{robot_id}/fix", open_log(station_log)
    times = [m.log_time_ns for m in log.messages() if m.topic == topic]
    return f"the station recorded {len(times)} fixes of {robot_id}" + (
        f", the first {(times[0] - log.first_log_time_ns) / 1e9:.1f} s in" if times else "")


def _node_is(client: FoxgloveClient, node_id: str, status: str, after: float):
    def check():
        for m in reversed(client.got("/station/status")):
            if m.at_monotonic < after:
                return None
            if any(r["id"] == node_id and r["status"] == status for r in m.data["rows"]):
                return m
        return None
    return check


def test_station_serves_a_live_mission_over_foxglove_websocket(tmp_path: Path) -> None:
    scenario = Scenario(mission="t-station", width_cells=12, height_cells=12, nodes=1, robots=3,
                        steps=120, law="local", t_back=15.0, targets=3, record_decisions=False)
    parts: dict = {}

    def on_step(step, fleet):
        if step == 0:
            parts["station"] = StationProcess(fleet.mission_file, fleet.endpoints,
                                              tmp_path / "station.mcap", STATION_FLAGS)
            parts["client"] = FoxgloveClient(parts["station"].url)
            parts["stalled"] = FoxgloveClient(parts["station"].url, read=False)
            parts["t0"] = time.monotonic()
        time.sleep(PACE_S)

    try:
        summary = MissionRunner(scenario, tmp_path / "m", on_step=on_step).run()
        run_s = time.monotonic() - parts["t0"]
        client: FoxgloveClient = parts["client"]
        client.wait_for(lambda: client.got("/node/n01/target"), 10, "target")
    finally:
        for name in ("client", "stalled"):
            if name in parts:
                parts[name].close()
        code = parts["station"].stop() if "station" in parts else None
    assert code == 0, (code, parts["station"].stderr()[-4000:])
    assert summary["converged"] and summary["targets_found"]

    assert client.server_info["op"] == "serverInfo" and "t-station" in client.server_info["name"]
    topics = client.topics()
    assert {"/station/map", "/station/map_version", "/station/scene", "/station/log",
            "/station/status", "/robot/r01/fix", "/node/n01/map_version"} <= set(topics)
    assert topics["/station/map"]["schemaName"] == "foxglove.Grid"
    assert topics["/station/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert topics["/station/log"]["schemaName"] == "foxglove.Log"
    for name, channel in topics.items():  # every message is valid for its channel's schema
        schema = schema_of(channel)
        for m in client.got(name)[-20:]:
            jsonschema.validate(m.data, schema)

    for r in scenario.robot_ids:  # positions move, live
        fixes = {(m.data["x_m"], m.data["y_m"]) for m in client.got(f"/robot/{r}/fix")}
        assert len(fixes) >= 3, (r, fixes, _recorded_fixes(tmp_path / "station.mcap", r))
    scene = client.got("/station/scene")[-1].data["entities"]
    assert {f"robot/{r}" for r in scenario.robot_ids} <= {e["id"] for e in scene}

    coverage = [m.data["coverage"] for m in client.got("/station/map_version")]
    assert len(coverage) >= 2 and coverage[-1] > coverage[0], coverage
    # The network map lacks only what robots deposited after their last exchange.
    assert 0.3 < coverage[-1] <= summary["coverage"], (coverage, summary["coverage"])

    found = summary["targets_found"]  # every target found appears, with who reported it
    shown = {m.data["target_id"]: m.data for t in topics if t.endswith("/target")
             for m in client.got(t)}
    assert set(found) <= set(shown), (found, shown)
    for target_id, hit in found.items():
        assert hit["robot_id"] in shown[target_id]["reported_by"]
    lines = [m.data["message"] for m in client.got("/station/log")]
    assert any(line.startswith(f"target {next(iter(found))} found") for line in lines), lines

    # The client that never read stalled neither the station nor the mission: the reading
    # client kept getting the status table (every 0.5 s) throughout.
    status_times = [m.at_monotonic for m in client.got("/station/status")]
    assert len(status_times) >= 0.5 * run_s / 0.5, (len(status_times), run_s)
    gaps = [b - a for a, b in zip(status_times, status_times[1:], strict=False)]
    assert max(gaps) < 3.0, max(gaps)

    live_panels = _station_topics(json.loads(LAYOUT.read_text())["configById"])
    assert live_panels and live_panels <= set(topics), live_panels - set(topics)

    log = open_log(tmp_path / "station.mcap")  # the station recorded what it served
    recorded = {m.topic for m in log.messages()}
    assert {"/station/map", "/station/status", "/robot/r01/fix"} <= recorded
    assert log.mission.process == "station"


def test_node_down_within_2_s_and_back_and_the_station_outlives_every_node(
        tmp_path: Path) -> None:
    scenario = Scenario(mission="t-station-kill", width_cells=16, height_cells=16, nodes=4,
                        robots=2, steps=120, law="local", t_back=10.0, targets=0,
                        record_decisions=False, exchange_timeout_s=1.0)
    parts: dict = {"down_s": []}
    victim = "n01"  # the station's own router: it fails over to the next
    port = free_port()

    def on_step(step, fleet):
        if step == 0:  # swarm-sim mission --station started it with the nodes
            parts["station"] = fleet.procs.children["station"]
            parts["client"] = client = connect_station(f"ws://127.0.0.1:{port}", fleet)
            client.wait_for(_node_is(client, victim, "ok", 0), 15, f"{victim} up")
        client = parts["client"]
        if step == 30:
            killed = time.monotonic()
            fleet.procs.kill(victim)
            seen = client.wait_for(_node_is(client, victim, "down", killed), 10, f"{victim} down")
            parts["down_s"].append(seen.at_monotonic - killed)
        if step == 40:
            restarted = time.monotonic()
            fleet.start_node(victim)
            client.wait_for(_node_is(client, victim, "ok", restarted), 30, f"{victim} back")
        if step == 70:  # every node goes away, and comes back
            gone = time.monotonic()
            for n in scenario.node_ids:
                fleet.procs.kill(n)
            for n in scenario.node_ids:
                client.wait_for(_node_is(client, n, "down", gone), 15, f"{n} down")
            back = time.monotonic()
            for n in scenario.node_ids:
                fleet.start_node(n)
            for n in scenario.node_ids:
                client.wait_for(_node_is(client, n, "ok", back), 30, f"{n} back")
            fleet.client().wait_alive("node", scenario.node_ids, 30, fleet.procs)

    try:
        runner = MissionRunner(scenario, tmp_path / "m", on_step=on_step, station_port=port)
        summary = runner.run()
        client: FoxgloveClient = parts["client"]
        lines = [m.data["message"] for m in client.got("/station/log")]
    finally:
        if "client" in parts:
            parts["client"].close()
    station = parts["station"]
    assert summary["exit_codes"]["station"] == 0, station.tail()
    assert summary["converged"]
    assert parts["down_s"] and parts["down_s"][0] <= 2.0, parts["down_s"]
    assert f"node {victim}: down" in lines and any(
        line.startswith(f"node {victim}: up") for line in lines), lines
    assert all(f"node {n}: down" in lines for n in scenario.node_ids)


@pytest.mark.slow
def test_station_watches_a_secured_mission_as_an_operator(tmp_path: Path) -> None:
    """With mutual TLS and the fleet ACL, the station (operator "runner", --zenoh-config) reads
    the robots' and nodes' telemetry and queries the nodes' status."""
    scenario = Scenario(mission="t-station-sec", width_cells=10, height_cells=10, nodes=1,
                        robots=2, steps=150, law="local", t_back=10.0, targets=0,
                        record_decisions=False, secure="mtls")
    port = free_port()
    parts: dict = {}

    def on_step(step, fleet):
        if step == 0:
            parts["client"] = client = connect_station(f"ws://127.0.0.1:{port}", fleet)
            client.wait_for(_node_is(client, "n01", "ok", 0), 30, "n01 up")
        time.sleep(PACE_S)

    try:
        summary = MissionRunner(scenario, tmp_path / "m", on_step=on_step,
                                station_port=port).run()
        client: FoxgloveClient = parts["client"]
        client.wait_for(lambda: client.got("/station/map_version"), 10, "network map")
    finally:
        if "client" in parts:
            parts["client"].close()
    assert summary["exit_codes"]["station"] == 0
    for r in scenario.robot_ids:  # robot telemetry got through the ACL
        fixes = [m.data for m in client.got(f"/robot/{r}/fix")]
        assert len({(f["x_m"], f["y_m"]) for f in fixes if f["source"] == "live"}) >= 2, fixes
    assert client.got("/node/n01/map_version")  # and the status queries
