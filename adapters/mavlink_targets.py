"""GUIDED position targets: a waypoint as SET_POSITION_TARGET_GLOBAL_INT, sent, and on Rover
confirmed from the target it echoes.

ArduPilot does not acknowledge position targets; Rover echoes its target in
POSITION_TARGET_GLOBAL_INT (its loiter point once inside WP_RADIUS), which a blocking send
waits for and a later look follows up (ArduSub sends none). A target that does not show within
``command_timeout_s`` is sent again, up to ``retries`` times; after that the vehicle is taken to
have refused it. GUIDED entry drops ArduPilot's target, so the waypoint in hand goes again when
the vehicle is back in GUIDED.

One class (:class:`Targets`) holds the waypoint in hand and why the vehicle refused it: both
outlive a call, and the adapter asks about them on every ``status()``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.base import AdapterError, Waypoint
from adapters.mavlink_session import ReplyTimeout
from adapters.mavlink_state import Vehicle
from protocol.geo import LocalFrame

log = logging.getLogger(__name__)

_POSITION_ONLY = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
_LOITER_SLACK_M = 0.5
"""Inside WP_RADIUS Rover reports its loiter point: it counts as the target within this much."""
_WAIT_SLICE_S = 0.1
"""A blocking wait of ``goto()`` looks at the stop event and the reader this often."""


@dataclass
class Target:
    """The waypoint in hand, as sent, and what the vehicle made of it."""

    waypoint: Waypoint
    msg: mavlink.MAVLink_set_position_target_global_int_message
    lat_e7: int
    lon_e7: int
    first_sent: float = 0.0
    last_sent: float = 0.0
    tries: int = 0
    confirmed: bool = False


class Targets:
    """The waypoint in hand for one vehicle, and what the vehicle made of it.

    :param confirm: whether to look for the vehicle's echo of each target (Rover's).
    """

    def __init__(self, vehicle: Vehicle, frame: LocalFrame, *, confirm: bool) -> None:
        self.vehicle = vehicle
        self.config = vehicle.config
        self.frame = frame
        self.confirm = confirm
        self.stop = threading.Event()  # the agent's, from start()
        self.radius_m: float | None = None  # WP_RADIUS as read at start
        self.target: Target | None = None
        self.refused = ""  # why the vehicle did not take the waypoint in hand
        self._t0 = time.monotonic()

    def aim(self, waypoint: Waypoint) -> Target:
        """Make ``waypoint`` the one in hand, not yet sent."""
        self.target = target = self.encode(waypoint)
        self.refused = ""
        return target

    def deliver(self, target: Target) -> None:
        """Send ``target`` and, on Rover, wait until the vehicle shows it."""
        self.send(target)
        try:
            self.follow_up(target, block=True)
        except AdapterError as exc:
            self.refused = str(exc)
            raise

    def keep_up(self, *, resumed: bool) -> None:
        """While commandable: send the waypoint in hand again once the vehicle is back in
        GUIDED (``resumed``), and follow it up without blocking."""
        target = self.target
        if target is None or self.refused:
            return
        if resumed:  # GUIDED entry drops ArduPilot's target: give it the waypoint again
            log.info("%s: resending the waypoint (%.1f, %.1f)", self.vehicle.name,
                     target.waypoint.x_m, target.waypoint.y_m)
            target.tries, target.first_sent, target.confirmed = 0, 0.0, False
            self.send(target)
        try:
            self.follow_up(target, block=False)
        except AdapterError as exc:
            self.refused = str(exc)
            log.error("%s: holding until an operator intervenes", exc)

    def encode(self, waypoint: Waypoint) -> Target:
        session = self.vehicle.require_session()
        lon, lat = self.frame.to_wgs84(waypoint.x_m, waypoint.y_m)
        lat_e7, lon_e7 = round(lat * 1e7), round(lon * 1e7)
        depth_m = 0.0
        if self.vehicle.profile.name == "auv":
            depth_m = waypoint.depth_m if waypoint.depth_m > 0 else self.config.depth_m
        msg = session.mav.set_position_target_global_int_encode(
            0, *session.target, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _POSITION_ONLY,
            lat_e7, lon_e7, -depth_m, 0, 0, 0, 0, 0, 0, 0, 0)
        return Target(waypoint, msg, lat_e7, lon_e7)

    def send(self, target: Target) -> None:
        now = time.monotonic()
        target.msg.time_boot_ms = int((now - self._t0) * 1000) % 2**32
        target.first_sent = target.first_sent or now
        target.last_sent = now
        target.tries += 1
        self.vehicle.require_session().send(target.msg)

    def follow_up(self, target: Target, *, block: bool) -> None:
        """Rover only: look for the target in POSITION_TARGET_GLOBAL_INT, resend it when it does
        not show within ``command_timeout_s``; raise AdapterError after ``retries`` resends."""
        if not self.confirm or target.confirmed or target.tries == 0:
            return
        session, timeout_s = self.vehicle.require_session(), self.config.command_timeout_s
        while True:
            wait_s = max(0.0, target.last_sent + timeout_s - time.monotonic()) if block else 0.0
            if self._echo_within(target, wait_s):
                target.confirmed = True
                return
            if self.stop.is_set() or not session.alive:
                return  # stopping, or blind: status() says so
            if time.monotonic() - target.last_sent < timeout_s:
                return  # not due yet (only when not blocking)
            wp = target.waypoint
            if target.tries > self.config.retries:
                said = session.recent_text(target.first_sent)
                raise AdapterError(
                    f"{self.vehicle.name} did not take the waypoint ({wp.x_m:.1f}, {wp.y_m:.1f}): its "
                    f"POSITION_TARGET_GLOBAL_INT never showed it after {target.tries} tries"
                    + (f" (vehicle says: {said})" if said else ""))
            log.warning("%s has not taken the waypoint (%.1f, %.1f) within %.1f s (try %d of %d)",
                        self.vehicle.name, wp.x_m, wp.y_m, timeout_s, target.tries,
                        self.config.retries + 1)
            self.send(target)
            if not block:
                return

    def _echo_within(self, target: Target, wait_s: float) -> bool:
        """Whether POSITION_TARGET_GLOBAL_INT shows ``target`` within ``wait_s``; waits in
        short slices, so that the agent's stop event and a dead reader end the wait."""
        session, deadline = self.vehicle.require_session(), time.monotonic() + wait_s
        while True:
            try:
                session.wait_for({"POSITION_TARGET_GLOBAL_INT"}, target.first_sent,
                                 max(0.0, min(_WAIT_SLICE_S, deadline - time.monotonic())),
                                 lambda m: self._shows(m, target))
                return True
            except ReplyTimeout:
                if time.monotonic() >= deadline or self.stop.is_set() or not session.alive:
                    return False

    def _shows(self, echo: mavlink.MAVLink_message, target: Target) -> bool:
        """Whether POSITION_TARGET_GLOBAL_INT shows ``target``: the same point, or, once Rover
        counts it reached inside WP_RADIUS, its loiter point near it."""
        if abs(echo.lat_int - target.lat_e7) <= 1 and abs(echo.lon_int - target.lon_e7) <= 1:
            return True
        radius_m = self.radius_m
        if radius_m is None or (echo.lat_int == 0 and echo.lon_int == 0):
            return False
        x_m, y_m = self.frame.to_local(echo.lon_int / 1e7, echo.lat_int / 1e7)
        wp = target.waypoint
        return math.hypot(float(x_m) - wp.x_m, float(y_m) - wp.y_m) <= radius_m + _LOITER_SLACK_M
