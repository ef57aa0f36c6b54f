"""``swarm-sim mission --mission FILE``: a mission file rehearsed unchanged by real processes
over Zenoh on 127.0.0.1 (stepped clock).

One run of deploy/missions/bay.toml (an L-shaped bay with an island, three nodes, four robots,
the station on) serves most checks: every delta delivered exactly once, no robot's track on
the island, every foxglove.LocationFix (robots, nodes, targets) in the bay, in the MCAP files
read back with mcap's reader and from the station over its Foxglove WebSocket, and the
settings it wrote are a deployment's."""

from __future__ import annotations

import argparse
import json
import shutil
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest
from helpers_oracle import RobotExchanges, assert_exactly_once
from helpers_station import FoxgloveClient, connect_station
from mcap.reader import make_reader
from shapely.geometry import LineString, Point, Polygon, shape

from protocol.config import ConfigError, load_document, load_mission
from robot_agent.config import AgentConfig
from runtime.fleet import FleetFile
from runtime.settings import load_settings
from sim.cli import _mission_world
from sim.cli import main as swarm_sim
from sim.mission import MissionRunner
from sim.mission_cli import _arguments, format_summary, main, scenario_from_args
from sim.mission_file import file_scenario
from sim.mission_procs import free_port
from sim.mission_summary import robot_records

SHIPPED_BAY = Path(__file__).parents[1] / "deploy" / "missions" / "bay.toml"


@pytest.fixture(scope="module")
def bay_file(tmp_path_factory) -> Path:
    """The shipped bay without its rehearsal targets (these tests place their own)."""
    path = tmp_path_factory.mktemp("bay-file") / "bay.toml"
    text = SHIPPED_BAY.read_text()
    cut = text.find("\n# Known targets")
    path.write_text(text if cut < 0 else text[:cut + 1])
    assert "targets" not in load_document(path)
    return path
STEPS = 120
"""Enough for each robot's first report (dynamic t_back starts at 50 steps) and a target or
two in a registry, few enough for a short test."""


@pytest.fixture(scope="module")
def bay(tmp_path_factory, bay_file):
    """The bay mission run once: 4 robots (``--robots 4``: the file names none), 40 targets
    at random accessible cells, the station on; its summary, runner and station client."""
    scenario = file_scenario(bay_file, {"robots": 4, "steps": STEPS, "targets": 40, "seed": 2,
                                   "record_decisions": False})
    port = free_port()
    parts: dict = {}

    def on_step(step, fleet):
        if step == 0:  # the station shows the chart and the nodes before the robots move
            client = parts["client"] = connect_station(f"ws://127.0.0.1:{port}", fleet)
            client.wait_for(lambda: client.got("/station/chart") and all(
                client.got(f"/node/{n}/location") for n in scenario.node_ids), 30, "chart")
        if step == scenario.steps // 2:  # robots' telemetry is 1 Hz of wall time: the clock
            # waits here until each robot, moved since its last message, has sent one more
            client = parts["client"]
            client.wait_for(lambda: all(len(client.got(f"/robot/{r}/location")) >= 2
                                        for r in scenario.robot_ids), 30, "a second location")
        if step == scenario.steps:  # the channels, before the station stops and withdraws them
            parts["topics"] = parts["client"].topics()

    runner = MissionRunner(scenario, tmp_path_factory.mktemp("bay") / "m", on_step=on_step,
                           station_port=port, quiet=True)
    try:
        summary = runner.run()
    finally:
        if "client" in parts:
            parts["client"].close()
    mission = load_mission(load_document(bay_file))
    return SimpleNamespace(summary=summary, runner=runner, client=parts["client"],
                           topics=parts["topics"],
                           mission=mission, scenario=scenario,
                           islands=[Polygon(r) for r in mission.aoi_polygon.interiors])


def _in_bay(bay, latitude: float, longitude: float) -> bool:
    x, y = bay.mission.frame.to_local(longitude, latitude)
    return bay.mission.aoi_polygon.contains(Point(x, y))


def test_the_file_runs_unchanged_and_every_delta_arrives_exactly_once(bay, bay_file) -> None:
    s, fleet = bay.summary, bay.runner.fleet
    assert fleet.mission_file.read_bytes() == bay_file.read_bytes()
    assert s["steps"] == STEPS - 1 or s["steps"] == STEPS, s["steps"]
    assert s["converged"] and s["errors"] == 0 and s["refusals"] == 0
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    assert sorted(s["nodes"]) == ["n1", "n2", "n3"] and s["robots_remaining"] == 4
    log = RobotExchanges.read(fleet.recordings())
    assert s["exchanges_ok"] >= 4 and log.acked(), s["exchanges_ok"]
    assert_exactly_once(bay.runner.final_status, bay.runner.grid, log, must_hold=log.acked())


def test_no_robot_track_enters_the_island(bay) -> None:
    """The ground truth (the simulated vehicles' fixes, noise-free): no position and no leg
    between two positions on the island, and every deposit in an accessible cell."""
    tracks: dict[str, list[tuple[float, float]]] = {}
    accessible = bay.runner.grid.accessible
    for path in bay.runner.fleet.recordings():
        if path.parent.parent.name != "robots":  # the station's: fixes heard over telemetry
            continue
        for kind, rec, _ in robot_records(path, {"fix", "deposit"}):
            if kind == "fix":
                tracks.setdefault(rec["robot_id"], []).append((rec["x_m"], rec["y_m"]))
            else:
                assert accessible[rec["cell_i"], rec["cell_j"]], rec
    assert sorted(tracks) == bay.scenario.robot_ids
    (island,) = bay.islands
    for robot_id, track in tracks.items():
        assert len(track) >= STEPS - 1, (robot_id, len(track))  # a fix a step
        assert island.intersection(LineString(track)).length == 0.0, robot_id


def test_every_location_fix_in_the_recordings_is_in_the_bay(bay) -> None:
    """Robots, nodes and targets on the Map panel (foxglove.LocationFix) and the chart
    (foxglove.GeoJSON), as mcap's reader reads the processes' files back."""
    fixes: dict[str, list[dict]] = {}
    charts = []
    for path in bay.runner.fleet.recordings():
        if path.parent.name == "station":
            continue
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages():
                if schema is not None and schema.name == "foxglove.LocationFix":
                    fixes.setdefault(channel.topic, []).append(json.loads(message.data))
                elif schema is not None and schema.name == "foxglove.GeoJSON":
                    charts.append(json.loads(json.loads(message.data)["geojson"]))
    for r in bay.scenario.robot_ids:
        assert len(fixes[f"/robot/{r}/location"]) >= STEPS - 1
    for n in bay.scenario.node_ids:
        (node,) = fixes[f"/node/{n}/location"]
        assert node["frame_id"] == n
    registered = {t["target_id"] for t in bay.summary["registry"]}
    located = {f["frame_id"] for t, fs in fixes.items() if t.endswith("/target_location")
               for f in fs}
    assert registered and located == registered, (registered, located)
    outside = [(t, f) for t, fs in fixes.items() for f in fs
               if not _in_bay(bay, f["latitude"], f["longitude"])]
    assert not outside, outside[:3]
    assert len(charts) == len(bay.scenario.node_ids) + len(bay.scenario.robot_ids)
    _check_chart(bay, charts[0])


def _check_chart(bay, chart: dict) -> None:
    """The AOI with its island as a hole, the island, the three nodes; in WGS84."""
    frame = bay.mission.frame
    features = {f["properties"]["name"]: f["geometry"] for f in chart["features"]}
    aoi = shape(features["AOI of mission bay"])
    assert len(aoi.interiors) == 1
    corners = [frame.to_local(lon, lat) for lon, lat in aoi.exterior.coords]
    expected = bay.mission.aoi_polygon.exterior.coords
    assert all(abs(x - ex) < 0.01 and abs(y - ey) < 0.01
               for (x, y), (ex, ey) in zip(corners, expected, strict=True))
    assert shape(features["island 1"]).area > 0
    for n in bay.mission.nodes:
        lon, lat = features[f"node {n.id}"]["coordinates"]
        x, y = frame.to_local(lon, lat)
        assert abs(x - n.x_m) < 0.01 and abs(y - n.y_m) < 0.01


def test_the_station_shows_the_bay_on_the_map_panel(bay) -> None:
    """Over its Foxglove WebSocket: the chart, the nodes, the robots and the targets in the
    registries as foxglove.LocationFix, every one in the bay."""
    client: FoxgloveClient = bay.client
    topics = bay.topics
    assert topics["/station/chart"]["schemaName"] == "foxglove.GeoJSON"
    _check_chart(bay, json.loads(client.got("/station/chart")[-1].data["geojson"]))
    location_topics = [t for t, c in topics.items() if c["schemaName"] == "foxglove.LocationFix"]
    for r in bay.scenario.robot_ids:
        assert len(client.got(f"/robot/{r}/location")) >= 2, r
    for n in bay.mission.nodes:
        fix = client.got(f"/node/{n.id}/location")[-1].data
        x, y = bay.mission.frame.to_local(fix["longitude"], fix["latitude"])
        assert abs(x - n.x_m) < 0.01 and abs(y - n.y_m) < 0.01
    shown = {m.data["target_id"] for t in topics if t.endswith("/target") for m in client.got(t)}
    located = {m.data["frame_id"] for t in location_topics if t.endswith("/target_location")
               for m in client.got(t)}
    assert shown and located == shown, (shown, located)
    outside = [m.data for t in location_topics for m in client.got(t)
               if not _in_bay(bay, m.data["latitude"], m.data["longitude"])]
    assert not outside, outside[:3]


def test_the_settings_it_wrote_are_a_deployments(bay) -> None:
    """robot-<id>.toml, node-<id>.toml and fleet.toml in deploy/examples' format: the agent's
    file with its adapter section swapped for a vehicle's is a valid vehicle's settings."""
    config = bay.runner.fleet.root / "config"
    fleet = FleetFile.model_validate(tomllib.loads((config / "fleet.toml").read_text()))
    assert [n.id for n in fleet.nodes] == ["n1", "n2", "n3"] and len(fleet.robots) == 4
    for n in fleet.nodes:
        node = tomllib.loads((config / f"node-{n.id}.toml").read_text())
        assert node["listen"] == n.listen and node["mission_file"] == str(
            bay.runner.fleet.mission_file)
    robot = tomllib.loads((config / "robot-r01.toml").read_text())
    assert robot["adapter"] == "sim" and "clock" not in robot  # stepped: on its command line
    example = tomllib.loads((SHIPPED_BAY.parents[1] / "examples" / "robot-r1.toml").read_text())
    del robot["sim"]
    robot.update(adapter="mavlink", mavlink=example["mavlink"])
    vehicle = config.parent / "vehicle-r01.toml"
    vehicle.write_text(_toml(robot))
    settings = load_settings(AgentConfig, vehicle, {})
    assert settings.adapter == "mavlink" and settings.clock == "realtime"
    assert settings.mavlink is not None and settings.mavlink.connection == "/dev/ttyACM0:115200"


def _toml(doc: dict) -> str:
    import tomli_w

    return tomli_w.dumps(doc)


# -- the command line --------------------------------------------------------------------


def _one_line(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm-sim mission: ") and "\n" not in err, err
    return err


@pytest.mark.parametrize(("flags", "says"), [
    (["--law", "local"], "--law: the mission file"),
    (["--nodes", "4"], "sets its nodes"),
    (["--start", "250,250"], "start=(250.0, 250.0): inside hole 0 of the area of interest"),
    (["--start", "east"], "start='east': expected X,Y"),
    (["--paper-scale"], "--paper-scale"),
    (["--vehicle", "mavlink", "--clock", "stepped"], "a MAVLink vehicle runs on the realtime"),
])
def test_bad_options_with_a_mission_file_are_one_line_and_exit_2(capsys, tmp_path, flags, says, bay_file):
    err = _one_line(capsys, ["--mission", str(bay_file), "--out", str(tmp_path), *flags])
    assert says in err, err


def test_a_roster_start_and_targets_come_from_the_file(tmp_path, capsys) -> None:
    path = tmp_path / "cove.toml"
    path.write_text("\n".join([
        'mission = "cove"', "aoi = [[0, 0], [300, 0], [300, 200], [0, 200]]", "cell_m = 10",
        'nodes = [{ id = "buoy", x_m = 250, y_m = 100 }]', 'robots = ["a", "b"]',
        "start_m = [50, 50]", "robot_starts_m = { b = [60, 150] }",
        '[[targets]]\nid = "wreck"\nx_m = 120\ny_m = 80', ""]))
    scenario = file_scenario(path, {})
    assert scenario.robot_ids == ["a", "b"] and scenario.node_ids == ["buoy"]
    assert scenario.start_xy_m("a") == (50.0, 50.0) and scenario.start_xy_m("b") == (60.0, 150.0)
    assert scenario.target_positions() == [{"id": "wreck", "x_m": 120.0, "y_m": 80.0}]
    assert file_scenario(path, {}, start=(20.0, 20.0)).start_xy_m("b") == (20.0, 20.0)
    assert "names its robots" in _one_line(capsys, ["--mission", str(path), "--robots", "3",
                                                    "--out", str(tmp_path)])
    assert "places its targets" in _one_line(capsys, ["--mission", str(path), "--targets", "3",
                                                      "--out", str(tmp_path)])
    assert "has no origin" in _one_line(capsys, ["--mission", str(path), "--vehicle", "mavlink",
                                                 "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match=r"robot_starts_m\[b\]=\(60.0, 250.0\): outside"):
        file_scenario(_edited(path, "[60, 150]", "[60, 250]"), {})
    with pytest.raises(ConfigError, match=r"robot_starts_m: \['c'\] not in the roster"):
        file_scenario(_edited(path, "{ b = ", "{ c = "), {})


def _edited(path: Path, old: str, new: str) -> Path:
    out = path.with_name(f"edited-{path.name}")
    out.write_text(path.read_text().replace(old, new))
    return out


def test_random_targets_are_on_water_and_seeded(bay_file) -> None:
    scenario = file_scenario(bay_file, {"targets": 30, "seed": 5})
    targets = scenario.target_positions()
    grid = scenario.grid()
    assert len({(t["x_m"], t["y_m"]) for t in targets}) == 30
    assert all(grid.accessible[grid.cell_of(t["x_m"], t["y_m"])] for t in targets)
    assert targets == file_scenario(bay_file, {"targets": 30, "seed": 5}).target_positions()
    assert targets != file_scenario(bay_file, {"targets": 30, "seed": 6}).target_positions()


def test_a_mavlink_vehicle_takes_the_realtime_clock_by_itself(bay_file) -> None:
    p = argparse.ArgumentParser()
    _arguments(p)
    scenario = scenario_from_args(p.parse_args(["--mission", str(bay_file), "--vehicle", "mavlink"]))
    assert scenario.clock == "realtime" and scenario.origin_lat_deg == 41.934899
    assert scenario_from_args(p.parse_args(["--vehicle", "mavlink"])).clock == "realtime"


def test_the_batch_simulator_starts_where_the_file_says(tmp_path, capsys, bay_file) -> None:
    """``swarm-sim run --mission`` and the rehearsal share the start rule (``start_m``)."""
    path = tmp_path / "bay-start.toml"
    shutil.copyfile(bay_file, path)
    with path.open("a") as f:
        f.write("start_m = [1100, 100]\n")
    world = _mission_world(str(path), None)
    assert world.start == load_mission(load_document(path)).grid.cell_of(1100, 100)
    assert world.start == file_scenario(path, {}).start_cell()
    path.write_text(path.read_text().replace("[1100, 100]", "[250, 250]"))  # on the island
    assert swarm_sim(["run", "--mission", str(path), "--robots", "2", "--steps", "5"]) == 2
    assert "start_m=(250.0, 250.0): inside hole 0" in capsys.readouterr().err


# -- an island between the robots and the only node ---------------------------------------

ISLAND_BETWEEN = "\n".join([
    'mission = "behind-island"', "aoi = [[0, 0], [1000, 0], [1000, 1000], [0, 1000]]",
    "aoi_holes = [[[400, 200], [600, 200], [600, 800], [400, 800]]]", "cell_m = 20",
    'nodes = [{ id = "n1", x_m = 800, y_m = 500 }]', "start_m = [200, 500]", "law = 'global'",
    "t_back = T_BACK", ""])
"""A 1 km square, the start west of a 200 x 600 m island, the only node east of it: the
straight line from the start to the node is land."""


@pytest.mark.parametrize("t_back", [10, 40])
def test_robots_behind_an_island_report_at_every_t_back(tmp_path, t_back) -> None:
    """Every robot reports: it finds its way round the island to the node, and back."""
    path = tmp_path / "behind-island.toml"
    path.write_text(ISLAND_BETWEEN.replace("T_BACK", str(t_back)))
    assert Point(500, 500).within(load_mission(load_document(path)).aoi_polygon) is False
    scenario = file_scenario(path, {"robots": 3, "steps": t_back + 70, "targets": 0,
                                    "record_decisions": False})
    runner = MissionRunner(scenario, tmp_path / "m", quiet=True)
    s = runner.run()
    log = RobotExchanges.read(runner.fleet.recordings())
    reported = {e.robot_id for e in log.exchanges if e.outcome == "ok"}
    assert reported == set(scenario.robot_ids), (reported, format_summary(s))
    assert_exactly_once(runner.final_status, runner.grid, log, must_hold=log.acked())


def test_the_bay_with_mavlink_vehicles_on_the_clock_they_need(tmp_path, capsys, bay_file) -> None:
    """``--vehicle mavlink`` without ``--clock``: the realtime clock, chosen for it; each
    agent's settings name the MAVLink adapter at its vehicle's speed-up (so that supervision
    and fix ages are in the vehicle's seconds), and its vehicle stays in the bay."""
    assert main(["--mission", str(bay_file), "--vehicle", "mavlink", "--robots", "2", "--steps", "6",
                 "--targets", "0", "--time-scale", "25", "--no-decisions",
                 "--out", str(tmp_path)]) == 0
    assert "realtime clock" in capsys.readouterr().out
    (run,) = tmp_path.iterdir()
    robot = tomllib.loads((run / "config" / "robot-r01.toml").read_text())
    assert robot["adapter"] == "mavlink" and "sim" not in robot
    assert robot["mavlink"]["vehicle_speedup"] == 25.0  # the vehicle's --speedup
    assert robot["mavlink"]["rates_hz"]["GLOBAL_POSITION_INT"] >= 25.0  # a fix a vehicle second
    mission = load_mission(load_document(bay_file))
    fixes = [(rec["x_m"], rec["y_m"]) for path in sorted(run.glob("robots/*/*.mcap"))
             for _, rec, _ in robot_records(path, {"fix"})]
    assert len(fixes) >= 12 and all(mission.aoi_polygon.contains(Point(p)) for p in fixes)
