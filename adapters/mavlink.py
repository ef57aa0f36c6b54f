"""The :class:`VehicleAdapter` for ArduPilot vehicles over MAVLink 2: Rover in boat frame (USV)
and ArduSub (AUV), positioned by the autopilot (GPS) or by an external TRN estimator.

``start()`` connects, waits for the vehicle's HEARTBEAT, requests message rates, waits for the
EKF's absolute position, uploads the AOI as an inclusion fence (verified by read-back) and
enables it, selects GUIDED and arms only if the config allows. Afterwards ``status()`` says
whether the vehicle can be commanded (heartbeat, GUIDED, armed, EKF), ``position()`` gives the
latest trusted fix in the mission's local frame, and ``goto()`` sends a
SET_POSITION_TARGET_GLOBAL_INT. ArduPilot does not acknowledge position targets; Rover echoes
its target in POSITION_TARGET_GLOBAL_INT, which ``goto()`` waits for (ArduSub sends none). A
waypoint given while the vehicle is not commandable is held, and sent once it is again.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from shapely.geometry import Point, Polygon

from adapters.base import AdapterError, Detection, PositionFix, VehicleStatus, Waypoint
from adapters.mavlink_config import MavlinkConfig
from adapters.mavlink_fence import fence_area, fence_items, install_fence
from adapters.mavlink_link import open_link, parse_endpoint
from adapters.mavlink_session import (
    PROFILES,
    CommandRefused,
    ReplyTimeout,
    Session,
    enum_name,
    message_id,
)
from adapters.trn import TrnSource
from protocol.config import MissionConfig
from protocol.keys import robot_trn

log = logging.getLogger(__name__)

_POSITION_ONLY = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
_EKF_LOG_EVERY_S = 10.0


def ekf_position_ok(flags: int, armed: bool) -> bool:
    """ArduPilot's own test: a predicted absolute position will do while disarmed; once armed
    it wants an absolute position and no constant-position mode."""
    if armed:
        return bool(flags & mavlink.EKF_POS_HORIZ_ABS) and not flags & mavlink.EKF_CONST_POS_MODE
    return bool(flags & (mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_PRED_POS_HORIZ_ABS))


@dataclass
class _Target:
    """The waypoint in hand, as sent, and what the vehicle made of it."""

    waypoint: Waypoint
    msg: mavlink.MAVLink_set_position_target_global_int_message
    lat_e7: int
    lon_e7: int
    first_sent: float = 0.0
    last_sent: float = 0.0
    tries: int = 0
    confirmed: bool = False


class MavlinkAdapter:
    """Drives one ArduPilot vehicle for the robot agent.

    :param config: link, ids, profile, safety switches.
    :param mission: the mission; its AOI becomes the fence and its origin the local frame.
    :param robot_id: this robot's id, naming its TRN key expression.
    :param zenoh_session: the agent's Zenoh session; needed only with ``position_source="trn"``.
    """

    def __init__(self, config: MavlinkConfig, mission: MissionConfig, *, robot_id: str = "",
                 zenoh_session=None) -> None:
        if mission.frame is None:
            raise AdapterError(f"mission {mission.mission!r} has neither origin nor aoi_geojson: "
                               "the MAVLink adapter needs the AOI tied to WGS84")
        if config.position_source == "trn" and (zenoh_session is None or not robot_id):
            raise AdapterError("position_source 'trn' needs the agent's Zenoh session and the "
                               "robot id")
        self.config = config
        self.mission = mission
        self.frame = mission.frame
        self.profile = PROFILES[config.profile]
        self.robot_id = robot_id
        self._zenoh = zenoh_session
        self._confirm = (self.profile.echoes_target if config.confirm_targets is None
                         else config.confirm_targets)
        try:
            self._rates = {name: (message_id(name), hz) for name, hz in config.rates_hz.items()}
        except ValueError as exc:
            raise AdapterError(f"rates_hz: {exc}") from None
        self._session: Session | None = None
        self._trn: TrnSource | None = None
        self._fence_area: Polygon | None = None
        self._fix: PositionFix | None = None
        self._fix_received = 0.0
        self._stale = False
        self._hold: tuple[str, str] | None = None  # (why, detail) while not commandable
        self._target: _Target | None = None
        self._refused = ""  # why the vehicle did not take the waypoint in hand
        self._t0 = time.monotonic()

    @property
    def _name(self) -> str:
        return f"vehicle {self.config.target_system}"

    # VehicleAdapter

    def now_s(self) -> float:
        return time.monotonic()

    def start(self) -> None:
        cfg = self.config
        link = open_link(parse_endpoint(cfg.connection, cfg.baud), cfg.connect_timeout_s)
        self._session = Session(link, source_system=cfg.source_system,
                                source_component=cfg.source_component,
                                target_system=cfg.target_system,
                                target_component=cfg.target_component)
        self._session.start()
        started = False
        try:
            self._wait_heartbeat()
            self._request_rates()
            self._wait_ekf()
            if cfg.upload_fence:
                area = fence_area(self.mission.aoi_polygon, cfg.fence_margin_m)
                install_fence(self._session, fence_items(area, self.frame),
                              timeout_s=cfg.command_timeout_s, retries=cfg.retries)
                self._fence_area = area
            if cfg.set_guided and self._mode() != self.profile.guided:
                self._set_mode(self.profile.guided)
            if not self._armed():
                if cfg.allow_arming:
                    self._command_seen(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming",
                                       seen=self._armed_flag, shows="armed")
                    log.info("%s armed (allow_arming is set)", self._name)
                else:
                    log.warning("%s is disarmed and allow_arming is off: waiting for an operator "
                                "to arm it", self._name)
            if cfg.position_source == "trn":
                self._trn = TrnSource(self._zenoh, robot_trn(self.mission.mission, self.robot_id))
            started = True
        finally:
            if not started:
                self.close()
        log.info("%s ready on %s: %s, mode %s, %s, position from %s", self._name, link,
                 self.profile.name, self.profile.mode_name(self._mode()),
                 "armed" if self._armed() else "disarmed", cfg.position_source)

    def close(self) -> None:
        if self._trn is not None:
            self._trn.close()
            self._trn = None
        if self._session is not None:
            self._session.close()
            self._session = None

    def status(self) -> VehicleStatus:
        hold = self._why_blocked()
        if hold != self._hold:
            self._log_transition(self._hold, hold)
        resumed, self._hold = hold is None and self._hold is not None, hold
        if hold is not None:
            self._refused = ""  # judged afresh once the vehicle is back
            why, detail = hold
            return VehicleStatus(commandable=False, reason=f"{why}: {detail}" if detail else why)
        target = self._target
        if target is not None and not self._refused:
            if resumed:  # GUIDED entry drops ArduPilot's target: give it the waypoint again
                log.info("%s: resending the waypoint (%.1f, %.1f)", self._name,
                         target.waypoint.x_m, target.waypoint.y_m)
                target.tries, target.first_sent, target.confirmed = 0, 0.0, False
                self._send(target)
            try:
                self._follow_up(target, block=False)
            except AdapterError as exc:
                self._refused = str(exc)
                log.error("%s: holding until an operator intervenes", exc)
        if self._refused:
            return VehicleStatus(commandable=False, reason=self._refused)
        return VehicleStatus(commandable=True)

    def position(self) -> PositionFix | None:
        fix = self._trn.latest() if self._trn is not None else self._gps_fix()
        if fix is not None:
            stale = self.now_s() - fix.time_s > self.config.max_fix_age_s
            if stale != self._stale:
                self._stale = stale
                if stale:
                    log.warning("%s: %s fix is %.1f s old (max_fix_age_s %.1f): no deposits or "
                                "exchanges until a fresh one", self._name, fix.source,
                                self.now_s() - fix.time_s, self.config.max_fix_age_s)
                else:
                    log.info("%s: fresh %s fix again", self._name, fix.source)
        return fix

    def goto(self, waypoint: Waypoint) -> None:
        """Send ``waypoint``; on Rover, wait until the vehicle shows it as its target. While the
        vehicle is not commandable the waypoint is held and sent once it is again."""
        if self._fence_area is not None and not self._fence_area.covers(
                Point(waypoint.x_m, waypoint.y_m)):
            raise AdapterError(f"waypoint ({waypoint.x_m:.1f}, {waypoint.y_m:.1f}) lies outside "
                               "the fence uploaded to the vehicle, which would refuse it")
        self._target = target = self._encode_target(waypoint)
        self._refused = ""
        state = self.status()
        if not state.commandable:
            log.info("%s: holding the waypoint (%.1f, %.1f) until the vehicle is commandable "
                     "(%s)", self._name, waypoint.x_m, waypoint.y_m, state.reason)
            return
        self._send(target)
        try:
            self._follow_up(target, block=True)
        except AdapterError as exc:
            self._refused = str(exc)
            raise

    def detections(self) -> list[Detection]:
        """No target sensor is wired through MAVLink: always empty."""
        return []

    # position targets

    def _encode_target(self, waypoint: Waypoint) -> _Target:
        session = self._require_session()
        lon, lat = self.frame.to_wgs84(waypoint.x_m, waypoint.y_m)
        lat_e7, lon_e7 = round(lat * 1e7), round(lon * 1e7)
        depth_m = 0.0
        if self.profile.name == "auv":
            depth_m = waypoint.depth_m if waypoint.depth_m > 0 else self.config.depth_m
        msg = session.mav.set_position_target_global_int_encode(
            0, *session.target, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _POSITION_ONLY,
            lat_e7, lon_e7, -depth_m, 0, 0, 0, 0, 0, 0, 0, 0)
        return _Target(waypoint, msg, lat_e7, lon_e7)

    def _send(self, target: _Target) -> None:
        now = time.monotonic()
        target.msg.time_boot_ms = int((now - self._t0) * 1000) % 2**32
        target.first_sent = target.first_sent or now
        target.last_sent = now
        target.tries += 1
        self._require_session().send(target.msg)

    def _follow_up(self, target: _Target, *, block: bool) -> None:
        """Rover only: look for the target in POSITION_TARGET_GLOBAL_INT, resend it when it does
        not show within ``command_timeout_s``; raise AdapterError after ``retries`` resends."""
        if not self._confirm or target.confirmed or target.tries == 0:
            return
        session, timeout_s = self._require_session(), self.config.command_timeout_s
        while True:
            wait_s = max(0.0, target.last_sent + timeout_s - time.monotonic()) if block else 0.0
            try:
                session.wait_for({"POSITION_TARGET_GLOBAL_INT"}, target.first_sent, wait_s,
                                 lambda m: abs(m.lat_int - target.lat_e7) <= 1
                                 and abs(m.lon_int - target.lon_e7) <= 1)
                target.confirmed = True
                return
            except ReplyTimeout:
                if time.monotonic() - target.last_sent < timeout_s:
                    return  # not due yet (only when not blocking)
            wp = target.waypoint
            if target.tries > self.config.retries:
                said = session.recent_text(target.first_sent)
                raise AdapterError(
                    f"{self._name} did not take the waypoint ({wp.x_m:.1f}, {wp.y_m:.1f}): its "
                    f"POSITION_TARGET_GLOBAL_INT never showed it after {target.tries} tries"
                    + (f" (vehicle says: {said})" if said else ""))
            log.warning("%s has not taken the waypoint (%.1f, %.1f) within %.1f s (try %d of %d)",
                        self._name, wp.x_m, wp.y_m, timeout_s, target.tries,
                        self.config.retries + 1)
            self._send(target)
            if not block:
                return

    # start-up steps

    def _require_session(self) -> Session:
        if self._session is None:
            raise AdapterError("the MAVLink adapter is not started")
        return self._session

    def _wait_heartbeat(self) -> None:
        session, cfg = self._require_session(), self.config
        try:
            hb = session.wait_for({"HEARTBEAT"}, 0.0, cfg.connect_timeout_s)
        except ReplyTimeout:
            heard = ", ".join(f"system {s} component {c} ({kind})"
                              for (s, c), kind in sorted(session.others.items()))
            raise AdapterError(
                f"no HEARTBEAT from system {cfg.target_system} component {cfg.target_component} "
                f"on {session.link} within {cfg.connect_timeout_s:.1f} s; "
                + (f"heard only from {heard}: check target_system/target_component" if heard
                   else "heard nothing: check the connection string and that the vehicle sends "
                        "to it")) from None
        if hb.autopilot != mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
            raise AdapterError(f"{self._name} runs {enum_name('MAV_AUTOPILOT', hb.autopilot)}, "
                               "not ArduPilot")
        if hb.type not in self.profile.mav_types:
            raise AdapterError(
                f"profile {self.profile.name!r} expects {self.profile.type_names()}, but "
                f"{self._name} is {enum_name('MAV_TYPE', hb.type)}: its mode numbers differ; "
                "check `profile`")
        log.info("%s found on %s: %s, mode %s", self._name, session.link,
                 enum_name("MAV_TYPE", hb.type), self.profile.mode_name(hb.custom_mode))

    def _request_rates(self) -> None:
        for name, (msg_id, hz) in self._rates.items():
            if hz == 0 or (name == "POSITION_TARGET_GLOBAL_INT" and not self._confirm):
                continue
            try:
                self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz,
                              what=f"MAV_CMD_SET_MESSAGE_INTERVAL {name} {hz:g} Hz")
            except CommandRefused as exc:
                log.warning("%s; relying on the vehicle's SRn_ stream rates for it", exc)

    def _wait_ekf(self) -> None:
        session, timeout_s = self._require_session(), self.config.ekf_timeout_s
        start = time.monotonic()
        next_log = start
        while not self._ekf_ok():
            now = time.monotonic()
            report = session.latest("EKF_STATUS_REPORT")
            flags = f"flags 0x{report[1].flags:03x}" if report else "no EKF_STATUS_REPORT yet"
            if now - start > timeout_s:
                raise AdapterError(f"{self._name}: EKF has no absolute horizontal position after "
                                   f"{timeout_s:.0f} s ({flags}): check its GPS or external "
                                   "navigation source")
            if now >= next_log:
                log.info("waiting for the EKF of %s to report an absolute position (%s, %.0f of "
                         "%.0f s)", self._name, flags, now - start, timeout_s)
                next_log = now + _EKF_LOG_EVERY_S
            time.sleep(0.05)
        if time.monotonic() - start > 0.5:
            log.info("EKF of %s has an absolute position after %.1f s", self._name,
                     time.monotonic() - start)

    def _set_mode(self, mode: int) -> None:
        name = self.profile.mode_name(mode)
        self._command_seen(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                           mode, what=f"MAV_CMD_DO_SET_MODE {name}",
                           seen=lambda hb: hb.custom_mode == mode, shows=f"mode {name}")
        log.info("%s switched to %s", self._name, name)

    def _command_seen(self, command: int, *params: float, what: str, seen, shows: str) -> None:
        """A command whose effect the next HEARTBEATs must show."""
        since = time.monotonic()
        self._command(command, *params, what=what)
        try:
            self._require_session().wait_for({"HEARTBEAT"}, since,
                                             self.config.heartbeat_timeout_s, seen)
        except ReplyTimeout:
            raise AdapterError(f"{self._name} accepted {what} but its HEARTBEAT does not show "
                               f"{shows} within {self.config.heartbeat_timeout_s:.1f} s") from None

    def _command(self, command: int, *params: float, what: str) -> None:
        self._require_session().command(command, *params, what=what,
                                        timeout_s=self.config.command_timeout_s,
                                        retries=self.config.retries)

    # vehicle state

    def _heartbeat(self):
        return self._require_session().latest("HEARTBEAT")

    def _mode(self) -> int:
        hb = self._heartbeat()
        return hb[1].custom_mode if hb else -1

    def _armed(self) -> bool:
        hb = self._heartbeat()
        return hb is not None and self._armed_flag(hb[1])

    @staticmethod
    def _armed_flag(hb) -> bool:
        return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _ekf_ok(self) -> bool:
        report = self._require_session().latest("EKF_STATUS_REPORT")
        return report is not None and ekf_position_ok(report[1].flags, self._armed())

    def _why_blocked(self) -> tuple[str, str] | None:
        if self._session is None:
            return ("not started", "")
        if not self._session.alive:
            return ("MAVLink reader stopped", "see the log")
        hb = self._heartbeat()
        age = time.monotonic() - hb[0] if hb else float("inf")
        if age > self.config.heartbeat_timeout_s:
            return ("heartbeat lost", f"none for {age:.1f} s" if hb else "none yet")
        if hb[1].custom_mode != self.profile.guided:
            return ("not in GUIDED", self.profile.mode_name(hb[1].custom_mode))
        if not self._armed():
            return ("disarmed", "")
        if not self._ekf_ok():
            return ("EKF has no absolute position", "")
        return None

    def _log_transition(self, old: tuple[str, str] | None, new: tuple[str, str] | None) -> None:
        if new is None:
            log.info("%s commandable again (was %s)", self._name, old[0] if old else "starting")
        elif new[0] == "not in GUIDED":
            log.warning("%s left GUIDED for %s (operator or failsafe): not commanding it until "
                        "GUIDED is back", self._name, new[1])
        elif old is None or new[0] != old[0]:
            log.warning("%s not commandable: %s%s", self._name, new[0],
                        f" ({new[1]})" if new[1] else "")

    def _gps_fix(self) -> PositionFix | None:
        session = self._require_session()
        received = session.latest("GLOBAL_POSITION_INT")
        if received is None or received[0] <= self._fix_received or not self._ekf_ok():
            return self._fix
        t, gpi = received
        if gpi.lat == 0 and gpi.lon == 0:
            return self._fix
        x_m, y_m = self.frame.to_local(gpi.lon / 1e7, gpi.lat / 1e7)
        depth_m = max(0.0, -gpi.relative_alt / 1000) if self.profile.name == "auv" else 0.0
        self._fix = PositionFix(x_m=float(x_m), y_m=float(y_m), depth_m=depth_m,
                                accuracy_m=self._gps_accuracy(), time_s=t, source="gps")
        self._fix_received = t
        return self._fix

    def _gps_accuracy(self) -> float:
        raw = self._require_session().latest("GPS_RAW_INT")
        if raw is not None and raw[1].h_acc > 0:
            return raw[1].h_acc / 1000
        if raw is not None and 0 < raw[1].eph < 65535:
            return raw[1].eph / 100 * self.config.gps_uere_m
        return self.config.default_accuracy_m
