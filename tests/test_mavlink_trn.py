"""TRN position source: estimates on Zenoh, with their age and accuracy, through the adapter."""

from __future__ import annotations

import json
import logging
import math
import time

import pytest
import zenoh
from helpers_mavlink import (
    FAST_SIM,
    ORIGIN,
    adapter_config,
    adapters,
    run_agent,
    vehicles,
    wait_until,
)
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.base import AdapterError, Waypoint
from adapters.mavlink import MavlinkAdapter
from adapters.mavlink_nav import ExternalNav, gps_week_time
from adapters.trn import TrnEstimate, TrnSource
from protocol.config import load_mission
from protocol.geo import LocalFrame
from protocol.keys import robot_trn
from robot_agent.config import AgentConfig
from runtime.settings import zenoh_config
from sim.mission_procs import free_port
from sim.mission_scenario import Scenario

__all__ = ["adapters", "vehicles"]  # fixtures


@pytest.fixture
def session():
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([]))
    with zenoh.open(conf) as s:
        yield s


def publish(session, key: str, **fields) -> None:
    session.put(key, json.dumps(fields), congestion_control=zenoh.CongestionControl.BLOCK)


def test_trn_fix_carries_its_age_and_accuracy(session, caplog):
    key = robot_trn("lake", "usv1")
    assert key == "pheronet/lake/robot/usv1/trn"
    source = TrnSource(session, key)
    try:
        assert source.latest() is None
        publish(session, key, x_m=12.5, y_m=-40.0, depth_m=8.0, accuracy_m=3.0,
                time_unix_s=time.time() - 2.0)
        fix = wait_until(source.latest, 2.0, "the TRN fix")
        assert (fix.x_m, fix.y_m, fix.depth_m, fix.accuracy_m, fix.source) == \
            (12.5, -40.0, 8.0, 3.0, "trn")
        assert time.monotonic() - fix.time_s == pytest.approx(2.0, abs=0.2)
        publish(session, key, x_m=0.0, y_m=0.0, accuracy_m=1.0, time_unix_s=time.time() - 10)
        publish(session, key, x_m=1.0, y_m=2.0, accuracy_m=-1.0, time_unix_s=time.time())
        session.put(key, b"not json")
        wait_until(lambda: "ignoring TRN estimate #1" in caplog.text, 2.0, "a rejection log")
        assert "accuracy_m: Input should be greater than 0" in caplog.text
        assert source.latest().x_m == 12.5  # an older estimate does not replace a newer one
    finally:
        source.close()
        source.close()


def test_adapter_positions_from_trn(session, vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle = vehicles()
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", position_source="trn",
                                      max_fix_age_s=1.0), robot_id="usv1", zenoh_session=session)
    adapter.start()
    assert adapter.position() is None  # no estimate yet: the GPS is not used
    key = robot_trn("lake", "usv1")
    publish(session, key, x_m=5.0, y_m=6.0, accuracy_m=4.0, time_unix_s=time.time())
    fix = wait_until(adapter.position, 2.0, "a TRN fix through the adapter")
    assert (fix.source, fix.x_m, fix.y_m) == ("trn", 5.0, 6.0)
    assert "position from trn" in caplog.text
    wait_until(lambda: adapter.position() and "trn fix is" in caplog.text, 3.0,
               "the stale-fix warning once estimates stop")
    assert "no deposits or exchanges until a fresh one" in caplog.text


def test_a_sped_up_vehicles_trn_fix_ages_in_its_seconds(session, vehicles, adapters, caplog):
    """At vehicle_speedup 20 an estimate one wall second old is 20 of the vehicle's seconds
    old, as a GPS fix's age is counted: stale against max_fix_age_s 5."""
    caplog.set_level(logging.INFO)
    vehicle = vehicles()
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", position_source="trn",
                                      max_fix_age_s=5.0, vehicle_speedup=20.0),
                       robot_id="usv1", zenoh_session=session)
    adapter.start()
    publish(session, robot_trn("lake", "usv1"), x_m=5.0, y_m=6.0, accuracy_m=4.0,
            time_unix_s=time.time() - 1.0)
    fix = wait_until(adapter.position, 2.0, "a TRN fix through the adapter")
    assert adapter.now_s() - fix.time_s == pytest.approx(20.0, abs=4.0)
    assert "trn fix is" in caplog.text  # stale at once
    assert adapter._fixes.stale_trn().startswith("newest ")


def test_an_estimate_old_in_the_vehicles_seconds_is_not_forwarded():
    class Session:
        mav = mavlink.MAVLink(None)
        target = (1, 1)
        sent: list = []

        def send(self, msg) -> None:
            self.sent.append(msg)

    nav = ExternalNav(Session(), LocalFrame(ORIGIN["lat_deg"], ORIGIN["lon_deg"]), max_age_s=5.0,
                      speedup=20.0)
    nav.forward(TrnEstimate(x_m=1.0, y_m=2.0, accuracy_m=3.0, time_unix_s=time.time() - 1.0))
    assert (nav.forwarded, nav.skipped_stale) == (0, 1)  # 20 of the vehicle's seconds old
    nav.forward(TrnEstimate(x_m=1.0, y_m=2.0, accuracy_m=3.0, time_unix_s=time.time()))
    assert (nav.forwarded, nav.skipped_stale) == (1, 1)


def test_trn_needs_the_agents_zenoh_session(adapters):
    with pytest.raises(AdapterError, match="position_source 'trn' needs the agent's Zenoh session and"):
        adapters(adapter_config("udpout:127.0.0.1:9", position_source="trn"))


AUV_ON_TRN = ("--profile", "auv", "--param", "GPS1_TYPE=14", "--param", "EK3_SRC1_VELXY=0",
              "--param", "EK3_SRC1_VELZ=0")
"""ArduSub whose only GPS is GPS_INPUT (MAVLink), as the adapter's TRN forwarding needs."""


@pytest.fixture
def router():
    """A Zenoh router on 127.0.0.1 for the vehicle's TRN estimator and the adapter."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("router", [endpoint], [])) as s:
        yield endpoint, s


def test_gps_week_time():
    assert gps_week_time(315964800 - 18) == (0, 0)
    assert gps_week_time(1718000000.2) == (2318, 108818200)  # 2024-06-10 06:13:20.2 UTC


def test_an_auv_without_gps_takes_guided_targets_only_on_forwarded_trn(
        router, vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    endpoint, session = router
    vehicle = vehicles(*AUV_ON_TRN, "--zenoh-connect", endpoint, "--mission", "lake",
                       "--robot-id", "auv1", "--trn-hz", "10", "--trn-accuracy-m", "3")
    # the vehicle's 5 s are a quarter of a wall second at FAST_SIM's speed-up: the 10 Hz
    # estimates (2 of its seconds apart) stay fresh
    config = adapter_config(f"udpout:127.0.0.1:{vehicle.port}", profile="auv", depth_m=3.0,
                            position_source="trn", max_fix_age_s=5.0)
    without = adapters(config.model_copy(update={"ekf_timeout_s": 2.0}), robot_id="auv1",
                       zenoh_session=session)  # estimates on Zenoh, none to the autopilot
    with pytest.raises(AdapterError, match="EKF has no absolute horizontal position after 2 s"):
        without.start()
    adapter = adapters(config.model_copy(update={"trn_to_autopilot": True}), robot_id="auv1",
                       zenoh_session=session)
    adapter.start()
    assert adapter.take_control().commandable
    assert ("vehicle 1 takes the TRN estimates as GPS_INPUT: it has GPS1_TYPE = 14, "
            "EK3_SRC1_POSXY = 3, EK3_SRC1_VELXY = 0, EK3_SRC1_VELZ = 0") in caplog.text
    adapter.goto(Waypoint(x_m=20.0, y_m=-10.0, depth_m=0.0, accept_radius_m=3.0))
    fix = wait_until(lambda: (f := adapter.position()) and math.hypot(f.x_m - 20, f.y_m + 10)
                     <= 3.0 and f.depth_m > 2.5 and f, 20.0, "arrival at depth on TRN")
    assert (fix.source, fix.accuracy_m) == ("trn", 3.0)
    gps = adapter._vehicle.require_session().latest("GPS_RAW_INT")[1]
    assert (gps.fix_type, gps.h_acc) == (3, 3000)  # the autopilot's GPS is the forwarded TRN
    vehicle.control("trn off")
    wait_until(lambda: not adapter._vehicle.ekf_ok(), 5.0, "the autopilot's EKF losing its position")
    status = wait_until(lambda: (s := adapter.status()).reason.startswith("TRN") and s, 5.0,
                        "not commandable once the estimates stop")
    assert status.reason.startswith("TRN estimates stopped: newest") and not status.commandable


def test_missing_ekf_source_parameters_are_named_at_start(router, vehicles, adapters, caplog):
    endpoint, session = router
    vehicle = vehicles("--profile", "auv")  # at the surface: its own GPS still has a fix
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", profile="auv",
                                      position_source="trn", trn_to_autopilot=True),
                       robot_id="auv1", zenoh_session=session)
    adapter.start()
    assert ("vehicle 1 needs GPS1_TYPE = 14, EK3_SRC1_POSXY = 3, EK3_SRC1_VELXY = 0, "
            "EK3_SRC1_VELZ = 0 to navigate on the TRN estimates forwarded as GPS_INPUT, but has "
            "GPS1_TYPE = 1, EK3_SRC1_POSXY = 3, EK3_SRC1_VELXY = 3, EK3_SRC1_VELZ = 3: set "
            "GPS1_TYPE = 14 (MAVLink: GPS_INPUT is the vehicle's GPS), EK3_SRC1_VELXY = 0")\
        in caplog.text


def test_trn_to_autopilot_needs_the_trn_position_source():
    with pytest.raises(ValueError, match="trn_to_autopilot needs position_source = 'trn'"):
        adapter_config("udpout:127.0.0.1:9", trn_to_autopilot=True)


def test_an_auv_on_trn_alone_completes_a_mission(make_fleet, vehicles, tmp_path):
    """A real node server, the agent's FSM, an ArduSub-like vehicle without GPS whose TRN
    estimator publishes on Zenoh: the adapter forwards every estimate to it as GPS_INPUT, the
    only position it has, and the agent steps, deposits and exchanges on those estimates."""
    scenario = Scenario(mission="t-mavlink-trn", width_cells=5, height_cells=5, cell_m=30.0,
                        nodes=1, robots=1, t_back=3.0, targets=0)
    steps = 6
    fleet = make_fleet(scenario)
    fleet.start_node("n01")
    swarm = fleet.client()
    swarm.wait_alive("node", ["n01"], timeout_s=30, procs=fleet.procs)
    mission = load_mission(scenario.mission_document() | {"origin": ORIGIN})
    start = scenario.start_xy_m()
    lon, lat = mission.frame.to_wgs84(*start)
    vehicle = vehicles(*AUV_ON_TRN, "--lat", str(lat), "--lon", str(lon), *FAST_SIM,
                       "--speedup", "40", "--zenoh-connect", fleet.endpoints[0], "--mission",
                       mission.mission, "--robot-id", "r01", "--mission-origin",
                       f"{start[0]},{start[1]}", "--trn-hz", "10", "--trn-accuracy-m", "2.5")
    config = AgentConfig(robot_id="r01", mission_file=fleet.mission_file, connect=fleet.endpoints,
                         state_dir=tmp_path / "r01", record=tmp_path / "r01.mcap",
                         max_steps=steps, exchange_timeout_s=2.0)
    agent = run_agent(config, mission, lambda session: MavlinkAdapter(adapter_config(
        f"udpout:127.0.0.1:{vehicle.port}", profile="auv", depth_m=3.0, position_source="trn",
        trn_to_autopilot=True), mission, robot_id="r01", zenoh_session=session), 90.0)
    assert agent.step == steps
    assert "r01" in swarm.status("n01").version  # the node applied the robot's deltas
    with open(config.record, "rb") as f:
        records = [(c.topic, json.loads(m.data)) for _s, c, m in make_reader(f).iter_messages()]
    assert [r["outcome"] for t, r in records if t.endswith("/exchange")][:1] == ["ok"]
    fixes = [r for t, r in records if t.endswith("/fix")]
    assert fixes and all(r["source"] == "trn" for r in fixes)
    assert sum(r["trusted"] for r in fixes) >= steps
