"""Power-on and reboot, and the parameters, which are what a reboot keeps: what ArduPilot
resets and what it keeps decides what the adapter must redo after a reboot."""

from __future__ import annotations

import logging
import math
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.mavlink_vehicle.config import VehicleConfig
from sim.mavlink_vehicle.navigation import Navigation
from sim.mavlink_vehicle.state import DEFAULT_INTERVAL_S, STREAMS, VehicleState

log = logging.getLogger(__package__)

_FIRMWARE = "V4.7.0-dev (9c2b1e4f)"
"""The banner's version and git hash, as SITL built from master prints them."""
_BOOT_TEXTS = ("RCOut: PWM:1-16", "ArduPilot Ready", "EKF3 waiting for GPS config data",
               "GPS 1: detected u-blox")
"""What follows the banner while ArduPilot boots."""
_BOOT_CLOCK_STREAMS = ("SYSTEM_TIME", "GLOBAL_POSITION_INT")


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


class Boot(VehicleState):
    """Boot, the boot texts and the parameter protocol."""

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
        intervals = {name: DEFAULT_INTERVAL_S for name in STREAMS}
        if quiet:  # a port whose SRn_ rates leave these out: nothing shows the time since boot
            intervals.update({name: math.inf for name in _BOOT_CLOCK_STREAMS})
        for channel in self.channels:
            channel.seq = 0  # every channel's sequence restarts
            channel.intervals = dict(intervals)
            channel.next_send = {name: 0.0 if intervals.get(name, 0.0) < math.inf else math.inf
                                 for name in STREAMS + ("HEARTBEAT",)}
        self.mav = mavlink.MAVLink(None, srcSystem=int(self.params["MAV_SYSID"]),
                                   srcComponent=self.config.component_id)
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
