"""TRN all the way to the autopilot: each terrain-referenced estimate forwarded as GPS_INPUT.

An AUV's autopilot without GPS below the surface has no absolute position, so ArduSub takes
no GUIDED target. With ``position_source = "trn"`` and ``trn_to_autopilot = true`` the adapter
sends it every TRN estimate as it arrives, as a GPS would: GPS_INPUT (MAVLink GPS, the way
underwater positioning systems feed ArduSub) with the estimate's position, its one-sigma
accuracy (``horiz_accuracy``) and the time it was valid (``time_usec`` and GPS week time).
GPS_INPUT rather than VISION_POSITION_ESTIMATE or GLOBAL_VISION_POSITION_ESTIMATE: the estimate
is already absolute (WGS84 through the mission's frame), ArduPilot sets its EKF origin from
it as from any GPS (no SET_GPS_GLOBAL_ORIGIN), and it carries an accuracy the EKF weighs.
No velocity goes with it, so the EKF must not take velocity from this GPS.

What the vehicle needs, checked at start (:data:`NEEDED`): ``GPS1_TYPE = 14`` (MAVLink;
``GPS_TYPE`` in older firmware), ``EK3_SRC1_POSXY = 3`` (GPS), ``EK3_SRC1_VELXY = 0`` and
``EK3_SRC1_VELZ = 0`` (none). An estimate older than ``max_age_s`` (the vehicle's seconds)
when it arrives is not forwarded: the autopilot would take a stale position for a current one.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.mavlink_session import Session
from adapters.trn import TrnEstimate, vehicle_age_s
from protocol.geo import LocalFrame

log = logging.getLogger(__name__)

GPS_EPOCH_UNIX_S = 315964800
"""1980-01-06T00:00:00Z, the start of GPS week 0, in UNIX seconds."""
GPS_LEAP_S = 18
"""GPS time runs ahead of UTC by this many seconds (since 2017-01-01)."""
SATELLITES = 10
"""Claimed with every fix: ArduPilot's GPS checks count satellites, which a TRN has none of."""
_IGNORE = (mavlink.GPS_INPUT_IGNORE_FLAG_HDOP | mavlink.GPS_INPUT_IGNORE_FLAG_VDOP
           | mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
           | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
           | mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY)


@dataclass(frozen=True)
class Needed:
    value: int
    meaning: str
    older_name: str | None = None


NEEDED = {
    "GPS1_TYPE": Needed(14, "MAVLink: GPS_INPUT is the vehicle's GPS", older_name="GPS_TYPE"),
    "EK3_SRC1_POSXY": Needed(3, "horizontal position from that GPS"),
    "EK3_SRC1_VELXY": Needed(0, "no horizontal velocity from it: GPS_INPUT carries none"),
    "EK3_SRC1_VELZ": Needed(0, "no vertical velocity from it"),
}
"""The parameters an ArduPilot vehicle needs to navigate on GPS_INPUT alone."""


def gps_week_time(unix_s: float) -> tuple[int, int]:
    """(GPS week, milliseconds into it) of a UNIX time."""
    gps_ms = round((unix_s - GPS_EPOCH_UNIX_S + GPS_LEAP_S) * 1000)
    week, ms = divmod(gps_ms, 7 * 24 * 3600 * 1000)
    return int(week), int(ms)


def check_params(get_param: Callable[[str], float | None], name: str) -> list[str]:
    """Say which parameters the vehicle needs and what it has (one INFO line when all match);
    return a warning per mismatch, which the caller logs."""
    have: dict[str, float | None] = {}
    for param, need in NEEDED.items():
        value = get_param(param)
        if value is None and need.older_name:
            value = get_param(need.older_name)
        have[param] = value
    wrong = [p for p, v in have.items() if v is None or int(v) != NEEDED[p].value]
    needs = ", ".join(f"{p} = {n.value}" for p, n in NEEDED.items())
    has = ", ".join(f"{p} = {'?' if v is None else f'{v:g}'}" for p, v in have.items())
    if not wrong:
        log.info("%s takes the TRN estimates as GPS_INPUT: it has %s", name, has)
        return []
    return [f"{name} needs {needs} to navigate on the TRN estimates forwarded as GPS_INPUT, "
            f"but has {has}: set " + ", ".join(
                f"{p} = {NEEDED[p].value} ({NEEDED[p].meaning})" for p in wrong)]


class ExternalNav:
    """Sends each TRN estimate to the autopilot as GPS_INPUT (see the module docstring)."""

    def __init__(self, session: Session, frame: LocalFrame, *, max_age_s: float,
                 speedup: float = 1.0, wall: Callable[[], float] = time.time) -> None:
        self.session = session
        self.frame = frame
        self.max_age_s = max_age_s
        self._speedup, self._wall = speedup, wall
        self.forwarded = 0
        self.skipped_stale = 0

    def forward(self, estimate: TrnEstimate) -> None:
        """Called for each new estimate (on the Zenoh subscriber's thread)."""
        age_s = vehicle_age_s(estimate, self._wall(), self._speedup)
        if age_s > self.max_age_s:
            self.skipped_stale += 1
            if self.skipped_stale == 1 or self.skipped_stale % 100 == 0:
                log.warning("TRN estimate %.1f s old on the vehicle's clock (max %.1f s): "
                            "not forwarded to the autopilot (#%d)", age_s, self.max_age_s,
                            self.skipped_stale)
            return
        lon, lat = self.frame.to_wgs84(estimate.x_m, estimate.y_m)
        week, week_ms = gps_week_time(estimate.time_unix_s)
        self.session.send(self.session.mav.gps_input_encode(
            round(estimate.time_unix_s * 1e6), 0, _IGNORE, week_ms, week,
            mavlink.GPS_FIX_TYPE_3D_FIX, round(lat * 1e7), round(lon * 1e7), -estimate.depth_m,
            0, 0, 0, 0, 0, 0, estimate.accuracy_m, 0, SATELLITES))
        self.forwarded += 1
        if self.forwarded == 1:
            log.info("forwarding TRN estimates to vehicle %d as GPS_INPUT (%.1f m accuracy)",
                     self.session.target[0], estimate.accuracy_m)
