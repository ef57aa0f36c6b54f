"""A MAVLink 2 vehicle that answers like ArduPilot Rover (boat frame) or ArduSub, for tests.

It behaves as docs/MAVLINK.md's "ArduPilot as measured" describe SITL (ArduPilot master of 2025-07):

- Boot: INITIALISING (Rover; ArduSub reports MAV_STATE_BOOT) for ``--boot-s`` of simulated
  time, with the boot STATUSTEXT burst, then ``--mode`` (MANUAL); the EKF has no absolute
  position for ``--ekf-delay-s`` of simulated time (SITL: about 40 s).
- GUIDED (Rover 15, ArduSub 4) takes SET_POSITION_TARGET_GLOBAL_INT, never acknowledged;
  Rover echoes its target in POSITION_TARGET_GLOBAL_INT. Inside WP_RADIUS (ArduSub:
  WPNAV_RADIUS) it counts the target reached, stops driving and echoes its loiter point.
- Motion: ground velocity follows the demand with a time constant ``--response-s`` (so it
  overshoots); undriven (reached, HOLD, MANUAL, disarmed) it drifts with ``--wind`` and
  ``--current`` (east,north m/s of drift; SITL's motorboat carries both).
- Fence: uploaded with the mission protocol (asks with MISSION_REQUEST like ArduPilot, re-asks
  after 1 s, reads back with MISSION_REQUEST_LIST/MISSION_REQUEST_INT); targets outside it are
  accepted, but Rover's avoidance (AVOID_ENABLE, on by default) stops the boat FENCE_MARGIN
  inside it; a breach while armed switches Rover to FENCE_ACTION's mode (0 report, 1 RTL,
  2 HOLD) with no CRITICAL system status and no breach text (an operator's mode change during
  it says "Manual recovery started"), ArduSub takes no action; FENCE_STATUS (breach_status,
  breach_count since boot, breach_type) is sent while the fence is enabled; arming outside it
  is refused. MAV_CMD_DO_FENCE_ENABLE lasts until a reboot; the FENCE_ENABLE parameter
  persists. HOLD reports system status STANDBY, as Rover does.
- Reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN or ``reboot``; the command is refused with
  MAV_RESULT_FAILED while armed): boot time restarts (SYSTEM_TIME),
  the sequence number restarts, the boot texts come again (the banner "ArduRover V4.7.0-dev
  (9c2b1e4f)" or "ArduSub ...", "Frame: BOAT", ..., "ArduPilot Ready"; the banner also answers
  every PARAM_REQUEST_LIST, as ArduPilot's does), the fence is enabled again only if
  FENCE_ENABLE is set, message intervals revert to their defaults, the vehicle is disarmed in
  its initial mode. The fence points and parameters persist.
- GCS failsafe on the simulator's own clock: with FS_GCS_ENABLE set and no HEARTBEAT from
  system MAV_GCS_SYSID for FS_GCS_TIMEOUT simulated seconds (after a first one), Rover holds
  (ArduSub with 2 disarms); the heartbeat's system status is CRITICAL while a failsafe lasts.
- Position: Rover's GPS always has a fix. ArduSub's receiver (GPS1_TYPE 1) has one only within
  ``--gps-max-depth-m`` of the surface, and the EKF keeps an absolute position without it for
  ``--dead-reckoning-s`` of simulated time (a DVL-aided sub: ``inf``). With GPS1_TYPE 14
  (MAVLink) its only GPS is GPS_INPUT from a companion computer (the adapter forwarding TRN
  estimates): no absolute position, so no GUIDED and no position targets, until one arrives,
  and none once GPS_INPUT stops for ``GPS_TIMEOUT_S``. EK3_SRC1_POSXY must be 3 (GPS).
- Parameters WP_RADIUS / WPNAV_RADIUS, WP_SPEED, CRUISE_SPEED / WPNAV_SPEED, FENCE_ENABLE,
  FENCE_ACTION, FENCE_MARGIN, FS_GCS_ENABLE, FS_GCS_TIMEOUT, MAV_SYSID, MAV_GCS_SYSID answer
  PARAM_REQUEST_READ (by name or index), PARAM_REQUEST_LIST and PARAM_SET with PARAM_VALUE;
  an unknown name gets no answer, as from ArduPilot. MAV_SYSID applies after a reboot.

Simulated time runs ``--speedup`` times faster than wall time (motion, EKF delay, failsafes,
``time_boot_ms``); telemetry rates stay in wall seconds to spare the test machine.

A payload process on each vehicle: with ``--zenoh-connect``, ``--mission``, ``--robot-id``
and ``--target ID:X:Y`` (mission-local metres) it publishes every target that comes within
``--sensor-range-m`` of its track on ``keys.robot_detections`` (``protocol.messages.
PayloadDetection``), as a real sensor's payload process would. With ``--trn-hz`` it also runs a
TRN estimator: its true position (plus ``--trn-noise-m`` of seeded noise, claiming
``--trn-accuracy-m``) on ``keys.robot_trn`` at that rate (wall time); ``trn off`` stops it.

Usage::

    python -m sim.mavlink_vehicle --listen udpin:127.0.0.1:0 --profile usv --speedup 10

``--listen`` takes ``udpin:`` (answers whoever speaks), ``tcpin:`` (waits for its client before
the simulation starts and serves one client at a time, like SITL's ports: a second client
connects and hears nothing) or ``udpout:`` (sends to a listening GCS). Port 0 picks a free
port. Once listening it prints ``READY <connection>`` on stdout, with the real port.

Control channel: one command per line on stdin, answered with ``OK <command>`` or
``ERR <command>: <why>`` on stdout; ``--at T:COMMAND`` runs one T wall seconds after the start.

    mode NAME            switch mode as an operator would (HOLD, GUIDED, MANUAL, ...)
    arm | disarm         as the operator's switch would
    heartbeat off|on     stop or resume HEARTBEAT only
    link off|on          drop everything, both ways (a radio outage)
    ekf lost|ok          lose or regain the EKF's absolute position
    garbage [N]          send N random bytes (default 64) and one frame with a bad CRC
    deny CMD | allow CMD answer COMMAND_LONG CMD (MAV_CMD_... name) with MAV_RESULT_DENIED
    drop-out TYPE [N]    drop the next N outgoing TYPE messages (default 1)
    drop-in TYPE [N]     ignore the next N incoming TYPE messages (default 1)
    fence-nack RESULT    answer fence uploads with MISSION_ACK RESULT (MAV_MISSION_...); "off"
    reboot [quiet]       reboot the autopilot; quiet: SYSTEM_TIME and GLOBAL_POSITION_INT stay
                         off until a GCS requests them (MAVn_* rates that leave them out)
    param NAME VALUE     set a parameter as from another GCS
    sensor NAME ok|bad   a sensor's health in SYS_STATUS (MAV_SYS_STATUS_SENSOR_..., e.g. GPS)
    drift E N            set the wind drift to (E, N) m/s
    trn off|on           stop or resume the TRN estimator's estimates
    quit                 exit
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import select
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry

from adapters.mavlink_link import LinkError, open_link, parse_endpoint
from adapters.mavlink_session import PROFILES, enum_value, message_id
from adapters.range_sensor import KnownTarget, RangeSensor
from protocol.geo import LocalFrame

log = logging.getLogger("sim.mavlink_vehicle")

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
_FENCE_COMMANDS = {mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                   mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                   mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT,
                   mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                   mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}
_GLOBAL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT,
                  mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_POS_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
_EKF_GOOD = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
             | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
             | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS)
_EKF_CONVERGING = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_CONST_POS_MODE
_UPLOAD_TIMEOUT_S = 8.0
_STREAMS = ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "EKF_STATUS_REPORT", "POSITION_TARGET_GLOBAL_INT",
            "SYSTEM_TIME", "FENCE_STATUS", "SYS_STATUS")
_DEFAULT_INTERVAL_S = 1.0
"""Every stream's interval after boot (the MAVn_* rates), wall seconds."""
_FIRMWARE = "V4.7.0-dev (9c2b1e4f)"
"""The banner's version and git hash, as SITL built from master prints them."""
_BOOT_TEXTS = ("RCOut: PWM:1-16", "ArduPilot Ready", "EKF3 waiting for GPS config data",
               "GPS 1: detected u-blox")
"""What follows the banner while ArduPilot boots."""
_BOOT_CLOCK_STREAMS = ("SYSTEM_TIME", "GLOBAL_POSITION_INT")
GPS_TYPE_MAVLINK = 14
"""GPS1_TYPE: the GPS is GPS_INPUT from a companion computer."""
GPS_TIMEOUT_S = 4.0
"""Simulated seconds without a fix after which ArduPilot's GPS driver reports none."""


@dataclass(frozen=True, kw_only=True)
class VehicleConfig:
    """What a simulated vehicle is started with, typed, so that a test or the mission runner
    can build a :class:`Simulator` without argparse. Each field is the command-line option of
    that name (``speed_m_s`` is ``--speed-m-s``, described by ``--help``), with its default;
    the options written as text (E,N; NAME=VALUE; TYPE[:N]; T:COMMAND; ID:X:Y) are parsed."""

    listen: str
    profile: str = "usv"
    system_id: int = 1
    component_id: int = 1
    lat: float = 41.934899
    lon: float = 123.653555
    speed_m_s: float = 1.5
    vertical_speed_m_s: float = 0.5
    response_s: float = 1.0
    max_water_speed_m_s: float = 0.0
    wind: tuple[float, float] = (0.0, 0.0)
    """(east, north) m/s of drift, as ``current``."""
    current: tuple[float, float] = (0.0, 0.0)
    speedup: float = 1.0
    mode: str | None = None
    armed: bool = False
    boot_s: float = 2.0
    heartbeat_hz: float = 1.0
    ekf_delay_s: float = 0.0
    h_acc_m: float = 2.0
    gps_max_depth_m: float = 0.5
    dead_reckoning_s: float = 10.0
    param: Mapping[str, float] = field(default_factory=dict)
    """A parameter's value at boot, by name."""
    mission_request: str = "request"
    mission_retry_s: float = 1.0
    max_fence_items: int = 100
    deny: tuple[str, ...] = ()
    prearm_failure: str | None = None
    drop_out: Mapping[str, int] = field(default_factory=dict)
    """How many of the next outgoing messages of each type to drop; ``drop_in`` incoming."""
    drop_in: Mapping[str, int] = field(default_factory=dict)
    loss: float = 0.0
    fence_nack: str | None = None
    at: tuple[tuple[float, str], ...] = ()
    """(wall seconds after the start, control command)."""
    control: bool = True
    zenoh_connect: tuple[str, ...] = ()
    mission: str | None = None
    robot_id: str | None = None
    mission_origin: tuple[float, float] = (0.0, 0.0)
    target: tuple[KnownTarget, ...] = ()
    sensor_range_m: float = 10.0
    trn_hz: float = 0.0
    trn_accuracy_m: float = 2.0
    trn_noise_m: float = 0.0
    seed: int = 0


def default_params(config: VehicleConfig) -> dict[str, float]:
    """The parameters the simulator answers for, with ArduPilot's defaults (SITL's where they
    differ); ``--param NAME=VALUE`` overrides them like a SITL defaults file."""
    common = {"FENCE_ENABLE": 0.0, "FENCE_ACTION": 1.0, "FENCE_MARGIN": 2.0, "FENCE_TYPE": 6.0,
              "GPS1_TYPE": 1.0, "EK3_SRC1_POSXY": 3.0, "EK3_SRC1_VELXY": 3.0,
              "EK3_SRC1_VELZ": 3.0,
              "FS_GCS_TIMEOUT": 5.0, "MAV_SYSID": float(config.system_id), "MAV_GCS_SYSID": 255.0}
    if config.profile == "auv":
        params = common | {"WPNAV_RADIUS": 200.0, "WPNAV_SPEED": 100 * config.speed_m_s,
                           "FS_GCS_ENABLE": 2.0}
    else:
        params = common | {"WP_RADIUS": 2.0, "WP_SPEED": 0.0, "CRUISE_SPEED": config.speed_m_s,
                           "FS_GCS_ENABLE": 0.0, "AVOID_ENABLE": 3.0}
    for name, value in config.param.items():
        if name not in params:
            raise ValueError(f"--param {name}={value:g}: the simulator has no parameter {name!r} "
                             f"(it has {', '.join(sorted(params))})")
        params[name] = value
    return params


@dataclass
class Upload:
    """A fence upload in progress."""

    count: int
    peer: tuple[int, int]
    items: list = field(default_factory=list)
    last_request: float = 0.0
    last_item: float = 0.0


class Simulator:
    """One simulated vehicle: state, physics, MAVLink handlers and the fault switches."""

    def __init__(self, config: VehicleConfig) -> None:
        self.config = config
        self.profile = PROFILES[config.profile]
        self.frame = LocalFrame(config.lat, config.lon)
        self.params = default_params(config)
        self.param_names = sorted(self.params)
        self.mav = mavlink.MAVLink(None, srcSystem=config.system_id, srcComponent=config.component_id)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.rng = random.Random(config.seed)
        self.link = open_link(parse_endpoint(config.listen))
        # vehicle state (local metres; velocities over ground, m/s of simulated time)
        self.x_m = self.y_m = self.depth_m = self.heading_rad = 0.0
        self.vx = self.vy = 0.0
        self.wind = config.wind
        self.current = config.current
        self.mode = self.profile.mode_number("MANUAL")
        self.armed = False
        self.target: tuple[float, float, float] | None = None
        self.target_e7 = (0, 0)
        self.reached = False
        self.fence: list = []
        self.fence_enabled = False
        self.breached = False
        self.breach_count = 0  # since boot (FENCE_STATUS)
        self._fence_area: tuple[int, BaseGeometry] | None = None  # (id of the fence list, area)
        self.gcs_failsafe = False
        self.last_gcs_s: float | None = None  # simulated time of the last GCS heartbeat
        self.upload: Upload | None = None
        self.booting = True
        # faults
        self.heartbeat_on = self.link_on = True
        self.ekf_lost = False
        self.denied = {self._command_id(c) for c in config.deny}
        self.unhealthy = 0  # SYS_STATUS sensor bits reported unhealthy
        self.drop_out: Counter[str] = Counter(config.drop_out)
        self.drop_in: Counter[str] = Counter(config.drop_in)
        self.fence_nack = (enum_value("MAV_MISSION_RESULT", config.fence_nack)
                           if config.fence_nack else None)
        self.schedule = sorted(config.at)
        self.payload = Payload(config) if config.zenoh_connect else None
        # clocks
        self.start = time.monotonic()
        self.boot(first=True)

    # time

    def sim_s(self) -> float:
        """Simulated seconds since boot (SYSTEM_TIME's time_boot_ms)."""
        return (time.monotonic() - self.booted) * self.config.speedup

    def wall_s(self) -> float:
        return time.monotonic() - self.start

    def ekf_ready(self) -> bool:
        return (not self.ekf_lost and not self.booting and self.sim_s() >= self.config.ekf_delay_s
                and self.nav.has_position(self.sim_s()))

    def boot(self, first: bool = False, quiet: bool = False) -> None:
        """Power-on or reboot: what ArduPilot keeps (parameters, fence points) and what not."""
        self.booted = time.monotonic()
        self.booting = True
        if self.profile.name == "usv":
            self.mode = mavlink.ROVER_MODE_INITIALIZING
        self.armed = False
        self.target, self.reached = None, False
        self.fence_enabled = self.params["FENCE_ENABLE"] == 1
        self.breached = self.gcs_failsafe = False
        self.breach_count = 0
        self.last_gcs_s = None
        self.nav = Navigation(self)  # the EKF starts again without a position
        self.upload = None
        self.intervals = {name: _DEFAULT_INTERVAL_S for name in _STREAMS}
        if quiet:  # a port whose SRn_ rates leave these out: nothing shows the time since boot
            self.intervals.update({name: math.inf for name in _BOOT_CLOCK_STREAMS})
        self.next_send = {name: 0.0 if self.intervals.get(name, 0.0) < math.inf else math.inf
                          for name in _STREAMS + ("HEARTBEAT",)}
        self.mav = mavlink.MAVLink(None, srcSystem=int(self.params["MAV_SYSID"]),
                                   srcComponent=self.config.component_id)  # seq restarts at 0
        if not first:
            log.info("rebooted: fence %s, message rates reset",
                     "enabled (FENCE_ENABLE 1)" if self.fence_enabled else "disabled")

    def finish_boot(self) -> None:
        self.booting = False
        self.mode = self.profile.mode_number(self.config.mode or "MANUAL")
        self.armed = self.config.armed
        self.banner()
        for text in _BOOT_TEXTS:
            self.text(mavlink.MAV_SEVERITY_INFO, text)

    def banner(self) -> None:
        """ArduPilot's banner (GCS_MAVLINK::send_banner): the firmware string, then the frame;
        sent while booting and again whenever a GCS asks for the parameter list."""
        firmware = self.profile.firmware
        frame = "BOAT" if self.profile.name == "usv" else "VECTORED"
        self.text(mavlink.MAV_SEVERITY_INFO, f"{firmware} {_FIRMWARE}")
        self.text(mavlink.MAV_SEVERITY_INFO, f"Frame: {frame}")

    # sending

    def send(self, msg: mavlink.MAVLink_message) -> None:
        name = msg.get_type()
        if not self.link_on or self._lost():
            return
        if self.drop_out[name] > 0:
            self.drop_out[name] -= 1
            log.info("fault: dropped outgoing %s", name)
            return
        self.link.send(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def _lost(self) -> bool:
        return self.config.loss > 0 and self.rng.random() < self.config.loss

    def text(self, severity: int, text: str) -> None:
        log.info("statustext: %s", text)
        self.send(self.mav.statustext_encode(severity, text.encode()[:50]))

    def ack(self, msg, command: int, result: int) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent()))

    def mission_ack(self, peer: tuple[int, int], result: int) -> None:
        self.send(self.mav.mission_ack_encode(*peer, result, FENCE))

    # receiving

    def receive(self, data: bytes) -> None:
        for msg in self.parser.parse_buffer(data) or ():
            name = msg.get_type()
            if name == "BAD_DATA" or not self.link_on or self._lost():
                continue
            if self.drop_in[name] > 0:
                self.drop_in[name] -= 1
                log.info("fault: ignored incoming %s", name)
                continue
            if getattr(msg, "target_system", self.mav.srcSystem) not in (0, self.mav.srcSystem):
                continue
            handler = getattr(self, f"on_{name.lower()}", None)
            if handler is not None:
                handler(msg)

    def on_heartbeat(self, msg) -> None:
        """ArduPilot's GCS failsafe counts heartbeats from system MAV_GCS_SYSID only."""
        if msg.get_srcSystem() == int(self.params["MAV_GCS_SYSID"]):
            self.last_gcs_s = self.sim_s()
            if self.gcs_failsafe:
                self.gcs_failsafe = False
                self.text(mavlink.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")

    def on_command_long(self, msg) -> None:
        cmd = msg.command
        if cmd in self.denied:
            self.ack(msg, cmd, mavlink.MAV_RESULT_DENIED)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            self.ack(msg, cmd, self.set_mode(int(msg.param2)))
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.ack(msg, cmd, self.set_armed(msg.param1 == 1))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.ack(msg, cmd, self.set_interval(int(msg.param1), msg.param2))
        elif cmd == mavlink.MAV_CMD_DO_FENCE_ENABLE and msg.param1 in (0, 1):
            self.fence_enabled = msg.param1 == 1  # until the next reboot: FENCE_ENABLE persists
            self.ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            self.text(mavlink.MAV_SEVERITY_INFO,
                      "Fence enabled" if self.fence_enabled else "Fence disabled")
        elif cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and msg.param1 == 1:
            if self.armed:
                self.ack(msg, cmd, mavlink.MAV_RESULT_FAILED)
                return
            self.ack(msg, cmd, mavlink.MAV_RESULT_ACCEPTED)
            self.boot()
        else:
            self.ack(msg, cmd, mavlink.MAV_RESULT_UNSUPPORTED)

    def on_set_mode(self, msg) -> None:
        self.ack(msg, mavlink.MAVLINK_MSG_ID_SET_MODE, self.set_mode(msg.custom_mode))

    def set_mode(self, mode: int) -> int:
        try:
            name = self.profile.mode_name(mode)
            self.profile.mode_number(name)
        except ValueError:
            return mavlink.MAV_RESULT_DENIED
        if self.booting:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == self.profile.guided and not self.ekf_ready():
            self.text(mavlink.MAV_SEVERITY_WARNING, "Mode change to GUIDED failed: needs position")
            return mavlink.MAV_RESULT_FAILED
        self.change_mode(mode, "GCS")
        return mavlink.MAV_RESULT_ACCEPTED

    def change_mode(self, mode: int, why: str) -> None:
        if mode != self.mode and self.breached and why in ("GCS", "operator"):
            self.text(mavlink.MAV_SEVERITY_INFO, "Manual recovery started")  # AC_Fence's
        if mode != self.mode:
            log.info("mode %s -> %s (%s)", self.profile.mode_name(self.mode),
                     self.profile.mode_name(mode), why)
            self.target, self.reached = None, False  # entering GUIDED holds position
            if mode == self._rtl_mode():
                self.target = (0.0, 0.0, 0.0)  # home: where it booted first
        self.mode = mode

    def _rtl_mode(self) -> int:
        return mavlink.ROVER_MODE_RTL if self.profile.name == "usv" else mavlink.SUB_MODE_SURFACE

    def _hold_mode(self) -> int:
        return mavlink.ROVER_MODE_HOLD if self.profile.name == "usv" else mavlink.SUB_MODE_POSHOLD

    def set_armed(self, armed: bool) -> int:
        why_not = ("EKF not ready" if not self.ekf_ready() else
                   "vehicle outside fence" if self.fence_active() and not self.inside_fence(
                       self.x_m, self.y_m) else self.config.prearm_failure)
        if armed and why_not:
            self.text(mavlink.MAV_SEVERITY_CRITICAL, f"PreArm: {why_not}")
            return mavlink.MAV_RESULT_FAILED
        if armed != self.armed:
            log.info("%s", "armed" if armed else "disarmed")
        self.armed = armed
        return mavlink.MAV_RESULT_ACCEPTED

    def set_interval(self, msg_id: int, interval_us: float) -> int:
        names = {message_id(n): n for n in _STREAMS}
        if msg_id not in names:
            return mavlink.MAV_RESULT_FAILED
        name = names[msg_id]
        self.intervals[name] = (_DEFAULT_INTERVAL_S if interval_us == 0 else
                                math.inf if interval_us < 0 else interval_us / 1e6)
        self.next_send[name] = self.wall_s()  # the new rate starts now
        return mavlink.MAV_RESULT_ACCEPTED

    def on_set_position_target_global_int(self, msg) -> None:
        if self.mode != self.profile.guided or not self.ekf_ready():
            log.info("ignored a position target: mode %s, EKF ready %s",
                     self.profile.mode_name(self.mode), self.ekf_ready())
            return
        if msg.coordinate_frame not in _GLOBAL_FRAMES or msg.type_mask & _POS_IGNORE:
            return
        x, y = self.frame.to_local(msg.lon_int / 1e7, msg.lat_int / 1e7)
        # Rover takes targets outside the fence too: only a breach triggers FENCE_ACTION
        depth = max(0.0, -msg.alt) if self.profile.name == "auv" else 0.0
        self.target, self.reached = (float(x), float(y), depth), False
        self.target_e7 = (msg.lat_int, msg.lon_int)

    def on_gps_input(self, msg) -> None:
        self.nav.gps_input(msg, self.sim_s())

    # parameters

    def param_value(self, name: str) -> mavlink.MAVLink_message:
        return self.mav.param_value_encode(name.encode(), self.params[name],
                                           mavlink.MAV_PARAM_TYPE_REAL32, len(self.params),
                                           self.param_names.index(name))

    def on_param_request_read(self, msg) -> None:
        name = msg.param_id if msg.param_index < 0 else (
            self.param_names[msg.param_index] if msg.param_index < len(self.param_names) else "")
        if name in self.params:
            self.send(self.param_value(name))

    def on_param_request_list(self, msg) -> None:
        self.banner()  # as ArduPilot's handle_param_request_list does
        for name in self.param_names:
            self.send(self.param_value(name))

    def on_param_set(self, msg) -> None:
        if msg.param_id not in self.params:
            return  # ArduPilot does not answer for a parameter it lacks
        self.set_param(msg.param_id, msg.param_value)
        self.send(self.param_value(msg.param_id))

    def set_param(self, name: str, value: float) -> None:
        self.params[name] = float(value)
        log.info("parameter %s = %g", name, value)
        if name == "FENCE_ENABLE":
            self.fence_enabled = value == 1

    # fence mission protocol

    def on_mission_count(self, msg) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != FENCE:
            self.mission_ack(peer, mavlink.MAV_MISSION_UNSUPPORTED)
        elif self.fence_nack is not None:
            self.mission_ack(peer, self.fence_nack)
        elif msg.count > self.config.max_fence_items:
            self.text(mavlink.MAV_SEVERITY_WARNING,
                      f"Only {self.config.max_fence_items} items are supported")
            self.mission_ack(peer, mavlink.MAV_MISSION_NO_SPACE)
        elif msg.count == 0:
            self.fence = []
            self.mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)
        else:
            self.upload = Upload(msg.count, peer, last_item=time.monotonic())
            self.request_next()

    def request_next(self) -> None:
        up = self.upload
        assert up is not None
        up.last_request = time.monotonic()
        seq = len(up.items)
        if self.config.mission_request == "request_int":
            self.send(self.mav.mission_request_int_encode(*up.peer, seq, FENCE))
        else:
            self.send(self.mav.mission_request_encode(*up.peer, seq, FENCE))

    def on_mission_item_int(self, msg) -> None:
        up = self.upload
        if up is None or msg.mission_type != FENCE:
            return
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.seq != len(up.items):
            self.mission_ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if msg.frame not in _GLOBAL_FRAMES or msg.command not in _FENCE_COMMANDS:
            bad_frame = msg.frame not in _GLOBAL_FRAMES
            self.mission_ack(peer, mavlink.MAV_MISSION_UNSUPPORTED_FRAME if bad_frame
                             else mavlink.MAV_MISSION_UNSUPPORTED)
            self.upload = None
            return
        up.items.append(msg)
        up.last_item = time.monotonic()
        if len(up.items) < up.count:
            self.request_next()
            return
        self.fence, self.upload = up.items, None
        log.info("fence of %d items stored", len(self.fence))
        self.mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)

    def on_mission_request_list(self, msg) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != FENCE or self.upload is not None:
            self.mission_ack(peer, mavlink.MAV_MISSION_DENIED)
        else:
            self.send(self.mav.mission_count_encode(*peer, len(self.fence), FENCE))

    def on_mission_request_int(self, msg) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.mission_type != FENCE or self.upload is not None:
            self.mission_ack(peer, mavlink.MAV_MISSION_DENIED)
        elif msg.seq >= len(self.fence):
            self.mission_ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
        else:
            item = self.fence[msg.seq]
            self.send(self.mav.mission_item_int_encode(
                *peer, msg.seq, mavlink.MAV_FRAME_GLOBAL, item.command, 0, 0, item.param1, 0, 0, 0,
                item.x, item.y, 0, FENCE))

    def on_mission_clear_all(self, msg) -> None:
        if msg.mission_type == FENCE:
            self.fence = []
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        self.mission_ack(peer, mavlink.MAV_MISSION_ACCEPTED)

    def service_upload(self) -> None:
        up, now = self.upload, time.monotonic()
        if up is None:
            return
        if now - up.last_item > _UPLOAD_TIMEOUT_S:
            self.upload = None
            self.text(mavlink.MAV_SEVERITY_WARNING, "Fence upload timeout")
            self.mission_ack(up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED)
        elif now - up.last_request > self.config.mission_retry_s:
            self.request_next()

    def fence_area(self) -> BaseGeometry:
        """Inside every inclusion polygon and outside every exclusion polygon."""
        if self._fence_area is not None and self._fence_area[0] == id(self.fence):
            return self._fence_area[1]
        area: BaseGeometry | None = None
        holes: list[BaseGeometry] = []
        i = 0
        while i < len(self.fence):
            ring = self.fence[i:i + max(1, int(self.fence[i].param1))]
            i += len(ring)
            if ring[0].command not in (mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                       mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
                continue
            xs, ys = self.frame.to_local([v.y / 1e7 for v in ring], [v.x / 1e7 for v in ring])
            polygon = Polygon(zip(xs, ys, strict=True)) if len(ring) >= 3 else Polygon()
            if ring[0].command == mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION:
                area = polygon if area is None else area.intersection(polygon)
            else:
                holes.append(polygon)
        area = (area if area is not None else Polygon([(-1e9, -1e9), (1e9, -1e9), (1e9, 1e9),
                                                      (-1e9, 1e9)]))
        for hole in holes:
            area = area.difference(hole)
        self._fence_area = (id(self.fence), area)
        return area

    def inside_fence(self, x: float, y: float) -> bool:
        return self.fence_area().contains(Point(x, y))

    def avoidance_stop(self, tx: float, ty: float) -> tuple[float, float]:
        """Where Rover's avoidance (AVOID_ENABLE) stops a boat driven toward ``(tx, ty)``:
        FENCE_MARGIN inside the fence on the way there, or the target itself."""
        if (self.profile.name != "usv" or not self.params.get("AVOID_ENABLE")
                or not self.fence_active()):
            return tx, ty
        inner = self.fence_area().buffer(-self.params["FENCE_MARGIN"])
        here = Point(self.x_m, self.y_m)
        if inner.covers(Point(tx, ty)):
            return tx, ty
        if not inner.covers(here):
            return self.x_m, self.y_m  # within the margin already: no further out
        way = LineString([(self.x_m, self.y_m), (tx, ty)]).intersection(inner)
        parts = getattr(way, "geoms", [way])
        for part in parts:
            if part.distance(here) < 1e-6 and isinstance(part, LineString):
                ends = [Point(c) for c in part.coords]
                far = max(ends, key=lambda p: p.distance(here))
                return far.x, far.y
        return self.x_m, self.y_m

    # physics and telemetry

    def fence_active(self) -> bool:
        return self.fence_enabled and bool(self.fence)

    def driving(self) -> bool:
        return (self.armed and self.target is not None and not self.reached
                and self.mode in (self.profile.guided, self._rtl_mode()))

    def radius_m(self) -> float:
        if self.profile.name == "auv":
            return self.params["WPNAV_RADIUS"] / 100
        return self.params["WP_RADIUS"]

    def step(self, dt_s: float) -> None:
        """Advance ``dt_s`` wall seconds (``speedup`` times as much simulated time)."""
        if self.booting:
            if self.sim_s() >= self.config.boot_s:
                self.finish_boot()
            return
        dt = dt_s * self.config.speedup
        drift = (self.wind[0] + self.current[0], self.wind[1] + self.current[1])
        want = drift
        if self.driving():
            assert self.target is not None
            tx, ty, tdepth = self.target
            sx, sy = self.avoidance_stop(tx, ty) if self.mode == self.profile.guided else (tx, ty)
            dx, dy = tx - self.x_m, ty - self.y_m
            dist = math.hypot(dx, dy)
            short = math.hypot(sx - self.x_m, sy - self.y_m)
            if (sx, sy) != (tx, ty):  # avoidance: slows to stop short of the fence
                want = (0.0, 0.0) if short < 1e-6 else self._driven_velocity(
                    (sx - self.x_m) / short, (sy - self.y_m) / short, drift,
                    min(self.config.speed_m_s, short / max(self.config.response_s, 0.1)))
            elif dist <= self.radius_m():
                self.reached = True  # Rover: reached, stop driving, report the loiter point
                lon, lat = self.frame.to_wgs84(self.x_m, self.y_m)
                self.target_e7 = (round(lat * 1e7), round(lon * 1e7))
                log.info("reached the target within %.1f m: undriven", self.radius_m())
            else:
                want = self._driven_velocity(dx / dist, dy / dist, drift)
                self.heading_rad = math.atan2(dx, dy)
            dz = tdepth - self.depth_m
            self.depth_m += math.copysign(min(abs(dz), self.config.vertical_speed_m_s * dt), dz)
        gain = 1.0 - math.exp(-dt / self.config.response_s) if self.config.response_s > 0 else 1.0
        self.vx += (want[0] - self.vx) * gain
        self.vy += (want[1] - self.vy) * gain
        x0, y0 = self.x_m, self.y_m
        self.x_m += self.vx * dt
        self.y_m += self.vy * dt
        if self.payload is not None:
            self.payload.sense(x0, y0, self.x_m, self.y_m)
            if self.payload.trn is not None:
                self.payload.trn.tick(self.x_m, self.y_m, self.depth_m)
        self.nav.step(self.sim_s())
        self.check_fence()
        self.check_gcs_failsafe()

    def _driven_velocity(self, ux: float, uy: float, drift: tuple[float, float],
                         speed: float | None = None) -> tuple[float, float]:
        """Over ground: cruise speed (or ``speed``) toward the target, the autopilot cancelling
        the drift as far as the hull can (at most ``--max-water-speed-m-s`` through the water)."""
        speed = self.config.speed_m_s if speed is None else speed
        tx, ty = ux * speed - drift[0], uy * speed - drift[1]
        thrust, limit = math.hypot(tx, ty), self.config.max_water_speed_m_s or 2 * speed
        if thrust > limit:
            tx, ty = tx * limit / thrust, ty * limit / thrust
        return drift[0] + tx, drift[1] + ty

    def check_fence(self) -> None:
        """Breaches count only while armed, as in ArduPilot."""
        if not self.fence_active() or not self.armed:
            self.breached = False
            return
        inside = self.inside_fence(self.x_m, self.y_m)
        if inside or self.breached:
            self.breached = not inside
            return
        self.breached = True
        self.breach_count += 1
        action = int(self.params["FENCE_ACTION"])
        log.info("fence breach %d (FENCE_ACTION %d)", self.breach_count, action)
        if action in (1, 2) and self.profile.fence_acts:  # no text, no CRITICAL: as Rover does
            self.change_mode(self._rtl_mode() if action == 1 else self._hold_mode(), "fence breach")

    def check_gcs_failsafe(self) -> None:
        enabled = int(self.params["FS_GCS_ENABLE"])
        if (not enabled or self.gcs_failsafe or self.last_gcs_s is None or not self.armed
                or self.sim_s() - self.last_gcs_s <= self.params["FS_GCS_TIMEOUT"]):
            return
        self.gcs_failsafe = True
        self.text(mavlink.MAV_SEVERITY_CRITICAL, "GCS Failsafe")
        if self.profile.name == "auv":
            if enabled == 2:
                self.armed = False
                log.info("GCS failsafe: disarmed")
            elif enabled >= 3:
                self.change_mode(self._hold_mode() if enabled == 3 else self._rtl_mode(),
                                 "GCS failsafe")
        else:
            self.change_mode(self._hold_mode(), "GCS failsafe")

    def telemetry(self) -> None:
        now = self.wall_s()
        if now >= self.next_send["HEARTBEAT"]:
            self.next_send["HEARTBEAT"] = now + 1.0 / self.config.heartbeat_hz
            if self.heartbeat_on:
                self.send(self.heartbeat())
        for name in _STREAMS:
            if now >= self.next_send[name]:
                self.next_send[name] = now + self.intervals[name]
                msg = getattr(self, name.lower())()
                if msg is not None:
                    self.send(msg)

    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == self.profile.guided:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        hold = self.profile.name == "usv" and self.mode == self._hold_mode()
        state = (mavlink.MAV_STATE_BOOT if self.booting else
                 mavlink.MAV_STATE_CRITICAL if self.gcs_failsafe else
                 mavlink.MAV_STATE_ACTIVE if self.armed and not hold else mavlink.MAV_STATE_STANDBY)
        return self.mav.heartbeat_encode(
            self.profile.mav_types[0], mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, state)

    def _lat_lon_e7(self) -> tuple[int, int]:
        if not self.ekf_ready():
            return 0, 0  # no position before the EKF has an origin
        lon, lat = self.frame.to_wgs84(self.x_m, self.y_m)
        return round(lat * 1e7), round(lon * 1e7)

    def _boot_ms(self) -> int:
        return int(self.sim_s() * 1000) % 2**32

    def system_time(self):
        return self.mav.system_time_encode(int(time.time() * 1e6), self._boot_ms())

    def global_position_int(self):
        lat, lon = self._lat_lon_e7()
        hdg = round(math.degrees(self.heading_rad) % 360 * 100)
        return self.mav.global_position_int_encode(
            self._boot_ms(), lat, lon, round(-self.depth_m * 1000),
            round(-self.depth_m * 1000), round(self.vy * 100), round(self.vx * 100), 0, hdg)

    def gps_raw_int(self):
        lat, lon = self._lat_lon_e7()
        return self.mav.gps_raw_int_encode(
            int(self.sim_s() * 1e6), 3 if self.nav.fix(self.sim_s()) else 1, lat, lon, 0, 120, 200,
            round(math.hypot(self.vx, self.vy) * 100), 0, 12, 0,
            round(self.nav.h_acc_m(self.config.h_acc_m) * 1000))

    def ekf_status_report(self):
        flags = _EKF_GOOD if self.ekf_ready() else _EKF_CONVERGING
        return self.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.0)

    def sys_status(self):
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
                   | mavlink.MAV_SYS_STATUS_AHRS)
        health = sensors & ~self.unhealthy
        return self.mav.sys_status_encode(sensors, sensors, health, 0, 12000, -1, -1, 0, 0, 0,
                                          0, 0, 0)

    def fence_status(self):
        if not self.fence_enabled or self.booting:
            return None  # ArduPilot sends FENCE_STATUS only while the fence is enabled
        return self.mav.fence_status_encode(
            int(self.breached), self.breach_count,
            mavlink.FENCE_BREACH_BOUNDARY if self.breach_count else mavlink.FENCE_BREACH_NONE,
            0)

    def position_target_global_int(self):
        if not self.profile.echoes_target or self.mode != self.profile.guided or self.booting:
            return None  # ArduSub sends none; Rover only with a desired location
        lat, lon = self.target_e7 if self.target else self._lat_lon_e7()
        return self.mav.position_target_global_int_encode(
            self._boot_ms(), mavlink.MAV_FRAME_GLOBAL, 0xFFF8, lat, lon, 0,
            0, 0, 0, 0, 0, 0, 0, 0)

    # control channel

    def control(self, line: str) -> bool:
        """Run one control command; False to quit. Answers on stdout."""
        words = line.split()
        if not words:
            return True
        verb, rest = words[0], words[1:]
        try:
            if verb == "quit":
                return False
            self._control(verb, rest)
        except (ValueError, IndexError, KeyError) as exc:
            print(f"ERR {line}: {exc}", flush=True)
        else:
            print(f"OK {line}", flush=True)
        return True

    def _control(self, verb: str, rest: list[str]) -> None:
        on = rest[0] in ("on", "ok") if rest else True
        if verb == "mode":
            self.change_mode(self.profile.mode_number(rest[0]), "operator")  # no checks
        elif verb in ("arm", "disarm"):
            self.armed = verb == "arm"
        elif verb == "heartbeat":
            self.heartbeat_on = on
        elif verb == "link":
            self.link_on = on
        elif verb == "ekf":
            self.ekf_lost = not on
        elif verb == "garbage":
            self.garbage(int(rest[0]) if rest else 64)
        elif verb == "sensor":  # sensor NAME ok|bad: its health in SYS_STATUS
            bit = enum_value("MAV_SYS_STATUS_SENSOR", rest[0].upper())
            self.unhealthy = self.unhealthy & ~bit if rest[1] == "ok" else self.unhealthy | bit
        elif verb in ("deny", "allow"):
            (self.denied.add if verb == "deny" else self.denied.discard)(self._command_id(rest[0]))
        elif verb in ("drop-out", "drop-in"):
            counter = self.drop_out if verb == "drop-out" else self.drop_in
            counter[rest[0]] += int(rest[1]) if len(rest) > 1 else 1
        elif verb == "fence-nack":
            off = rest[0] == "off"
            self.fence_nack = None if off else enum_value("MAV_MISSION_RESULT", rest[0])
        elif verb == "reboot":
            if rest not in ([], ["quiet"]):
                raise ValueError(f"reboot takes 'quiet' or nothing, not {' '.join(rest)!r}")
            for _ in range(2):
                # The new boot starts its sequence at 0: after a last packet of 255 that reads
                # as the old count going on, after 0 as a duplicate (the 2-in-256 case the
                # adapter cannot tell by the sequence, documented there). A heartbeat or two
                # first, so that a commanded reboot always shows as one (tests rely on it).
                if self.mav.seq not in (0, 1):
                    break
                self.send(self.heartbeat())
            self.boot(quiet=bool(rest))
        elif verb == "param":
            if rest[0] not in self.params:
                raise KeyError(f"no parameter {rest[0]!r}")
            self.set_param(rest[0], float(rest[1]))
        elif verb == "drift":
            self.wind = (float(rest[0]), float(rest[1]))
        elif verb == "trn":
            if self.payload is None or self.payload.trn is None:
                raise ValueError("no TRN estimator: start with --zenoh-connect and --trn-hz")
            self.payload.trn.on = on
        else:
            raise ValueError(f"unknown command {verb!r}")

    @staticmethod
    def _command_id(name: str) -> int:
        return enum_value("MAV_CMD", name.upper())

    def garbage(self, nbytes: int) -> None:
        noise = bytes(self.rng.choice(range(0, 0xFD)) for _ in range(nbytes))  # no frame starts
        frame = bytearray(self.heartbeat().pack(self.mav))
        frame[-1] ^= 0xFF  # a MAVLink frame with a bad checksum
        log.info("fault: sending %d bytes of garbage", len(noise) + len(frame))
        if self.link_on:
            self.link.send(noise + bytes(frame))

    # main loop

    def run(self, stopping) -> None:
        stdin = sys.stdin.fileno() if self.config.control else None
        buffer = b""
        started = self.link.endpoint.kind != "tcpin"
        last = time.monotonic()
        while not stopping():
            data = self.link.recv(0.01)
            if not started and self.link.connected:
                started = True  # SITL starts once its client is there
                self.start = time.monotonic()
                self.boot(first=True)
                log.info("client connected: simulation starts")
            if data:
                self.receive(data)
            if stdin is not None and select.select([stdin], [], [], 0)[0]:
                chunk = os.read(stdin, 4096)
                if not chunk:
                    stdin = None  # EOF: no more control
                buffer += chunk
                *lines, buffer = buffer.split(b"\n")
                for line in lines:
                    if not self.control(line.decode(errors="replace").strip()):
                        return
            now = time.monotonic()
            if not started:
                last = now
                continue
            while self.schedule and self.schedule[0][0] <= self.wall_s():
                _, cmd = self.schedule.pop(0)
                if not self.control(cmd):
                    return
            self.step(now - last)
            last = now
            self.service_upload()
            self.telemetry()

    def close(self) -> None:
        if self.payload is not None:
            self.payload.close()
        self.link.close()


class Navigation:
    """Where the EKF's absolute position comes from (the module docstring, "Position"): the
    GPS receiver, or GPS_INPUT with GPS1_TYPE 14; dead reckoning for a while without either."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.last_aided_s: float | None = None
        """Simulated time of the latest position the EKF fused."""
        self.input_s: float | None = None
        self.input_accuracy_m = 0.0
        self.inputs = 0

    def _param(self, name: str) -> int:
        return int(self.sim.params[name])

    def fix(self, now_s: float) -> bool:
        """Whether the GPS (receiver or GPS_INPUT) has a fix now."""
        if self._param("GPS1_TYPE") == GPS_TYPE_MAVLINK:
            return self.input_s is not None and now_s - self.input_s <= GPS_TIMEOUT_S
        return self.sim.profile.name != "auv" or self.sim.depth_m <= self.sim.config.gps_max_depth_m

    def aided(self, now_s: float) -> bool:
        return self._param("EK3_SRC1_POSXY") == 3 and self.fix(now_s)

    def step(self, now_s: float) -> None:
        if self.aided(now_s):
            self.last_aided_s = now_s

    def has_position(self, now_s: float) -> bool:
        return self.aided(now_s) or (self.last_aided_s is not None and
                                     now_s - self.last_aided_s <= self.sim.config.dead_reckoning_s)

    def gps_input(self, msg, now_s: float) -> None:
        if self._param("GPS1_TYPE") != GPS_TYPE_MAVLINK or msg.fix_type < 3:
            return  # ArduPilot's MAVLink GPS driver runs only with GPS1_TYPE 14
        self.input_s, self.input_accuracy_m = now_s, float(msg.horiz_accuracy)
        self.inputs += 1
        if self.inputs == 1:
            log.info("GPS_INPUT: first fix (%.1f m)", msg.horiz_accuracy)
        self.step(now_s)

    def h_acc_m(self, receiver_m: float) -> float:
        if self._param("GPS1_TYPE") == GPS_TYPE_MAVLINK:
            return self.input_accuracy_m
        return receiver_m


class TrnEstimator:
    """The vehicle's TRN process: its true position (plus seeded noise) on ``keys.robot_trn``
    every ``1 / --trn-hz`` wall seconds, as an estimator on the companion computer would."""

    def __init__(self, config: VehicleConfig, session, key: str,
                 origin: tuple[float, float]) -> None:
        self.period_s = 1.0 / config.trn_hz
        self.accuracy_m, self.noise_m = config.trn_accuracy_m, config.trn_noise_m
        self.origin = origin
        self.rng = random.Random(config.seed + 1)
        self.on = True
        self.next_s = 0.0
        self.key = key
        self.session = session

    def tick(self, x_m: float, y_m: float, depth_m: float) -> None:
        now = time.monotonic()
        if not self.on or now < self.next_s:
            return
        self.next_s = now + self.period_s
        ox, oy = self.origin
        estimate = {"x_m": x_m + ox + self.rng.gauss(0, self.noise_m),
                    "y_m": y_m + oy + self.rng.gauss(0, self.noise_m), "depth_m": depth_m,
                    "accuracy_m": self.accuracy_m, "time_unix_s": time.time()}
        self.session.put(self.key, json.dumps(estimate))


class Payload:
    """The vehicle's target sensor and its payload process: publishes each target that comes
    within ``--sensor-range-m`` of the track on ``keys.robot_detections``, once (and repeats
    it, as ``robot-payload`` does)."""

    def __init__(self, config: VehicleConfig) -> None:
        import zenoh  # only a vehicle with a payload needs Zenoh

        from adapters.payload_bridge import DetectionPublisher
        from protocol.keys import robot_detections, robot_trn
        from runtime.settings import zenoh_config

        mission, robot_id = config.mission, config.robot_id
        if not (mission and robot_id):
            raise ValueError("--zenoh-connect needs --mission and --robot-id")
        # the targets are in mission-local metres; the track is relative to the start point
        self.origin = config.mission_origin
        self.sensor = RangeSensor(config.target, config.sensor_range_m)
        self.session = zenoh.open(zenoh_config("client", [], list(config.zenoh_connect), None))
        self.publisher = DetectionPublisher(self.session, robot_detections(mission, robot_id))
        self.trn = (TrnEstimator(config, self.session, robot_trn(mission, robot_id), self.origin)
                    if config.trn_hz > 0 else None)
        self.sense(0.0, 0.0, 0.0, 0.0)

    def sense(self, x0: float, y0: float, x1: float, y1: float) -> None:
        from protocol.messages import PayloadDetection

        ox, oy = self.origin
        for t in self.sensor.sense(x0 + ox, y0 + oy, x1 + ox, y1 + oy):
            self.publisher.publish(PayloadDetection(target_id=t.target_id, x_m=t.x_m, y_m=t.y_m,
                                                    time_unix_s=time.time()))
        self.publisher.repeat_due()  # best effort: the agent may not listen yet

    def close(self) -> None:
        self.publisher.close()
        self.session.close()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    # an option not given is left out, so that VehicleConfig's defaults are the only ones
    p = argparse.ArgumentParser(prog="python -m sim.mavlink_vehicle",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                argument_default=argparse.SUPPRESS)
    p.add_argument("--listen", required=True,
                   help="udpin:HOST:PORT, tcpin:HOST:PORT or udpout:HOST:PORT")
    p.add_argument("--profile", choices=sorted(PROFILES))
    p.add_argument("--system-id", type=int, help="MAV_SYSID at first boot")
    p.add_argument("--component-id", type=int)
    p.add_argument("--lat", type=float, help="start latitude (deg)")
    p.add_argument("--lon", type=float, help="start longitude (deg)")
    p.add_argument("--speed-m-s", type=float, help="cruise speed (CRUISE_SPEED)")
    p.add_argument("--vertical-speed-m-s", type=float)
    p.add_argument("--response-s", type=float,
                   help="time constant of the speed response (simulated s): overshoot")
    p.add_argument("--max-water-speed-m-s", type=float,
                   help="the hull's top speed through the water (default twice the cruise speed)")
    p.add_argument("--wind", metavar="E,N", help="wind drift, m/s")
    p.add_argument("--current", metavar="E,N", help="current drift, m/s")
    p.add_argument("--speedup", type=float,
                   help="simulated seconds per wall second (SITL --speedup)")
    p.add_argument("--mode", help="mode after boot (default MANUAL, like INITIAL_MODE)")
    p.add_argument("--armed", action="store_true", help="armed after boot")
    p.add_argument("--boot-s", type=float,
                   help="INITIALISING for this long (simulated s)")
    p.add_argument("--heartbeat-hz", type=float, help="ArduPilot sends 1 Hz")
    p.add_argument("--ekf-delay-s", type=float,
                   help="EKF converging for this long after boot (simulated s; SITL ~40)")
    p.add_argument("--h-acc-m", type=float, help="GPS_RAW_INT h_acc")
    p.add_argument("--gps-max-depth-m", type=float,
                   help="ArduSub: the GPS receiver has a fix only this close to the surface")
    p.add_argument("--dead-reckoning-s", type=float,
                   help="the EKF keeps its position this long without GPS (simulated s; a DVL: inf)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="a parameter's value at boot, like a SITL defaults file")
    p.add_argument("--mission-request", choices=["request", "request_int"],
                   help="how to ask for fence items (ArduPilot: MISSION_REQUEST)")
    p.add_argument("--mission-retry-s", type=float)
    p.add_argument("--max-fence-items", type=int)
    p.add_argument("--deny", action="append", metavar="MAV_CMD")
    p.add_argument("--prearm-failure", metavar="TEXT", help="refuse to arm, saying PreArm: TEXT")
    p.add_argument("--drop-out", action="append", metavar="TYPE[:N]")
    p.add_argument("--drop-in", action="append", metavar="TYPE[:N]")
    p.add_argument("--loss", type=float, help="drop this fraction of packets")
    p.add_argument("--fence-nack", metavar="MAV_MISSION_RESULT")
    p.add_argument("--at", action="append", metavar="T:COMMAND",
                   help="run a control command T wall seconds after the start")
    p.add_argument("--no-control", dest="control", action="store_false",
                   help="ignore stdin")
    p.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT",
                   help="payload process: publish detections via this Zenoh router")
    p.add_argument("--mission", help="payload: the mission name (key expression)")
    p.add_argument("--robot-id", help="payload: the robot this vehicle carries")
    p.add_argument("--mission-origin", metavar="X,Y",
                   help="payload: the start point in mission-local metres (default 0,0)")
    p.add_argument("--target", action="append", metavar="ID:X:Y",
                   help="payload: a static target, mission-local metres")
    p.add_argument("--sensor-range-m", type=float)
    p.add_argument("--trn-hz", type=float,
                   help="TRN estimator: publish the true position on keys.robot_trn this often")
    p.add_argument("--trn-accuracy-m", type=float, help="TRN: the accuracy claimed")
    p.add_argument("--trn-noise-m", type=float, help="TRN: one-sigma error added")
    p.add_argument("--seed", type=int)
    p.add_argument("--log-level", default="INFO")
    return p.parse_args(argv)


def vehicle_config(args: argparse.Namespace) -> VehicleConfig:
    """The config of the parsed command line, the options written as text parsed (here only);
    an option not given keeps VehicleConfig's default. ValueError for a malformed one."""
    parsers: dict[str, Callable[[Any], Any]] = {
        "wind": _pair, "current": _pair,
        "mission_origin": lambda text: _pair(text) if text else (0.0, 0.0),
        "param": _params, "drop_out": _counts, "drop_in": _counts, "at": _schedule,
        "target": lambda specs: tuple(map(_target, specs)), "deny": tuple, "zenoh_connect": tuple}
    options = vars(args).copy()
    del options["log_level"]  # the process's, not the vehicle's
    return VehicleConfig(**{name: parsers.get(name, lambda value: value)(value)
                            for name, value in options.items()})


def _pair(text: str) -> tuple[float, float]:
    east, _, north = text.partition(",")
    return float(east), float(north or 0.0)


def _params(specs: list[str]) -> dict[str, float]:
    """``NAME=VALUE`` each; the last value of a name counts."""
    return {name: float(value) for name, _, value in (spec.partition("=") for spec in specs)}


def _counts(specs: list[str]) -> dict[str, int]:
    """``TYPE[:N]`` each (N defaults to 1); a type given twice adds up."""
    counts: Counter[str] = Counter()
    for spec in specs:
        name, _, n = spec.partition(":")
        counts[name] += int(n or 1)
    return dict(counts)


def _schedule(specs: list[str]) -> tuple[tuple[float, str], ...]:
    """``T:COMMAND`` each."""
    return tuple((float(t), command) for t, _, command in (spec.partition(":") for spec in specs))


def _target(spec: str) -> KnownTarget:
    target_id, x, y = spec.split(":")
    return KnownTarget(target_id=target_id, x_m=float(x), y_m=float(y))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        sim = Simulator(vehicle_config(args))
    except (LinkError, ValueError) as exc:
        print(f"mavlink_vehicle: {exc}", file=sys.stderr)
        return 2
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    endpoint = sim.link.endpoint
    print(f"READY {endpoint.kind}:{endpoint.host}:{sim.link.local_port}", flush=True)
    try:
        sim.run(lambda: bool(stop))
    except KeyboardInterrupt:
        pass
    finally:
        sim.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
