"""``swarm-sim mission --network netns`` with real network namespaces, veths, bridges and real
Zenoh: a robot linked to a node only while inside its gate delivers every delta exactly once;
a backbone partition (a bridge port down) heals to identical maps while a node's access
point flaps during exchanges; an exchange whose link goes down mid-way ends at the Zenoh
lease, not at its timeout, and the next node applies its delta once; nothing is left
behind, even by a runner killed with SIGKILL.

Skipped, with the reason, only where network namespaces cannot be created (not root, not
Linux); CI runs as root and runs them."""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
from helpers_oracle import RobotExchanges, applied, assert_exactly_once
from test_mission_lifecycle import processes_under, wait_none_under, wait_running

from protocol.config import load_mission
from sim import netns, netns_fleet, netns_topology
from sim.mission import MissionRunner
from sim.mission_cli import format_summary
from sim.mission_scenario import Scenario
from sim.mission_summary import robot_records

WHY_NOT = netns.available()
pytestmark = pytest.mark.skipif(WHY_NOT is not None, reason=f"no network namespaces: {WHY_NOT}")


def _grid(scenario: Scenario):
    return load_mission(scenario.mission_document()).grid


def _same_maps(final_status: dict) -> bool:
    maps = [(tuple(s.map.cells), tuple(s.map.values)) for s in final_status.values()]
    return all(m == maps[0] for m in maps)


GATE = Scenario(mission="t-ns-gate", width_cells=16, height_cells=16, nodes=4, robots=2,
                steps=80, law="local", t_back=6.0, targets=0, record_decisions=False,
                exchange_timeout_s=2.0, network="netns", link_range_m=5.0)
"""An AUV's link: the gate itself (5 m, half a cell): up only while the robot is at a node."""


def test_a_robot_linked_only_at_the_node_delivers_every_delta_exactly_once(tmp_path):
    runner = MissionRunner(GATE, tmp_path / "m")
    s = runner.run()
    assert s["steps"] == GATE.steps and s["converged"], format_summary(s)
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert s["exchanges_ok"] >= 4 and s["errors"] == 0 and s["refusals"] == 0, format_summary(s)
    net = s["network"]
    assert sum(net["reconnects"].values()) >= 4, net["reconnects"]
    log = RobotExchanges.read(runner.fleet.recordings())
    assert_exactly_once(runner.final_status, _grid(GATE), log, must_hold=log.acked())
    # Every delta a robot sent was acknowledged by some node before the mission's end, but
    # those of its last visit, if that one failed.
    unacked = set(log.deltas) - log.acked()
    last_sent = {r: max((e for e in log.exchanges if e.robot_id == r), key=lambda e: e.log_ns).sent
                 for r in GATE.robot_ids if any(e.robot_id == r for e in log.exchanges)}
    assert unacked <= set().union(*last_sent.values()), sorted(unacked)
    assert _same_maps(runner.final_status)
    assert not netns.namespaces(runner.fleet.prefix)  # type: ignore[attr-defined]


REALTIME = GATE.model_copy(update={"mission": "t-ns-rt", "robots": 1, "steps": 40,
                                   "clock": "realtime", "time_scale": 20.0})
"""The gate-only link under the realtime clock: the vehicle drives in (scaled) wall time, so
its link comes up while it closes in on the node, not at a tick the runner waits for."""


def test_under_the_realtime_clock_a_robot_linked_only_at_the_node_delivers_exactly_once(
        tmp_path):
    runner = MissionRunner(REALTIME, tmp_path / "m")
    s = runner.run()
    assert s["steps"] >= REALTIME.steps and s["converged"], format_summary(s)
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert s["exchanges_ok"] >= 2 and s["errors"] == 0 and s["refusals"] == 0, format_summary(s)
    log = RobotExchanges.read(runner.fleet.recordings())
    assert_exactly_once(runner.final_status, _grid(REALTIME), log, must_hold=log.acked())
    assert _same_maps(runner.final_status)


@pytest.mark.parametrize("secure", ["mtls", "password"])
def test_a_secured_fleet_in_namespaces_keeps_its_field_endpoints_and_delivers_once(
        tmp_path, secure):
    """``--secure`` under netns: the nodes listen as in the field, TLS on their backbone and
    access-point addresses only (no Unix socket past the ACL), the robots log in over their
    links, and the runner reaches the nodes through its relay router on the backbone."""
    scenario = GATE.model_copy(update={"mission": f"t-ns-{secure}", "steps": 60,
                                       "secure": secure, "link_range_m": 30.0})
    runner = MissionRunner(scenario, tmp_path / "m")
    s = runner.run()
    assert s["steps"] == scenario.steps and s["converged"], format_summary(s)
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert "relay" in s["exit_codes"]
    assert s["exchanges_ok"] >= 2 and s["errors"] == 0 and s["refusals"] == 0, format_summary(s)
    config = runner.fleet.root / "config"
    for n in scenario.node_ids:
        node = tomllib.loads((config / f"node-{n}.toml").read_text())
        assert node["listen"] and all(e.startswith("tls/198.1") for e in node["listen"]), node
        base = Path(node["zenoh_config"]).read_text()
        assert '"access_control"' in base and '"enabled": true' in base
    for r in scenario.robot_ids:
        robot = tomllib.loads((config / f"robot-{r}.toml").read_text())
        assert all(e.startswith("tls/198.19.") for e in robot["connect"]), robot
    log = RobotExchanges.read(runner.fleet.recordings())
    assert_exactly_once(runner.final_status, _grid(scenario), log, must_hold=log.acked())
    assert not netns.namespaces(runner.fleet.prefix)  # type: ignore[attr-defined]


MAVLINK = REALTIME.model_copy(update={"mission": "t-ns-mav", "robots": 2, "steps": 30,
                                      "vehicle": "mavlink", "targets": 3,
                                      "sensor_range_m": 60.0})
"""Each robot drives a MAVLink vehicle simulator in its own namespace (its loopback is the
vehicle's cable); the robot's link to a node is still the gate."""


def test_mavlink_vehicles_in_the_robots_namespaces_deliver_exactly_once(tmp_path):
    runner = MissionRunner(MAVLINK, tmp_path / "m")
    s = runner.run()
    assert set(s["exit_codes"]) == {"n01", "n02", "n03", "n04", "r01", "r02", "r01-vehicle",
                                    "r02-vehicle"}
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert s["steps"] >= MAVLINK.steps and s["converged"], format_summary(s)
    assert s["exchanges_ok"] >= 2 and s["errors"] == 0 and s["refusals"] == 0, format_summary(s)
    assert s["targets_found"], "the vehicles' payloads reported no target"
    log = RobotExchanges.read(runner.fleet.recordings())
    assert_exactly_once(runner.final_status, _grid(MAVLINK), log, must_hold=log.acked())
    fixes = [rec for path in runner.fleet.recordings()
             for _k, rec, _t in robot_records(path, {"fix"})]
    assert fixes and all(rec["source"] == "gps" for rec in fixes)  # over MAVLink, not sim


PART = Scenario(mission="t-ns-part", width_cells=16, height_cells=16, nodes=4, robots=2,
                steps=120, law="local", t_back=6.0, targets=0, record_decisions=False,
                exchange_timeout_s=1.0, network="netns")
CUT_AT, HEAL_AT = 25, 85
FLAP_S = 0.35


def test_backbone_partition_heals_to_identical_maps_while_an_access_point_flaps(tmp_path):
    """n03's backbone port goes down at CUT_AT and up at HEAL_AT; n01's access point goes
    down and up every FLAP_S through the whole mission, cutting exchanges mid-way."""
    stop = threading.Event()
    flaps = []

    def flap(fleet):
        up = True
        while not stop.wait(FLAP_S):
            up = not up
            fleet.driver.access_point("n01", up)
            flaps.append(up)
        fleet.driver.access_point("n01", True)

    def on_step(step, fleet):
        if step == 0:
            threading.Thread(target=flap, args=(fleet,), daemon=True).start()
        if step == CUT_AT:
            fleet.driver.backbone("n03", False)
        if step == HEAL_AT:
            fleet.driver.backbone("n03", True)
        if step == PART.steps:
            stop.set()

    runner = MissionRunner(PART, tmp_path / "m", on_step=on_step)
    try:
        s = runner.run()
    finally:
        stop.set()
    assert len(flaps) >= 10
    assert s["converged"] and _same_maps(runner.final_status), s["nodes"]
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    log = RobotExchanges.read(runner.fleet.recordings())
    assert_exactly_once(runner.final_status, _grid(PART), log, must_hold=log.acked())
    assert s["exchanges_ok"] > 0 and s["errors"] == 0, format_summary(s)


DEAD = Scenario(mission="t-ns-dead", width_cells=16, height_cells=16, nodes=4, robots=1,
                targets=0, record_decisions=False, network="netns", link_range_m=5.0)
DEAD_TIMEOUT_S = 10.0
IN_FLIGHT_S = 0.5
"""How long the query is left at the frozen node before its link goes down: it is sent
within milliseconds of the go line; whether it has reached the node or still sits in the
robot's socket when the link goes, it is a query into a dead link, and the test holds."""


def _lines(proc: subprocess.Popen) -> queue.Queue:
    out: queue.Queue = queue.Queue()

    def pump() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            out.put(line.strip())
        out.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return out


def _next(lines: queue.Queue, proc: subprocess.Popen, timeout_s: float = 60.0) -> str:
    line = lines.get(timeout=timeout_s)
    assert line is not None, f"the robot exited ({proc.wait()}) without a reply"
    return line


def _say(proc: subprocess.Popen) -> None:
    assert proc.stdin is not None
    proc.stdin.write("\n")
    proc.stdin.flush()


def test_a_link_down_mid_exchange_ends_it_at_the_lease_and_the_next_node_applies_it_once(
        tmp_path):
    """r01 (its Link and Agent in a process in its own namespace) passes the route check to
    n01; n01 freezes (SIGSTOP), the query goes out, r01's link to n01 goes down, n01 thaws
    (a query it received is answered into the dead link). The exchange must end well before
    its 10 s timeout: it ends at the 1 s lease (measured 1.0 s from the start of the
    exchange: nothing has come over the link since the freeze); then r01 gets a link to n02
    only, whose exchange acknowledges the delta; n01 and n02 converge, each delta applied once."""
    fleet = netns_fleet.NetnsFleet(DEAD, tmp_path / "m")
    robot: subprocess.Popen | None = None
    try:
        fleet.open()
        assert fleet.driver is not None
        for node_id in ("n01", "n02"):
            fleet.start_node(node_id)
        swarm = fleet.client()
        swarm.wait_alive("node", ["n01", "n02"], timeout_s=30, procs=fleet.procs)
        fleet.driver.frozen.add("r01")
        fleet.driver.set_links("r01", {"n01"})
        args = {"mission_file": str(fleet.mission_file), "state_dir": str(tmp_path / "r01"),
                "record": str(tmp_path / "r01.mcap"), "zenoh_config": str(fleet.zenoh_file),
                "connect": [f"tcp/{fleet.topo.access_point(n)}:{netns_fleet.ZENOH_PORT}"
                            for n in ("n01", "n02")],
                "nodes": ["n01", "n02"], "timeout_s": DEAD_TIMEOUT_S, "route_wait_s": 15.0}
        robot = subprocess.Popen(
            ["ip", "netns", "exec", fleet.topo.ns("r01"), sys.executable,
             str(Path(__file__).with_name("helpers_netns_robot.py")), json.dumps(args)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            cwd=Path(__file__).parents[1])
        lines = _lines(robot)
        assert _next(lines, robot) == "route"
        fleet.procs.freeze("n01")
        try:
            _say(robot)
            time.sleep(IN_FLIGHT_S)  # the query in flight (see IN_FLIGHT_S), not a readiness wait
            fleet.driver.set_links("r01", set())
        finally:
            fleet.procs.signal("n01", signal.SIGCONT)
        _, node_id, outcome, took_s = _next(lines, robot).split()
        assert (node_id, outcome) == ("n01", "timeout")
        assert float(took_s) < DEAD_TIMEOUT_S / 2, took_s

        fleet.driver.set_links("r01", {"n02"})
        _say(robot)
        assert _next(lines, robot).split()[:3] == ["outcome", "n02", "ok"]
        assert robot.wait(timeout=30) == 0
        deadline = time.monotonic() + 30
        while True:  # polling the nodes' replication until they agree
            final = {n: swarm.status(n, include_map=True) for n in ("n01", "n02")}
            if final["n01"].version == final["n02"].version or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        log = RobotExchanges.read([tmp_path / "r01.mcap"])
        assert [e.outcome for e in log.exchanges] == ["timeout", "ok"]
        dead, ok = (rec for _k, rec, _t in robot_records(tmp_path / "r01.mcap", {"exchange"}))
        assert (dead["ended"], ok["ended"]) == ("route_died", "acked")  # the record says why
        assert IN_FLIGHT_S <= dead["in_flight_s"] < DEAD_TIMEOUT_S / 2, dead
        assert applied(final["n02"]) == {("r01", 1)} == log.acked()
        assert_exactly_once(final, _grid(DEAD), log, must_hold=log.acked())
        assert final["n02"].map_total == 3.0  # every deposit once
    finally:
        if robot is not None and robot.poll() is None:
            robot.kill()
            robot.wait()
        fleet.close(grace_s=5.0)
    assert not netns.namespaces(fleet.prefix)


def test_a_killed_runner_leaves_no_namespace_and_no_process(tmp_path):
    runner = subprocess.Popen(
        [sys.executable, "-m", "sim.mission_cli", "--network", "netns", "--width-cells", "12",
         "--height-cells", "12", "--nodes", "1", "--robots", "2", "--targets", "0",
         "--steps", "100000", "--no-decisions", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    prefix = f"{netns.PREFIX}{runner.pid}-"
    try:
        wait_running(runner)
        assert len(netns.namespaces(prefix)) == 4  # backbone, n01, r01, r02
        runner.kill()
        runner.wait()
        assert wait_none_under(tmp_path, timeout_s=30) == []
        deadline = time.monotonic() + 30
        while netns.namespaces(prefix) and time.monotonic() < deadline:
            time.sleep(0.2)  # polling for the reaper to finish
        assert netns.namespaces(prefix) == []
        links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
        assert prefix not in links
    finally:
        runner.kill()
        runner.wait()
        netns.remove(prefix, grace_s=1.0)
        for pid in processes_under(tmp_path):
            subprocess.run(["kill", "-9", str(pid)])


def test_a_later_start_sweeps_the_namespaces_of_dead_runners():
    dead = next(pid for pid in range(4_000_000, 4_100_000) if not Path(f"/proc/{pid}").exists())
    name = f"{netns.PREFIX}{dead}-0-bb"
    subprocess.run(["ip", "netns", "add", name], check=True)
    try:
        assert f"{netns.PREFIX}{dead}-" in netns.sweep_stale()
        assert name not in netns.namespaces()
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)


def test_paper_scale_topology_names_and_addresses():
    topo = netns_topology.Topology("pheronet-1-0-", tuple(f"n{k:02d}" for k in range(1, 17)),
                                   tuple(f"r{k:02d}" for k in range(1, 51)))
    lines = topo.setup()
    veths = [x for x in lines[None] if " type veth " in x]
    assert len(veths) == 16 + 50 * 16
    assert topo.robot_address("r50", "n16") == "198.19.16.60"
    assert topo.backbone_address("n16") == "198.18.0.16"
    assert max(len(n) for n in (topo.port("n16"), topo.robot_port("r50"))) <= 15
    assert netns_topology.in_range(0.0, 29.0, {"a": (0.0, 0.0), "b": (0.0, 60.0)}, 30.0) == {"a"}
