"""One ArduPilot vehicle as its latest messages show it, and the commands whose effect its
HEARTBEAT must show (arming, mode changes).

:class:`Vehicle` owns the adapter's :class:`Session` and is what the start steps
(:mod:`adapters.mavlink_start`), the supervision (:mod:`adapters.mavlink_supervision`), the
position targets (:mod:`adapters.mavlink_targets`) and the fixes (:mod:`adapters.mavlink_position`)
share: each asks it rather than the session, so that "is it armed", "which mode" and "does the
EKF have a position" mean the same everywhere.
"""

from __future__ import annotations

import logging
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.base import AdapterError
from adapters.mavlink_config import MavlinkConfig
from adapters.mavlink_session import Profile, ReplyTimeout, Session

log = logging.getLogger(__name__)

FENCE_STATUS_WAIT_S = 2.0
"""At start, how long to wait for the first FENCE_STATUS of an enabled fence (wall seconds)."""


def ekf_position_ok(flags: int, armed: bool) -> bool:
    """ArduPilot's own test: a predicted absolute position will do while disarmed; once armed
    it wants an absolute position and no constant-position mode."""
    if armed:
        return bool(flags & mavlink.EKF_POS_HORIZ_ABS) and not flags & mavlink.EKF_CONST_POS_MODE
    return bool(flags & (mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_PRED_POS_HORIZ_ABS))


class Vehicle:
    """The vehicle behind one session: None until the adapter starts and after it closes."""

    def __init__(self, config: MavlinkConfig, profile: Profile) -> None:
        self.config = config
        self.profile = profile
        self.session: Session | None = None

    @property
    def name(self) -> str:
        return f"vehicle {self.config.target_system}"

    def require_session(self) -> Session:
        if self.session is None:
            raise AdapterError("the MAVLink adapter is not started")
        return self.session

    def set_mode(self, mode: int) -> None:
        name = self.profile.mode_name(mode)
        self.command_seen(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                          mode, what=f"MAV_CMD_DO_SET_MODE {name}",
                          seen=lambda hb: hb.custom_mode == mode, shows=f"mode {name}")
        log.info("%s switched to %s", self.name, name)

    def command_seen(self, command: int, *params: float, what: str, seen, shows: str) -> None:
        """A command whose effect the next HEARTBEATs must show."""
        since = time.monotonic()
        self.command(command, *params, what=what)
        try:
            self.require_session().wait_for({"HEARTBEAT"}, since,
                                            self.config.heartbeat_timeout_s, seen)
        except ReplyTimeout:
            raise AdapterError(f"{self.name} accepted {what} but its HEARTBEAT does not show "
                               f"{shows} within {self.config.heartbeat_timeout_s:.1f} s") from None

    def command(self, command: int, *params: float, what: str) -> None:
        self.require_session().command(command, *params, what=what,
                                       timeout_s=self.config.command_timeout_s,
                                       retries=self.config.retries)

    # what its latest messages show

    def heartbeat(self):
        return self.require_session().latest("HEARTBEAT")

    def heartbeat_age(self) -> float:
        hb = self.heartbeat()
        return time.monotonic() - hb[0] if hb else float("inf")

    def is_mode(self, name: str) -> bool:
        try:
            self.profile.mode_number(name)
        except ValueError:
            return False
        return True

    def mode(self) -> int:
        hb = self.heartbeat()
        return hb[1].custom_mode if hb else -1

    def armed(self) -> bool:
        hb = self.heartbeat()
        return hb is not None and self.armed_flag(hb[1])

    @staticmethod
    def armed_flag(hb) -> bool:
        return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def ekf_ok(self) -> bool:
        report = self.require_session().latest("EKF_STATUS_REPORT")
        return report is not None and ekf_position_ok(report[1].flags, self.armed())

    def booting(self) -> bool:
        hb = self.heartbeat()
        return hb is None or hb[1].system_status == mavlink.MAV_STATE_BOOT or (
            self.profile.name == "usv" and hb[1].custom_mode == mavlink.ROVER_MODE_INITIALIZING)

    def fence_status(self):
        """The latest FENCE_STATUS (sent while the fence is enabled), or None."""
        latest = self.require_session().latest("FENCE_STATUS")
        return latest[1] if latest is not None else None
