"""Connection strings, the serial link (over a pty), fence geometry, the adapter's config,
the reboot decision."""

from __future__ import annotations

import logging
import os
import socket
import time

import pytest
from helpers_mavlink import mission
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from shapely.geometry import MultiPoint

from adapters.base import AdapterError
from adapters.mavlink import MavlinkAdapter
from adapters.mavlink_config import MavlinkConfig
from adapters.mavlink_fence import EXCLUSION, INCLUSION, fence_area, fence_items
from adapters.mavlink_link import Endpoint, LinkError, open_link, parse_endpoint
from adapters.mavlink_session import PROFILES, BootWatch, Session, mavlink
from adapters.mavlink_state import ekf_position_ok


@pytest.mark.parametrize(("text", "expected"), [
    ("udpin:0.0.0.0:14550", Endpoint("udpin", "0.0.0.0", 14550)),
    ("udp:127.0.0.1:14550", Endpoint("udpin", "127.0.0.1", 14550)),
    ("udpout:192.168.2.2:14550", Endpoint("udpout", "192.168.2.2", 14550)),
    ("tcp:127.0.0.1:5760", Endpoint("tcp", "127.0.0.1", 5760)),
    ("tcpin:0.0.0.0:5760", Endpoint("tcpin", "0.0.0.0", 5760)),
    ("/dev/ttyUSB0", Endpoint("serial", device="/dev/ttyUSB0", baud=57600)),
    ("/dev/ttyUSB0:921600", Endpoint("serial", device="/dev/ttyUSB0", baud=921600)),
    ("/dev/ttyACM0,115200", Endpoint("serial", device="/dev/ttyACM0", baud=115200)),
    ("serial:/dev/ttyAMA0:57600", Endpoint("serial", device="/dev/ttyAMA0", baud=57600)),
])
def test_connection_strings_as_mavproxy_writes_them(text, expected):
    assert parse_endpoint(text) == expected


@pytest.mark.parametrize("text", ["udp:14550", "tcp:host:port", "ftp:a:1", "/dev/tty:fast", ""])
def test_bad_connection_strings_say_what_is_expected(text):
    with pytest.raises(LinkError, match="expected udpin:HOST:PORT|not a number"):
        parse_endpoint(text)


def test_serial_link_talks_raw_bytes_over_a_pty():
    master, slave = os.openpty()
    link = open_link(parse_endpoint(f"{os.ttyname(slave)}:115200"))
    try:
        os.write(master, b"\xfd\x00\x01binary\n\x03")
        received = b""
        while len(received) < 11:
            chunk = link.recv(1.0)
            assert chunk, "nothing read from the pty"
            received += chunk
        assert received == b"\xfd\x00\x01binary\n\x03"  # raw: no newline translation
        link.send(b"\x00\xfe")
        assert os.read(master, 16) == b"\x00\xfe"
    finally:
        link.close()
        link.close()  # twice is harmless
        os.close(master)
        os.close(slave)


def test_a_missing_serial_device_is_a_clear_error():
    with pytest.raises(LinkError, match="/dev/does-not-exist:57600: No such file"):
        open_link(parse_endpoint("/dev/does-not-exist"))


def test_tcp_connect_gives_up_after_its_timeout():
    with pytest.raises(LinkError, match="nothing accepts TCP connections"):
        open_link(parse_endpoint("tcp:127.0.0.1:9"), connect_timeout_s=0.3)


def test_fence_is_the_aoi_ring_with_holes_excluded():
    m = mission(aoi_holes=[[(-10, -10), (10, -10), (10, 10), (-10, 10)]],
                nodes=[{"id": "n1", "x_m": 40.0, "y_m": 40.0}])
    items = fence_items(fence_area(m.aoi_polygon), m.frame)
    assert [i.command for i in items] == [INCLUSION] * 4 + [EXCLUSION] * 4
    assert {i.vertices for i in items} == {4}
    lats = [i.lat_e7 / 1e7 for i in items[:4]]
    assert max(lats) - min(lats) == pytest.approx(150 / 111_000, rel=0.01)  # 150 m north-south
    grown = fence_area(m.aoi_polygon, margin_m=10.0)
    assert grown.exterior.bounds == pytest.approx((-85, -85, 85, 85))
    assert len(grown.interiors) == 0  # a 20 m hole shrunk by 10 m on each side vanishes


def test_ekf_rule_follows_ardupilot():
    assert ekf_position_ok(mavlink.EKF_PRED_POS_HORIZ_ABS, armed=False)
    assert not ekf_position_ok(mavlink.EKF_PRED_POS_HORIZ_ABS, armed=True)
    assert not ekf_position_ok(mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_CONST_POS_MODE, armed=True)
    assert ekf_position_ok(mavlink.EKF_POS_HORIZ_ABS, armed=True)


def test_guided_mode_numbers_differ_between_rover_and_sub():
    assert PROFILES["usv"].guided == 15 and PROFILES["auv"].guided == 4
    assert PROFILES["usv"].mode_name(4) == "HOLD" and PROFILES["auv"].mode_name(19) == "MANUAL"


def test_config_forbids_unknown_keys_and_is_frozen():
    with pytest.raises(ValidationError, match="extra"):
        MavlinkConfig(connection="tcp:127.0.0.1:5760", arm=True)
    cfg = MavlinkConfig(connection="tcp:127.0.0.1:5760")
    assert cfg.allow_arming is False and cfg.profile == "usv"
    with pytest.raises(ValidationError):
        cfg.allow_arming = True


def test_unknown_message_in_rates_is_named():
    cfg = MavlinkConfig(connection="tcp:127.0.0.1:5760", rates_hz={"GLOBAL_POSITION": 5.0})
    with pytest.raises(AdapterError, match="rates_hz: 'GLOBAL_POSITION' is not a MAVLink message"):
        MavlinkAdapter(cfg, mission())


def test_a_mission_without_wgs84_anchor_is_refused():
    local_only = mission(origin=None)
    with pytest.raises(AdapterError, match="neither origin nor aoi_geojson"):
        MavlinkAdapter(MavlinkConfig(connection="tcp:127.0.0.1:5760"), local_only)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-3000, 3000), st.floats(-3000, 3000)), min_size=3,
                max_size=12, unique=True))
def test_fence_vertices_survive_the_trip_to_degrees_e7(points):
    area = MultiPoint(points).convex_hull
    if area.geom_type != "Polygon" or area.area < 1.0:
        return
    m = mission()
    items = fence_items(area, m.frame)
    xs, ys = m.frame.to_local([i.lon_e7 / 1e7 for i in items], [i.lat_e7 / 1e7 for i in items])
    ring = list(area.exterior.coords)[:-1]
    assert len(items) == len(ring)
    for (x, y), (rx, ry) in zip(zip(xs, ys, strict=True), ring, strict=True):
        assert abs(x - rx) < 0.02 and abs(y - ry) < 0.02  # 1e-7 degree is about 1 cm


class _Vehicle:
    """Encodes what ArduPilot sends, with the packet sequence numbers a test chooses."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def at(self, seq: int, msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
        self.mav.seq = seq
        msg.pack(self.mav)  # stamps the sequence number into the header
        return msg

    def text(self, seq: int, text: str) -> mavlink.MAVLink_message:
        return self.at(seq, self.mav.statustext_encode(mavlink.MAV_SEVERITY_INFO, text.encode()))

    def heartbeat(self, seq: int, state: int = mavlink.MAV_STATE_STANDBY):
        return self.at(seq, self.mav.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT,
                                                      mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                                      state))

    def system_time(self, seq: int, boot_ms: int):
        return self.at(seq, self.mav.system_time_encode(0, boot_ms))


BANNERS = ["ArduRover V4.6.2 (c1a2b3d4)", "ArduSub V4.5.0-beta2 (0a1b2c3d)",
           "ArduRover V4.7.0-dev (9c2b1e4f)", "ArduPilot Ready"]


@pytest.mark.parametrize("banner", BANNERS)
def test_banner_on_a_restarted_sequence_is_one_reboot(banner):
    watch, v = BootWatch(), _Vehicle()
    for seq in range(90, 101):
        assert watch.observe(v.heartbeat(seq)) == ""
    assert watch.observe(v.system_time(101, 600_000)) == ""
    assert watch.observe(v.heartbeat(0)) == ""  # a new count, but no signal by itself
    assert "boot message" in watch.observe(v.text(1, banner))
    # the same boot's other signals are no second reboot
    assert watch.observe(v.text(2, "Frame: BOAT")) == ""
    assert watch.observe(v.text(3, "ArduPilot Ready")) == ""
    assert watch.observe(v.heartbeat(4, mavlink.MAV_STATE_BOOT)) == ""
    assert watch.observe(v.system_time(5, 800)) == ""  # the new boot's clock, not a step back
    assert watch.observe(v.heartbeat(6)) == ""
    assert watch.observe(v.text(7, banner)) == ""  # a GCS asked for the parameter list


def test_sequence_wrap_and_packet_loss_are_no_reboot():
    """The banner again (a GCS asked for the parameter list) after the count wrapped, or
    after lost packets made it jump, is no reboot; the count alone never is."""
    watch, v = BootWatch(), _Vehicle()

    def packets(seqs) -> None:
        for seq in seqs:
            assert watch.observe(v.heartbeat(seq % 256)) == "", seq

    packets([*range(240, 256), *range(0, 20)])  # wrap-around
    assert watch.observe(v.text(20, BANNERS[0])) == ""
    packets([*range(21, 30), *range(200, 210)])  # 170 packets lost: a jump to a large number
    assert watch.observe(v.text(210, BANNERS[0])) == ""
    packets([*range(211, 230), *range(5, 20)])  # lost packets: a jump to a small number ...
    packets(range(20, 20 + 256))  # ... one count's cycle ago
    assert watch.observe(v.heartbeat(19)) == ""  # a duplicate
    assert watch.observe(v.text(20, BANNERS[0])) == ""


def test_time_since_boot_going_back_is_one_reboot_with_its_heartbeat():
    watch, v = BootWatch(), _Vehicle()
    assert watch.observe(v.heartbeat(10)) == ""
    assert watch.observe(v.system_time(11, 90_000)) == ""
    assert "went back from 90.0 s to 0.3 s" in watch.observe(v.system_time(12, 300))
    assert watch.observe(v.heartbeat(13, mavlink.MAV_STATE_BOOT)) == ""
    assert watch.observe(v.heartbeat(14)) == ""
    assert "HEARTBEAT says it is booting" in watch.observe(
        v.heartbeat(15, mavlink.MAV_STATE_BOOT))  # a second reboot, seen by its heartbeat


def test_bytes_before_the_vehicle_is_heard_are_debug_then_warnings(caplog):
    """The tail of a frame on its way when we connected ("Bad prefix") is no news; garbage
    once the vehicle is heard is."""
    caplog.set_level(logging.DEBUG, logger="adapters.mavlink_session")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    session = Session(open_link(parse_endpoint(f"udpin:127.0.0.1:{port}")), source_system=255,
                      source_component=190, target_system=1, target_component=1)
    session.start()
    vehicle = _Vehicle()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        try:
            peer.sendto(b"\x01" * 40, ("127.0.0.1", port))
            time.sleep(0.3)
            peer.sendto(vehicle.heartbeat(1).get_msgbuf(), ("127.0.0.1", port))
            deadline = time.monotonic() + 5
            while session.latest("HEARTBEAT") is None and time.monotonic() < deadline:
                time.sleep(0.02)
            peer.sendto(b"\x02" * 30, ("127.0.0.1", port))
            deadline = time.monotonic() + 5
            while "discarded 30 bytes" not in caplog.text and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            session.close()
    discarded = [(r.levelno, r.getMessage()) for r in caplog.records
                 if "discarded" in r.getMessage()]
    assert discarded[0][0] == logging.DEBUG and "discarded 40 bytes" in discarded[0][1]
    assert discarded[-1][0] == logging.WARNING and "discarded 30 bytes" in discarded[-1][1]
