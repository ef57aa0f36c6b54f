"""The MAVLink adapter against the MAVLink vehicle simulator, over real UDP and TCP sockets."""

from __future__ import annotations

import logging
import math

import pytest
from helpers_mavlink import adapter_config, adapters, free_udp_port, vehicles, wait_until

from adapters.base import AdapterError, VehicleAdapter, Waypoint

__all__ = ["adapters", "vehicles"]  # fixtures


def distance(fix, x_m: float, y_m: float) -> float:
    return math.hypot(fix.x_m - x_m, fix.y_m - y_m)


def test_connect_over_udp_and_receive_position(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle = vehicles()
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    assert isinstance(adapter, VehicleAdapter)
    adapter.start()
    adapter.take_control()
    assert adapter.status().commandable
    fix = wait_until(adapter.position, 2.0, "a first fix")
    assert fix.source == "gps" and distance(fix, 0, 0) < 0.5
    assert fix.accuracy_m == pytest.approx(2.0)  # GPS_RAW_INT h_acc
    assert adapter.now_s() - fix.time_s < 20.0  # the vehicle's seconds: 1 s at FAST_SIM
    assert "verified by read-back, enabled" in caplog.text
    assert adapter.detections() == []
    adapter.close()
    adapter.close()  # twice is harmless
    assert vehicle.stop() == 0  # SIGTERM handled


def test_goto_and_arrival_over_tcp(vehicles, adapters):
    vehicle = vehicles("--speedup", "80", listen="tcpin:127.0.0.1:0")
    adapter = adapters(adapter_config(f"tcp:127.0.0.1:{vehicle.port}", vehicle_speedup=80))
    adapter.start()
    adapter.take_control()
    for x_m, y_m in [(30.0, 45.0), (-45.0, -15.0)]:
        adapter.goto(Waypoint(x_m=x_m, y_m=y_m, depth_m=0.0, accept_radius_m=3.0))
        wait_until(lambda x=x_m, y=y_m: (f := adapter.position()) and distance(f, x, y) <= 3.0,
                   10.0, f"arrival at ({x_m}, {y_m})")


def test_adapter_listening_with_udpin(vehicles, adapters):
    port = free_udp_port()
    vehicles(listen=f"udpout:127.0.0.1:{port}")
    adapter = adapters(adapter_config(f"udpin:127.0.0.1:{port}"))
    adapter.start()
    adapter.take_control()
    assert adapter.status().commandable


def test_waits_for_the_ekf_after_boot(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle = vehicles("--ekf-delay-s", "30")  # simulated s: 1.5 s at FAST_SIM
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    adapter.start()
    assert "waiting for the EKF of vehicle 1 to report an absolute position" in caplog.text
    assert "EKF of vehicle 1 has an absolute position after" in caplog.text
    assert adapter.position() is not None


def test_ekf_that_never_converges_is_a_clear_error(vehicles, adapters):
    vehicle = vehicles("--ekf-delay-s", "2000")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", ekf_timeout_s=1.0))
    with pytest.raises(AdapterError, match=r"EKF has no absolute horizontal position after 1 s "
                                           r"\(flags 0x085\)"):
        adapter.start()


def test_never_arms_unless_allowed(vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle = vehicles()
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", allow_arming=False))
    adapter.start()
    adapter.take_control()
    assert "is disarmed and allow_arming is off" in caplog.text
    status = adapter.status()
    assert not status.commandable and status.reason == "disarmed"
    adapter.goto(Waypoint(x_m=10.0, y_m=0.0, depth_m=0.0, accept_radius_m=3.0))
    assert "holding the waypoint (10.0, 0.0) until the vehicle is commandable (disarmed)" \
        in caplog.text
    vehicle.control("arm")  # the operator arms it
    wait_until(lambda: adapter.status().commandable, 3.0, "commandable once armed")
    wait_until(lambda: distance(adapter.position(), 10.0, 0.0) <= 3.0, 5.0, "the held waypoint")


def test_auv_dives_to_the_configured_depth(vehicles, adapters):
    vehicle = vehicles("--profile", "auv", "--dead-reckoning-s", "inf")  # DVL-aided below
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", profile="auv",
                                      depth_m=4.0))
    adapter.start()
    adapter.take_control()
    adapter.goto(Waypoint(x_m=20.0, y_m=-20.0, depth_m=0.0, accept_radius_m=3.0))
    fix = wait_until(lambda: (f := adapter.position()) and distance(f, 20, -20) <= 3.0
                     and abs(f.depth_m - 4.0) < 0.5 and f, 10.0, "arrival at 4 m depth")
    assert fix.depth_m == pytest.approx(4.0, abs=0.5)


def test_waypoint_outside_the_fence_is_refused_before_sending(vehicles, adapters):
    vehicle = vehicles()
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    adapter.start()
    with pytest.raises(AdapterError, match=r"waypoint \(300.0, 0.0\) lies outside the fence"):
        adapter.goto(Waypoint(x_m=300.0, y_m=0.0, depth_m=0.0, accept_radius_m=3.0))
