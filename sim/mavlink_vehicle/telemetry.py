"""What the vehicle sends unasked, on each channel: HEARTBEAT at ``--heartbeat-hz`` and each
stream at that channel's message interval (wall seconds, to spare the test machine), filled
in as ArduPilot fills them, e.g. no position before the EKF has one."""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.mavlink_vehicle.motion import Motion
from sim.mavlink_vehicle.state import STREAMS

_EKF_GOOD = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
             | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
             | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS)
_EKF_CONVERGING = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_CONST_POS_MODE


class Telemetry(Motion):
    """The heartbeat and one method a stream, named after its message."""

    def telemetry(self) -> None:
        now = self.wall_s()
        for channel in self.channels:
            due = channel.next_send
            if now >= due["HEARTBEAT"]:
                due["HEARTBEAT"] = now + 1.0 / self.config.heartbeat_hz
                if self.heartbeat_on:
                    self.send(self.heartbeat(), channel)
            for name in STREAMS:
                if now >= due[name]:
                    due[name] = now + channel.intervals[name]
                    msg = getattr(self, name.lower())()
                    if msg is not None:
                        self.send(msg, channel)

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
