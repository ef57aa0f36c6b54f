"""The process shells: bad config is one line on stderr and a non-zero exit, no traceback;
a running agent stops cleanly on SIGTERM and closes its recording."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
from helpers_agent import sim_agent_toml

from sim.mission_scenario import Scenario


def _run(module, *args):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True,
                          timeout=60)


@pytest.mark.parametrize("module", ["robot_agent", "node_server"])
def test_bad_config_is_one_line_and_exit_2(module, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('robot_id = "r1"\nnode_id = "n1"\nmission_file = "m.toml"\nbogus = 1\n')
    r = _run(module, "--config", str(bad))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    missing = _run(module, "--config", str(tmp_path / "nope.toml"))
    assert missing.returncode == 2 and "cannot read" in missing.stderr


def test_agent_from_toml_runs_and_stops_on_sigterm(make_fleet, tmp_path):
    sc = Scenario(mission="t-cli", width_cells=10, height_cells=10, nodes=1, robots=1,
                  targets=0)
    fleet = make_fleet(sc)
    fleet.start_node("n01")
    swarm = fleet.client()
    swarm.wait_alive("node", ["n01"], timeout_s=30, procs=fleet.procs)
    x, y = sc.start_xy_m()
    toml = sim_agent_toml(tmp_path / "agent.toml", fleet, "r01", x, y, tmp_path / "r01")
    child = fleet.procs.start("r01", "robot_agent", ["--config", str(toml), "--max-steps", "30",
                                                     "--no-durable-writes"])
    swarm.wait_alive("robot", ["r01"], timeout_s=30, procs=fleet.procs)
    child.popen.send_signal(signal.SIGTERM)
    assert child.popen.wait(timeout=20) == 0
    [recording] = (tmp_path / "r01").glob("*_robot-r01_*.mcap")  # named by mission, id, start
    assert recording.stat().st_size > 0


def test_start_position_off_the_grid_is_one_line_and_exit_2(make_fleet, tmp_path):
    sc = Scenario(mission="t-cli-off", width_cells=6, height_cells=6, nodes=1, robots=1,
                  targets=0)
    fleet = make_fleet(sc)
    fleet.start_node("n01")
    fleet.client().wait_alive("node", ["n01"], timeout_s=30, procs=fleet.procs)
    toml = tmp_path / "agent.toml"
    toml.write_text(f'robot_id = "r01"\nmission_file = "{fleet.mission_file}"\n'
                    f'connect = {fleet.endpoints!r}\nstate_dir = "{tmp_path / "r01"}"\n'
                    '[sim]\nstart_x_m = -500.0\nstart_y_m = 40.0\n'.replace("'", '"'))
    r = _run("robot_agent", "--config", str(toml))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0] == "robot-agent: sim.start=(-500.0, 40.0): outside the area of interest"


def test_robot_missing_from_the_sector_roster_is_one_line_and_exit_2(tmp_path):
    """Checked before any link: no node needs to run."""
    doc = Scenario(mission="t-cli-roster", width_cells=6, height_cells=6, nodes=1, robots=2,
                   law="sector").mission_document()
    mission = tmp_path / "mission.json"
    mission.write_text(json.dumps(doc))
    toml = tmp_path / "agent.toml"
    toml.write_text(f'robot_id = "r07"\nmission_file = "{mission}"\n'
                    f'connect = ["tcp/127.0.0.1:9"]\nstate_dir = "{tmp_path / "r07"}"\n'
                    '[sim]\nstart_x_m = 30.0\nstart_y_m = 30.0\n')
    r = _run("robot_agent", "--config", str(toml))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "robot 'r07' is not in the roster" in lines[0] and "'r01', 'r02'" in lines[0]


ISLAND_MISSION = {"mission": "t-cli-island", "cell_m": 10.0,
                  "aoi": [[0, 0], [200, 0], [200, 200], [0, 200]],
                  "aoi_holes": [[[60, 20], [140, 20], [140, 180], [60, 180]]],
                  "nodes": [{"id": "n01", "x_m": 170.0, "y_m": 100.0}]}


@pytest.mark.parametrize(("change", "start", "expected"), [
    ({"nodes": [{"id": "n01", "x_m": 100.0, "y_m": 100.0}]}, (30.0, 100.0),
     "nodes[n01]=(100.0, 100.0): inside hole 0 of the area of interest"),
    ({}, (100.0, 100.0), "sim.start=(100.0, 100.0): inside hole 0 of the area of interest"),
])
def test_a_node_or_a_start_on_the_island_is_one_line_and_exit_2(tmp_path, change, start,
                                                                 expected):
    """Checked before any link: no node needs to run."""
    mission = tmp_path / "mission.json"
    mission.write_text(json.dumps({**ISLAND_MISSION, **change}))
    toml = tmp_path / "agent.toml"
    toml.write_text(f'robot_id = "r01"\nmission_file = "{mission}"\n'
                    f'connect = ["tcp/127.0.0.1:9"]\nstate_dir = "{tmp_path / "r01"}"\n'
                    f'[sim]\nstart_x_m = {start[0]}\nstart_y_m = {start[1]}\n')
    r = _run("robot_agent", "--config", str(toml))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith(f"robot-agent: {expected}"), lines[0]


@pytest.mark.parametrize("module, settings", [
    ("robot_agent", 'robot_id = "r1"\nconnect = ["tcp/127.0.0.1:1"]\n'),
    ("node_server", 'node_id = "n1"\nfleet = ["r1"]\n'),
])
def test_no_durable_writes_is_a_flag_for_this_run_not_a_setting_of_the_file(module, settings,
                                                                            tmp_path):
    """A simulated mission turns syncing off on the command line: the settings file it
    writes, which a vehicle or buoy installs, keeps the default (synced)."""
    import importlib

    from node_server.config import NodeConfig
    from robot_agent.config import AgentConfig
    from runtime.settings import load_settings

    model = AgentConfig if module == "robot_agent" else NodeConfig
    toml = tmp_path / "settings.toml"
    toml.write_text(settings + 'mission_file = "m.toml"\n')
    cli = importlib.import_module(f"{module}.__main__")
    for argv, durable in (([], True), (["--no-durable-writes"], False)):
        flag = cli.parse_args(["--config", str(toml), *argv]).durable_writes
        assert load_settings(model, toml, {"durable_writes": flag}).durable_writes is durable
