"""Faults on the MAVLink link: each gets a clear log line or error, and no crash."""

from __future__ import annotations

import logging
import math

import pytest
from helpers_mavlink import adapter_config, adapters, vehicles, wait_until

from adapters.base import AdapterError, Waypoint
from adapters.mavlink_fence import FenceError
from adapters.mavlink_session import CommandRefused

__all__ = ["adapters", "vehicles"]  # fixtures

WAYPOINT = Waypoint(x_m=30.0, y_m=30.0, depth_m=0.0, accept_radius_m=3.0)


def distance(fix, x_m: float, y_m: float) -> float:
    return math.hypot(fix.x_m - x_m, fix.y_m - y_m)


def blocked(adapter):
    """The status while the vehicle is not commandable, else None."""
    status = adapter.status()
    return None if status.commandable else status


def started(vehicles, adapters, *sim_args: str, **config):
    vehicle = vehicles(*sim_args)
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", **config))
    adapter.start()
    adapter.take_control()
    return vehicle, adapter


@pytest.mark.parametrize(("sim_args", "logged"), [
    (("--drop-in", "MISSION_COUNT", "--drop-out", "MISSION_REQUEST", "--drop-in",
      "MISSION_ITEM_INT:2"),
     ["no request within 0.5 s of MISSION_COUNT; resending it",
      "waiting for the vehicle to ask again", "vehicle asked again for item 0 (MISSION_REQUEST)"]),
    (("--mission-request", "request_int", "--drop-out", "MISSION_COUNT", "--drop-out",
      "MISSION_ITEM_INT"),
     ["fence read-back: no reply for the fence item count within 0.5 s",
      "fence read-back: no reply for fence item 0 of 4 within 0.5 s"]),
], ids=["lost upload messages", "lost read-back messages"])
def test_fence_upload_survives_lost_messages(vehicles, adapters, caplog, sim_args, logged):
    caplog.set_level(logging.INFO)
    started(vehicles, adapters, *sim_args)
    for line in logged:
        assert line in caplog.text
    assert "verified by read-back, enabled" in caplog.text


def test_fence_nack_is_reported_with_its_error(vehicles, adapters):
    with pytest.raises(FenceError, match="vehicle rejected the fence upload: MAV_MISSION_NO_SPACE "
                                         "after 0 of 4 items"):
        started(vehicles, adapters, "--fence-nack", "MAV_MISSION_NO_SPACE")


def test_heartbeat_loss_then_return(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle, adapter = started(vehicles, adapters)
    vehicle.control("heartbeat off")
    status = wait_until(lambda: blocked(adapter), 3.0, "heartbeat loss")
    assert status.reason.startswith("heartbeat lost: none for")
    assert "vehicle 1 not commandable: heartbeat lost" in caplog.text
    vehicle.control("heartbeat on")
    wait_until(lambda: adapter.status().commandable, 3.0, "heartbeat back")
    assert "vehicle 1 commandable again (was heartbeat lost)" in caplog.text
    adapter.goto(WAYPOINT)


def test_link_outage_stales_the_fix(vehicles, adapters, caplog):
    vehicle, adapter = started(vehicles, adapters, max_fix_age_s=10.0)  # 0.5 s at FAST_SIM
    vehicle.control("link off")
    wait_until(lambda: not adapter.status().commandable, 3.0, "link loss")
    fix = wait_until(lambda: (f := adapter.position()) and adapter.now_s() - f.time_s > 10.0 and f,
                     3.0, "a stale fix")
    assert fix is not None
    assert "gps fix is" in caplog.text
    assert "no deposits or exchanges until a fresh one" in caplog.text
    vehicle.control("link on")
    wait_until(lambda: adapter.status().commandable, 3.0, "link back")
    wait_until(lambda: adapter.now_s() - adapter.position().time_s < 10.0, 3.0, "a fresh fix")


def test_operator_mode_override_and_return(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle, adapter = started(vehicles, adapters)
    adapter.goto(WAYPOINT)
    vehicle.control("mode HOLD")
    status = wait_until(lambda: blocked(adapter), 3.0, "the override")
    assert status.reason.startswith("not in GUIDED: HOLD")
    # named an operator's once a FENCE_STATUS after the change shows no breach
    wait_until(lambda: not adapter.status().commandable and "vehicle 1 left GUIDED for HOLD "
               "(an operator): not commanding it" in caplog.text, 3.0, "the journal line")
    far = Waypoint(x_m=-60.0, y_m=60.0, depth_m=0.0, accept_radius_m=3.0)
    adapter.goto(far)  # held, not sent, while the operator has the vehicle
    assert "holding the waypoint (-60.0, 60.0) until the vehicle is commandable" in caplog.text
    vehicle.control("mode GUIDED")
    wait_until(lambda: adapter.status().commandable, 3.0, "GUIDED back")
    assert "resending the waypoint (-60.0, 60.0)" in caplog.text
    wait_until(lambda: distance(adapter.position(), -60.0, 60.0) <= 3.0, 10.0, "arrival")


def test_vehicle_leaving_guided_by_itself_is_noticed(vehicles, adapters, caplog):
    _, adapter = started(vehicles, adapters, "--at", "2.5:mode RTL")
    status = wait_until(lambda: blocked(adapter), 5.0, "the mode change")
    assert status.reason.startswith("not in GUIDED: RTL")
    wait_until(lambda: not adapter.status().commandable
               and "vehicle 1 left GUIDED for RTL (an operator)" in caplog.text, 3.0,
               "the journal line")


def test_refused_guided_is_an_error_and_leaves_the_vehicle_as_found(vehicles, adapters):
    vehicle = vehicles("--deny", "MAV_CMD_DO_SET_MODE")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    adapter.start()
    with pytest.raises(CommandRefused, match="vehicle refused MAV_CMD_DO_SET_MODE GUIDED: "
                                             "MAV_RESULT_DENIED"):
        adapter.take_control()
    hb = adapter._vehicle.heartbeat()[1]  # armed for GUIDED, disarmed again when GUIDED was refused
    assert adapter.profile.mode_name(hb.custom_mode) == "MANUAL" and not adapter._vehicle.armed()


def test_refused_arming_carries_the_vehicle_reason(vehicles, adapters):
    with pytest.raises(CommandRefused, match=r"refused arming: MAV_RESULT_FAILED \(vehicle says: "
                                             r"PreArm: Battery below minimum\)"):
        started(vehicles, adapters, "--prearm-failure", "Battery below minimum")


def test_refused_rate_request_is_logged_not_ignored(vehicles, adapters, caplog):
    _, adapter = started(vehicles, adapters, "--deny", "MAV_CMD_SET_MESSAGE_INTERVAL")
    assert ("vehicle refused MAV_CMD_SET_MESSAGE_INTERVAL GLOBAL_POSITION_INT 10 Hz: "
            "MAV_RESULT_DENIED; relying on the vehicle's stream rate parameters (MAVn_*)") in caplog.text
    assert adapter.status().commandable


def test_target_the_vehicle_never_shows_is_an_error(vehicles, adapters, caplog):
    vehicle, adapter = started(vehicles, adapters, retries=1)
    vehicle.control("drop-in SET_POSITION_TARGET_GLOBAL_INT 5")
    with pytest.raises(AdapterError, match=r"did not take the waypoint \(30.0, 30.0\): its "
                                           r"POSITION_TARGET_GLOBAL_INT never showed it after 2"):
        adapter.goto(WAYPOINT)
    assert "has not taken the waypoint (30.0, 30.0) within 0.5 s (try 1 of 2)" in caplog.text
    status = adapter.status()
    assert not status.commandable and "did not take the waypoint" in status.reason


def test_wrong_system_id_names_what_was_heard(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle = vehicles("--system-id", "7")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", connect_timeout_s=1.0))
    with pytest.raises(AdapterError, match=r"no HEARTBEAT from system 1 component 1 on "
                                           r"udpout:127.0.0.1:\d+ within 1.0 s; heard only from "
                                           r"system 7 component 1 \(MAV_TYPE_SURFACE_BOAT\)"):
        adapter.start()
    ignored = [r for r in caplog.records if "ignoring MAVLink from system 7" in r.getMessage()]
    assert len(ignored) == 1  # logged once, not per message


def test_silent_link_says_it_heard_nothing(adapters):
    adapter = adapters(adapter_config("udpout:127.0.0.1:9", connect_timeout_s=0.5))
    with pytest.raises(AdapterError, match="heard nothing: check the connection string"):
        adapter.start()


def test_wrong_profile_is_caught_before_any_command(vehicles, adapters):
    vehicle = vehicles("--profile", "auv")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", profile="usv"))
    with pytest.raises(AdapterError, match="profile 'usv' expects MAV_TYPE_SURFACE_BOAT or "
                                           "MAV_TYPE_GROUND_ROVER, but vehicle 1 is "
                                           "MAV_TYPE_SUBMARINE"):
        adapter.start()


def test_garbage_on_the_link_is_logged_and_survived(vehicles, adapters, caplog):
    vehicle, adapter = started(vehicles, adapters)
    before = adapter.position()
    vehicle.control("garbage 300")
    wait_until(lambda: "bytes that are not valid MAVLink" in caplog.text, 3.0, "the garbage log")
    wait_until(lambda: adapter.position().time_s > before.time_s, 2.0, "positions after garbage")
    assert adapter.status().commandable
    adapter.goto(WAYPOINT)
