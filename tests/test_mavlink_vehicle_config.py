"""The MAVLink vehicle simulator's typed config: the command line parses into it, and a
simulator is built from one alone, in this process, without argparse."""

from __future__ import annotations

import pytest

from adapters.range_sensor import KnownTarget
from sim.mavlink_vehicle import Simulator, VehicleConfig
from sim.mavlink_vehicle.cli import parse_args, vehicle_config

LISTEN = "udpin:127.0.0.1:0"


def test_the_command_lines_defaults_are_the_configs() -> None:
    assert vehicle_config(parse_args(["--listen", LISTEN])) == VehicleConfig(listen=LISTEN)


def test_the_options_written_as_text_are_parsed_once_into_the_config() -> None:
    config = vehicle_config(parse_args([
        "--listen", LISTEN, "--wind", "2,-1", "--current", "0.5", "--param", "FENCE_ENABLE=1",
        "--param", "FENCE_ENABLE=0", "--drop-out", "HEARTBEAT:2", "--drop-out", "HEARTBEAT",
        "--at", "5:link off", "--target", "t1:3:4", "--zenoh-connect", "tcp/127.0.0.1:7447",
        "--mission-origin", "10,20", "--no-control"]))
    assert config.wind == (2.0, -1.0) and config.current == (0.5, 0.0)
    assert config.param == {"FENCE_ENABLE": 0.0}
    assert config.drop_out == {"HEARTBEAT": 3} and config.drop_in == {}
    assert config.at == ((5.0, "link off"),)
    assert config.target == (KnownTarget(target_id="t1", x_m=3.0, y_m=4.0),)
    assert config.zenoh_connect == ("tcp/127.0.0.1:7447",)
    assert config.mission_origin == (10.0, 20.0) and config.control is False


def test_a_simulator_is_built_from_a_config_alone() -> None:
    sim = Simulator(VehicleConfig(listen=LISTEN, profile="auv", speed_m_s=2.0, boot_s=0.0,
                                  param={"FS_GCS_TIMEOUT": 9.0}))
    try:
        assert sim.params["WPNAV_SPEED"] == 200.0 and sim.params["FS_GCS_TIMEOUT"] == 9.0
        assert sim.booting
        sim.step(0.0)  # a boot of no time ends at the first step
        assert not sim.booting and sim.mode == sim.profile.mode_number("MANUAL")
    finally:
        sim.close()


def test_an_unknown_parameter_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="no parameter 'NOPE'"):
        Simulator(VehicleConfig(listen=LISTEN, param={"NOPE": 1.0}))
