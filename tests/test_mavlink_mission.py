"""The robot agent completes a mission through the MAVLink adapter: a real node server, the
MAVLink vehicle simulator as a process, the agent's FSM driving it over UDP."""

from __future__ import annotations

import json

from helpers_mavlink import FAST_SIM, ORIGIN, adapter_config, run_agent, vehicles
from mcap.reader import make_reader

from adapters.mavlink import MavlinkAdapter
from protocol.config import load_mission
from robot_agent.config import AgentConfig
from sim.mission import MissionRunner
from sim.mission_scenario import Scenario

__all__ = ["vehicles"]  # fixture

SCENARIO = Scenario(mission="t-mavlink", width_cells=5, height_cells=5, cell_m=30.0, nodes=1,
                    robots=1, t_back=3.0, targets=0)
STEPS = 8


def test_agent_completes_a_mission_through_the_mavlink_adapter(make_fleet, vehicles, tmp_path):
    fleet = make_fleet(SCENARIO)
    fleet.start_node("n01")
    swarm = fleet.client()
    swarm.wait_alive("node", ["n01"], timeout_s=30, procs=fleet.procs)
    # the node servers work in local metres; the vehicle needs them tied to WGS84
    mission = load_mission(SCENARIO.mission_document() | {"origin": ORIGIN})
    lon, lat = mission.frame.to_wgs84(*SCENARIO.start_xy_m())
    vehicle = vehicles("--lat", str(lat), "--lon", str(lon), *FAST_SIM, "--speedup", "40")
    config = AgentConfig(robot_id="r01", mission_file=fleet.mission_file, connect=fleet.endpoints,
                         state_dir=tmp_path / "r01", record=tmp_path / "r01.mcap", max_steps=STEPS,
                         exchange_timeout_s=2.0, max_fix_age_s=80.0)  # 2 s of wall time
    agent = run_agent(config, mission, lambda _session: MavlinkAdapter(
        adapter_config(f"udpout:127.0.0.1:{vehicle.port}", vehicle_speedup=40.0), mission,
        robot_id="r01"), 60.0)
    assert agent.step == STEPS
    status = swarm.status("n01")
    assert "r01" in status.version  # the node applied the robot's deltas
    with open(config.record, "rb") as f:
        records = [(c.topic, json.loads(m.data)) for _s, c, m in make_reader(f).iter_messages()]
    assert [r["outcome"] for t, r in records if t.endswith("/exchange")][:1] == ["ok"]
    fixes = [r for t, r in records if t.endswith("/fix")]
    assert fixes and all(r["source"] == "gps" and r["trusted"] for r in fixes)


def test_swarm_sim_mission_runs_its_robots_through_mavlink(tmp_path):
    """``swarm-sim mission --vehicle mavlink``: one vehicle simulator per robot, whose payload
    process publishes the targets it passes; the robots find them as sim robots do."""
    scenario = Scenario(mission="t-mavlink-swarm", width_cells=8, height_cells=8, nodes=1,
                        robots=2, steps=12, t_back=4.0, targets=5, sensor_range_m=60.0,
                        clock="realtime", vehicle="mavlink")
    summary = MissionRunner(scenario, tmp_path / "run").run()
    assert set(summary["exit_codes"]) == {"n01", "r01", "r02", "r01-vehicle", "r02-vehicle"}
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    assert summary["exchanges_ok"] >= 2 and summary["errors"] == 0
    found = summary["targets_found"]
    assert found, "a MAVLink mission found no targets"
    assert set(found) <= {t["id"] for t in scenario.target_positions()}
