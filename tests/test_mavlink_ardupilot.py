"""Each way ArduPilot really behaves (docs/MAVLINK.md, "ArduPilot as measured") against the
MAVLink vehicle simulator as a process over UDP, and what the adapter does about it."""

from __future__ import annotations

import logging
import socket
import time

import pytest
from helpers_mavlink import adapter_config, adapters, vehicles, wait_until
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.base import AdapterError, Waypoint
from adapters.mavlink_session import CommandRefused

__all__ = ["adapters", "vehicles"]  # fixtures


def started(vehicles, adapters, *sim_args: str, **config):
    vehicle = vehicles(*sim_args)
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", **config))
    adapter.start()
    adapter.take_control()
    return vehicle, adapter


def blocked(adapter):
    status = adapter.status()
    return None if status.commandable else status


def test_boot_through_initialising_then_control(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    # 60 simulated seconds of boot at FAST_SIM's speed-up: 3 s of INITIALISING
    _, adapter = started(vehicles, adapters, "--boot-s", "60", "--ekf-delay-s", "70")
    assert "waiting for vehicle 1 to finish booting (INITIALISING)" in caplog.text
    assert "took control from MANUAL (a handover mode)" in caplog.text
    assert adapter.status().commandable


def test_boot_texts_are_demoted_and_warnings_not_repeated(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle, adapter = started(vehicles, adapters, "--prearm-failure", "Battery below minimum",
                               allow_arming=False)
    session = adapter._vehicle.require_session()
    shown = [r for r in caplog.records if "says:" in r.getMessage()]
    assert not any("ArduPilot Ready" in r.getMessage() for r in shown)  # INFO: debug log only
    for n in range(1, 4):
        vehicle.control("reboot")  # each reboot sends the boot burst again
        wait_until(lambda n=n: caplog.text.count("rebooted (") >= n, 10.0, f"reboot {n} noticed")
        wait_until(lambda: (st := session.latest("SYSTEM_TIME")) and st[0] > session.reboots[-1][0]
                   and st[1].time_boot_ms > 5000, 10.0, "5 s after the reboot")
    for _ in range(3):  # refused each time, with the same PreArm warning
        with pytest.raises(CommandRefused, match="PreArm: Battery below minimum"):
            session.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming",
                            timeout_s=0.5, retries=1)
    assert not any("ArduPilot Ready" in r.getMessage() for r in caplog.records
                   if r.levelno >= logging.INFO)
    said = [r for r in caplog.records if "says: PreArm" in r.getMessage()]
    assert len(said) == 1, [r.getMessage() for r in said]  # the same warning once, not thrice


def test_parameters_read_and_set_as_ardupilot_answers(vehicles, adapters):
    _, adapter = started(vehicles, adapters, "--param", "WP_RADIUS=1.5")
    session = adapter._vehicle.require_session()
    assert session.get_param("WP_RADIUS", timeout_s=0.5, retries=1) == 1.5
    assert session.get_param("FS_GCS_TIMEOUT", timeout_s=0.5, retries=1) == 20.0  # FAST_SIM
    assert session.get_param("MAV_GCS_SYSID", timeout_s=0.5, retries=1) == 255.0
    assert session.get_param("SYSID_MYGCS", timeout_s=0.3, retries=0) is None  # the old name
    assert session.get_param("FENCE_ENABLE", timeout_s=0.5, retries=1) == 1.0  # set at start
    session.set_param("FENCE_ACTION", 2, timeout_s=0.5, retries=1)
    assert session.get_param("FENCE_ACTION", timeout_s=0.5, retries=1) == 2.0


def test_wp_radius_larger_than_the_accept_radius_is_a_start_error(vehicles, adapters):
    from adapters.base import Startup

    vehicle = vehicles("--param", "WP_RADIUS=3")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    with pytest.raises(AdapterError, match=r"has WP_RADIUS = 3 m, more than the agent's accept "
                                           r"radius 2.5 m: .*set_wp_radius = true"):
        adapter.start(Startup(accept_radius_m=2.5))


def test_wp_radius_set_when_allowed(vehicles, adapters, caplog):
    from adapters.base import Startup

    vehicle = vehicles("--param", "WPNAV_RADIUS=300", "--profile", "auv")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", profile="auv",
                                      set_wp_radius=True))
    adapter.start(Startup(accept_radius_m=2.0))
    assert "set WPNAV_RADIUS from 3 m to 1 m" in caplog.text
    session = adapter._vehicle.require_session()
    assert session.get_param("WPNAV_RADIUS", timeout_s=0.5, retries=1) == 100.0  # centimetres


def test_loiter_point_echo_inside_wp_radius_counts_as_taken(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    _, adapter = started(vehicles, adapters)
    # 1.2 m away, inside WP_RADIUS (2 m): Rover counts it reached at once, stops and echoes its
    # loiter point, not the target
    adapter.goto(Waypoint(x_m=1.2, y_m=0.0, depth_m=0.0, accept_radius_m=2.5))
    assert "has not taken the waypoint" not in caplog.text
    assert adapter.status().commandable


def test_undriven_boat_drifts_and_breach_triggers_fence_action(vehicles, adapters, caplog):
    """Rover's breach: FENCE_ACTION's mode, no CRITICAL status, no breach text; FENCE_STATUS
    is what shows it, and the adapter names it a failsafe."""
    vehicle, adapter = started(vehicles, adapters)
    vehicle.control("drift 1.4 0")  # 28 m/s at FAST_SIM
    adapter.goto(Waypoint(x_m=5.0, y_m=0.0, depth_m=0.0, accept_radius_m=2.5))
    wait_until(lambda: (f := adapter.position()) and abs(f.x_m - 5.0) <= 2.5, 10.0, "arrival")
    # reached inside WP_RADIUS, undriven: it drifts east out of the AOI (75 m), then RTL
    status = wait_until(lambda: (s := blocked(adapter)) and s.hold == "failsafe" and s, 10.0,
                        "the fence action")  # FENCE_STATUS may come after the mode change
    assert status.reason.startswith("not in GUIDED: RTL (a failsafe: fence breach (FENCE_STATUS "
                                    "breach_status ")  # 0 again once RTL is back inside
    assert "breach_count 1, FENCE_BREACH_BOUNDARY)" in status.reason
    wait_until(lambda: not adapter.status().commandable
               and "left GUIDED for RTL (a failsafe: fence breach" in caplog.text, 3.0,
               "the journal line")
    assert "an operator" not in caplog.text and "says: Fence Breach" not in caplog.text
    assert adapter._vehicle.heartbeat()[1].system_status == mavlink.MAV_STATE_ACTIVE
    fix = adapter.position()
    assert fix is not None and fix.x_m > 70.0


def test_fence_action_hold(vehicles, adapters):
    vehicle, adapter = started(vehicles, adapters, "--param", "FENCE_ACTION=2")
    vehicle.control("drift 3 0")
    status = wait_until(lambda: (s := blocked(adapter)) and s.hold == "failsafe" and s, 10.0,
                        "the fence action")
    assert status.reason.startswith("not in GUIDED: HOLD (a failsafe: fence breach")
    assert adapter._vehicle.heartbeat()[1].system_status == mavlink.MAV_STATE_STANDBY  # as Rover's


def test_a_restarted_agent_never_takes_over_a_hold_a_fence_breach_chose(vehicles, adapters,
                                                                        caplog):
    """No CRITICAL status, no text: FENCE_STATUS (breach_count since boot) shows the breach."""
    vehicle, first = started(vehicles, adapters, "--param", "FENCE_ACTION=2")
    vehicle.control("drift 3 0")
    wait_until(lambda: blocked(first), 10.0, "the fence action")
    vehicle.control("drift 0 0")
    first.close()  # the agent restarts
    second = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    second.start()
    status = second.take_control()
    assert not status.commandable and status.hold == "failsafe"
    assert status.reason.startswith("not in GUIDED: HOLD (a failsafe: fence breach")
    assert "vehicle 1 is in HOLD: not taking control (a failsafe: fence breach" in caplog.text
    time.sleep(0.5)
    assert second.profile.mode_name(second._vehicle.mode()) == "HOLD"  # left as it was


def test_fence_status_is_sent_while_the_fence_is_enabled(vehicles, adapters):
    vehicle = vehicles()
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", upload_fence=False))
    adapter.start()
    session = adapter._vehicle.require_session()
    time.sleep(0.5)
    assert session.latest("FENCE_STATUS") is None  # FENCE_ENABLE 0
    vehicle.control("param FENCE_ENABLE 1")
    fence = wait_until(lambda: session.latest("FENCE_STATUS"), 3.0, "FENCE_STATUS")[1]
    assert (fence.breach_status, fence.breach_count) == (0, 0)


def test_target_outside_the_fence_stops_short_of_it(vehicles, adapters):
    """Rover takes targets outside the fence, and its avoidance (AVOID_ENABLE 3) stops the boat
    about FENCE_MARGIN (2 m) inside: no breach. The adapter keeps such targets from it."""
    vehicle, adapter = started(vehicles, adapters)
    session = adapter._vehicle.require_session()
    lon, lat = adapter.frame.to_wgs84(300.0, 0.0)
    session.send(session.mav.set_position_target_global_int_encode(
        0, *session.target, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0xDF8,
        round(lat * 1e7), round(lon * 1e7), 0, 0, 0, 0, 0, 0, 0, 0, 0))
    wait_until(lambda: adapter.position().x_m > 70.0, 10.0, "the boat near the fence")
    time.sleep(1.0)  # 20 s of the vehicle's time at the fence
    assert 71.0 < adapter.position().x_m < 74.0
    assert adapter.status().commandable  # still GUIDED: no breach
    assert session.latest("FENCE_STATUS")[1].breach_count == 0


def test_arming_outside_the_fence_is_refused(vehicles, adapters):
    from helpers_mavlink import mission

    far = mission().frame.to_wgs84(200.0, 0.0)  # the vehicle sits 200 m east of the AOI
    vehicle = vehicles("--lon", str(far[0]), "--lat", str(far[1]))
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    adapter.start()
    with pytest.raises(CommandRefused, match=r"refused arming: MAV_RESULT_FAILED \(vehicle says: "
                                             r"PreArm: vehicle outside fence\)"):
        adapter.take_control()
    assert adapter.profile.mode_name(adapter._vehicle.mode()) == "MANUAL"  # as it was found


def test_no_takeover_from_a_mode_that_is_not_a_handover_mode(vehicles, adapters, caplog):
    _, adapter = started(vehicles, adapters, "--mode", "RTL")
    assert ("vehicle 1 is in RTL: not taking control (not a handover mode: MANUAL, HOLD); "
            "waiting for an operator to select GUIDED") in caplog.text
    assert blocked(adapter).reason == "not in GUIDED: RTL (not a handover mode: MANUAL, HOLD)"
    assert "left GUIDED" not in caplog.text  # it never was


def test_no_takeover_after_a_gcs_failsafe(vehicles, adapters, caplog):
    vehicle = vehicles("--param", "FS_GCS_ENABLE=1", "--param", "FS_GCS_TIMEOUT=5")
    first = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    first.start()
    first.take_control()
    assert first.status().commandable
    first._vehicle.require_session().heartbeat_period_s = 1e6  # its heartbeats stop
    status = wait_until(lambda: blocked(first), 10.0, "the GCS failsafe")  # 5 simulated s
    assert status.reason.startswith("not in GUIDED: HOLD")
    first.close()
    second = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    second.start()
    second.take_control()
    assert "vehicle 1 is in HOLD: not taking control (a failsafe: it said: GCS Failsafe" \
        in caplog.text
    assert blocked(second).reason.startswith("not in GUIDED: HOLD")


def test_gcs_failsafe_runs_on_the_vehicle_clock(vehicles, adapters, caplog):
    """ArduSub disarms on GCS failsafe: a 1 Hz wall-clock heartbeat is every 20 s of a vehicle
    sped up 20 times; the adapter warns at connect, and then the sub disarms."""
    vehicle, adapter = started(vehicles, adapters, "--profile", "auv", "--param",
                               "FS_GCS_TIMEOUT=5", profile="auv", gcs_heartbeat_hz=1.0,
                               allow_arming=False)
    assert ("FS_GCS_TIMEOUT = 5 s but our heartbeat comes every 20 s of the vehicle's time "
            "(gcs_heartbeat_hz 1, vehicle_speedup 20)") in caplog.text
    vehicle.control("arm")
    wait_until(lambda: "vehicle 1 says: GCS Failsafe" in caplog.text, 10.0, "the failsafe")
    assert adapter.status().reason == "disarmed"


def test_failsafe_quiet_at_a_rate_for_the_speedup(vehicles, adapters, caplog):
    vehicle, adapter = started(vehicles, adapters, "--profile", "auv", profile="auv")
    assert "FS_GCS_TIMEOUT" not in caplog.text
    wait_until(lambda: adapter._vehicle.require_session().latest("SYSTEM_TIME")[1].time_boot_ms > 30_000,
               5.0, "30 simulated seconds")
    assert adapter.status().commandable


def test_reboot_disables_the_fence_until_it_is_verified_again(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle, adapter = started(vehicles, adapters)
    vehicle.control("fence-nack MAV_MISSION_DENIED")  # the re-upload will fail at first
    vehicle.control("reboot")
    status = wait_until(lambda: blocked(adapter), 10.0, "the reboot noticed")
    assert "vehicle 1 rebooted" in caplog.text
    wait_until(lambda: adapter.status() and "after a reboot: vehicle rejected the fence upload"
               in caplog.text, 10.0, "a failed re-upload")
    vehicle.control("mode GUIDED")  # the operator hands it back before the fence is verified
    vehicle.control("arm")
    status = blocked(adapter)
    assert status is not None and status.reason.startswith("fence not verified")
    vehicle.control("fence-nack off")
    wait_until(lambda: adapter.status() and "fence verified again after the reboot"
               in caplog.text, 8.0, "the fence verified again")
    wait_until(lambda: adapter.status().commandable, 10.0, "commandable again")
    session = adapter._vehicle.require_session()
    assert session.get_param("FENCE_ENABLE", timeout_s=0.5, retries=1) == 1.0  # persistent
    # the rates were requested again: GLOBAL_POSITION_INT at 10 Hz, not the 1 Hz default
    # (four arrivals take at least 3 s at 1 Hz, 0.3 s at 10 Hz)
    deadline = time.monotonic() + 2.5
    for n in range(4):
        last = session.latest("GLOBAL_POSITION_INT")[0]
        wait_until(lambda last=last: session.latest("GLOBAL_POSITION_INT")[0] > last,
                   max(0.0, deadline - time.monotonic()), f"position {n + 1} of 4 at 10 Hz")


def _banner_after(session, since: float) -> bool:
    return "ArduRover V" in session.recent_text(since)


def test_reboot_seen_only_by_its_banner_is_recovered(vehicles, adapters, caplog):
    """No BOOT heartbeat (it boots at once) and no time since boot (SYSTEM_TIME and
    GLOBAL_POSITION_INT stay off until requested): only the banner, on a restarted packet
    sequence, shows the reboot; the recovery requests the rates again, and the time since
    boot that then streams is the new boot's, not a second reboot."""
    caplog.set_level(logging.INFO)
    vehicle, adapter = started(vehicles, adapters, "--boot-s", "0")
    session = adapter._vehicle.require_session()
    since = time.monotonic()
    vehicle.control("reboot quiet")
    wait_until(lambda: session.reboots, 10.0, "the reboot noticed")
    assert "boot message 'ArduRover V4.7.0-dev (9c2b1e4f)'" in session.reboots[0][1]
    assert session.latest("SYSTEM_TIME")[0] < since  # nothing else showed it
    wait_until(lambda: adapter.status() and "fence verified again after the reboot"
               in caplog.text, 10.0, "the fence verified again")
    wait_until(lambda: session.latest("SYSTEM_TIME")[0] > session.reboots[0][0], 5.0,
               "SYSTEM_TIME requested again")
    assert session.get_param("FENCE_ENABLE", timeout_s=0.5, retries=1) == 1.0
    adapter.status()
    assert len(session.reboots) == 1, session.reboots
    assert caplog.text.count("fence verified again after the reboot") == 1


def test_repeated_banner_in_one_boot_is_not_a_reboot(vehicles, adapters, caplog):
    """ArduPilot sends its banner again for every PARAM_REQUEST_LIST: before a reboot it is
    no reboot, and after one (seen by the HEARTBEAT, the banner and the time since boot) the
    recovery runs once."""
    caplog.set_level(logging.INFO)
    vehicle, adapter = started(vehicles, adapters)
    session = adapter._vehicle.require_session()

    def banner_again() -> None:
        since = time.monotonic()
        session.send(session.mav.param_request_list_encode(*session.target))
        wait_until(lambda: _banner_after(session, since), 5.0, "the banner again")

    banner_again()
    assert adapter.status().commandable and session.reboots == []
    since = time.monotonic()
    vehicle.control("reboot")
    wait_until(lambda: adapter.status() and "fence verified again after the reboot"
               in caplog.text, 10.0, "the fence verified again")
    assert _banner_after(session, since)
    banner_again()
    wait_until(lambda: (st := session.latest("SYSTEM_TIME")) and st[0] > session.reboots[0][0]
               and st[1].time_boot_ms > 5000, 10.0, "5 s after the reboot")
    banner_again()
    adapter.status()
    assert len(session.reboots) == 1, session.reboots
    assert caplog.text.count("fence verified again after the reboot") == 1
    assert caplog.text.count("rebooted: not commandable") == 1


def test_a_fence_that_will_do_nothing_is_a_warning(vehicles, adapters, caplog):
    """ArduSub stores and verifies the fence but takes no action on a breach; Rover with
    FENCE_ACTION 0 only reports it."""
    started(vehicles, adapters, "--profile", "auv", profile="auv")
    assert "vehicle 1: ArduSub takes no action on a fence breach: a fence breach is only " \
        "reported" in caplog.text
    caplog.clear()
    started(vehicles, adapters, "--param", "FENCE_ACTION=0")
    assert "vehicle 1: FENCE_ACTION = 0: a fence breach is only reported" in caplog.text


def test_an_armed_vehicle_refuses_to_reboot(vehicles, adapters):
    _, adapter = started(vehicles, adapters)
    assert adapter._vehicle.armed()
    with pytest.raises(CommandRefused, match="MAV_RESULT_FAILED"):
        adapter._vehicle.command(mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1, what="reboot")


def test_each_tcp_port_serves_one_client_at_a_time(vehicles):
    """A second client connects and hears nothing, as on SITL's ports."""
    vehicle = vehicles(listen="tcpin:127.0.0.1:0")
    with socket.create_connection(("127.0.0.1", vehicle.port), timeout=5) as first, \
            socket.create_connection(("127.0.0.1", vehicle.port), timeout=5) as second:
        first.settimeout(5.0)
        assert first.recv(4096)  # the simulation started for it: telemetry flows
        second.settimeout(1.5)
        with pytest.raises(TimeoutError):
            second.recv(4096)


def test_unhealthy_sensors_are_named_at_start(vehicles, adapters, caplog):
    vehicle = vehicles()
    vehicle.control("sensor GPS bad")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    adapter.start()
    assert "vehicle 1 reports unhealthy sensors: GPS" in caplog.text


class TcpGcs:
    """A raw TCP client of one of the vehicle's ports, with a MAVLink parser of its own."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self.heard: list = []

    def listen(self, seconds: float) -> list:
        """What arrived within ``seconds`` (added to ``heard``)."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                break
            if not data:
                break
            self.heard += [m for m in self.mav.parse_buffer(data) or ()
                           if m.get_type() != "BAD_DATA"]
        return self.heard

    def wait_for(self, what, timeout_s: float = 5.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.listen(0.1):
                if what(msg):
                    return msg
        raise AssertionError(f"nothing matching on this port within {timeout_s} s")

    def send(self, msg) -> None:
        self.sock.sendall(msg.pack(self.mav))

    def close(self) -> None:
        self.sock.close()


def _named(name: str):
    return lambda msg: msg.get_type() == name


def test_sitls_further_ports_open_once_the_first_has_a_client(vehicles):
    """Ports P+2 and P+3 refuse connections until P has its client; then each is a MAVLink
    channel of its own (commands answered there, telemetry heard), one client at a time,
    taking a new client after a disconnect."""
    vehicle = vehicles(listen="tcpin:127.0.0.1:0")
    first_port = vehicle.port
    for port in (first_port + 2, first_port + 3):
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", port), timeout=5).close()
    agent = TcpGcs(first_port)
    try:
        agent.wait_for(_named("HEARTBEAT"))  # the simulation started for it
        gcs = TcpGcs(first_port + 2)
        gcs.wait_for(_named("HEARTBEAT"))
        hold = 4  # Rover's HOLD
        gcs.wait_for(lambda m: m.get_type() == "HEARTBEAT"
                     and m.custom_mode != mavlink.ROVER_MODE_INITIALIZING)
        gcs.send(gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                             mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, hold,
                                             0, 0, 0, 0, 0))
        ack = gcs.wait_for(_named("COMMAND_ACK"))
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        agent.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == hold)
        assert not any(m.get_type() == "COMMAND_ACK" for m in agent.heard)  # not its command
        # a second client of port P+2 connects and hears nothing
        second = TcpGcs(first_port + 2)
        assert not second.listen(1.5)
        second.close()
        gcs.close()
        again = TcpGcs(first_port + 2)  # re-accepted after the disconnect
        again.wait_for(_named("HEARTBEAT"))
        again.close()
        other = TcpGcs(first_port + 3)
        other.wait_for(_named("HEARTBEAT"))
        other.close()
    finally:
        agent.close()


def test_each_port_keeps_its_own_message_rates(vehicles, adapters):
    """The adapter on port P+2 requests its rates there; P's client keeps the defaults."""
    vehicle = vehicles(listen="tcpin:127.0.0.1:0")
    first = TcpGcs(vehicle.port)
    try:
        first.wait_for(_named("HEARTBEAT"))
        adapter = adapters(adapter_config(f"tcp:127.0.0.1:{vehicle.port + 2}"))
        adapter.start()
        adapter.take_control()
        assert adapter.status().commandable
        first.heard.clear()
        positions = [m for m in first.listen(2.0) if m.get_type() == "GLOBAL_POSITION_INT"]
        assert 1 <= len(positions) <= 3  # the default 1 Hz, not the adapter's 10 Hz
    finally:
        first.close()


def test_the_further_ports_can_be_left_off(vehicles):
    vehicle = vehicles("--no-serial-ports", listen="tcpin:127.0.0.1:0")
    agent = TcpGcs(vehicle.port)
    try:
        agent.wait_for(_named("HEARTBEAT"))
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", vehicle.port + 2), timeout=5).close()
    finally:
        agent.close()
