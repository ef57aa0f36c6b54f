"""What a GCS asks of the vehicle, answered as ArduPilot answers: COMMAND_LONG and SET_MODE
with COMMAND_ACK, arming with its PreArm refusals, message rates, GUIDED position targets
(never acknowledged), and GPS_INPUT from a companion computer."""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.mavlink_session import message_id
from sim.mavlink_vehicle.mission_protocol import GLOBAL_FRAMES
from sim.mavlink_vehicle.motion import Motion
from sim.mavlink_vehicle.state import DEFAULT_INTERVAL_S, STREAMS

log = logging.getLogger(__package__)

_POS_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE


class Commands(Motion):
    """The GCS's commands; a mode change or an arming goes through :class:`Motion`'s rules."""

    def ack(self, msg, command: int, result: int) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                              msg.get_srcComponent()))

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
        names = {message_id(n): n for n in STREAMS}
        if msg_id not in names:
            return mavlink.MAV_RESULT_FAILED
        name = names[msg_id]
        channel = self.replying  # ArduPilot's rates are per channel: the asker's
        assert channel is not None
        channel.intervals[name] = (DEFAULT_INTERVAL_S if interval_us == 0 else
                                   math.inf if interval_us < 0 else interval_us / 1e6)
        channel.next_send[name] = self.wall_s()  # the new rate starts now
        return mavlink.MAV_RESULT_ACCEPTED

    def on_set_position_target_global_int(self, msg) -> None:
        if self.mode != self.profile.guided or not self.ekf_ready():
            log.info("ignored a position target: mode %s, EKF ready %s",
                     self.profile.mode_name(self.mode), self.ekf_ready())
            return
        if msg.coordinate_frame not in GLOBAL_FRAMES or msg.type_mask & _POS_IGNORE:
            return
        x, y = self.frame.to_local(msg.lon_int / 1e7, msg.lat_int / 1e7)
        # Rover takes targets outside the fence too: only a breach triggers FENCE_ACTION
        depth = max(0.0, -msg.alt) if self.profile.name == "auv" else 0.0
        self.target, self.reached = (float(x), float(y), depth), False
        self.target_e7 = (msg.lat_int, msg.lon_int)

    def on_gps_input(self, msg) -> None:
        self.nav.gps_input(msg, self.sim_s())
