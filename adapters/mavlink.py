"""The :class:`VehicleAdapter` for ArduPilot vehicles over MAVLink 2: Rover in boat frame (USV)
and ArduSub (AUV), positioned by the autopilot (GPS) or by an external TRN estimator, whose
estimates can also go to the autopilot as its GPS (:mod:`adapters.mavlink_nav`).

``start()`` connects, waits for the vehicle's HEARTBEAT and the end of its boot, requests
message rates, reads the parameters that decide how it will behave (WP_RADIUS against the
agent's accept radius, GCS failsafe, fence action, cruise speed), waits for the EKF's absolute
position, uploads the AOI as an inclusion fence (verified by read-back), enables it
persistently (FENCE_ENABLE) and reads its FENCE_STATUS: it changes neither the mode nor the
arming. ``take_control()``, once the agent has checked the start, decides from the vehicle's
whole state (mode, armed, system status, failsafe texts, FENCE_STATUS) and only then takes
control: GUIDED only from a handover mode without a failsafe or a fence breach that chose the
mode, arming first (only if the config allows), so that a refusal leaves the vehicle in the
mode it was found in. Every wait honours the agent's stop event and reports progress
(:class:`adapters.base.Startup`).

Its clock (:meth:`MavlinkAdapter.now_s`) is the vehicle's: wall time times
``vehicle_speedup`` (SITL's ``--speedup``), so that fix ages and the agent's supervision judge
the vehicle in its own seconds.

Afterwards ``status()`` says whether the vehicle can be commanded (heartbeat, fence verified,
GUIDED, armed, EKF) and handles reboots (fence, FENCE_ENABLE and rates again), ``position()``
gives the latest trusted fix in the mission's local frame, and ``goto()`` sends a
SET_POSITION_TARGET_GLOBAL_INT. ArduPilot does not acknowledge position targets; Rover echoes
its target in POSITION_TARGET_GLOBAL_INT (its loiter point once inside WP_RADIUS), which
``goto()`` waits for (ArduSub sends none). A waypoint given while the vehicle is not
commandable is held, and sent once it is again. ``detections()`` are a payload process's,
over Zenoh (:mod:`adapters.payload`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from shapely.geometry import Point, Polygon

from adapters.base import AdapterError, Detection, PositionFix, Startup, VehicleStatus, Waypoint
from adapters.mavlink_config import MavlinkConfig
from adapters.mavlink_fence import fence_area, fence_items, install_fence
from adapters.mavlink_link import open_link, parse_endpoint
from adapters.mavlink_nav import ExternalNav, check_params
from adapters.mavlink_session import (
    PROFILES,
    CommandRefused,
    ReplyTimeout,
    Session,
    enum_name,
    message_id,
)
from adapters.payload import DetectionSource
from adapters.trn import TrnSource
from protocol.config import MissionConfig
from protocol.keys import robot_detections, robot_trn
from protocol.records import HoldKind

log = logging.getLogger(__name__)

_POSITION_ONLY = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
_EKF_LOG_EVERY_S = 10.0
_RECOVER_RETRY_S = 2.0
_LOITER_SLACK_M = 0.5
"""Inside WP_RADIUS Rover reports its loiter point: it counts as the target within this much."""
_FAILSAFE_STATES = (mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY)
"""ArduPilot's HEARTBEAT system status while a failsafe (GCS, fence breach, battery) lasts."""
_HOLD_MODE = {"usv": "HOLD", "auv": "POSHOLD"}
_WAIT_SLICE_S = 0.1
"""A blocking wait of ``goto()`` looks at the stop event and the reader this often."""
_FENCE_STATUS_WAIT_S = 2.0
"""At start, how long to wait for the first FENCE_STATUS of an enabled fence (wall seconds)."""

Blocked = tuple[HoldKind, str, str]
"""Why the vehicle is not commandable: its kind, what, and a detail (may be "")."""


@dataclass(frozen=True)
class VehicleParams:
    """The parameters read at connect that decide how the vehicle will behave; None where the
    firmware has no such parameter (it did not answer)."""

    radius_name: str
    radius_m: float | None
    cruise_m_s: float | None
    fence_action: float | None
    fs_gcs_enable: float | None
    fs_gcs_timeout_s: float | None
    gcs_sysid: float | None

    @staticmethod
    def names(profile: str) -> tuple[str, ...]:
        own = ("WPNAV_RADIUS", "WPNAV_SPEED") if profile == "auv" else (
            "WP_RADIUS", "WP_SPEED", "CRUISE_SPEED")
        return own + ("FENCE_ACTION", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "MAV_GCS_SYSID")

    @classmethod
    def of(cls, profile: str, values: dict[str, float | None]) -> VehicleParams:
        if profile == "auv":  # ArduSub's are in centimetres
            radius, speed = values["WPNAV_RADIUS"], values["WPNAV_SPEED"]
            name = "WPNAV_RADIUS"
            radius_m = radius / 100 if radius is not None else None
            cruise = speed / 100 if speed else None
        else:
            name, radius_m = "WP_RADIUS", values["WP_RADIUS"]
            cruise = values["WP_SPEED"] or values["CRUISE_SPEED"] or None
        return cls(name, radius_m, cruise, values["FENCE_ACTION"], values["FS_GCS_ENABLE"],
                   values["FS_GCS_TIMEOUT"], values["MAV_GCS_SYSID"])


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
        self._stop = threading.Event()  # the agent's, from start()
        self._trn: TrnSource | None = None
        self._fence_area: Polygon | None = None
        self._fix: PositionFix | None = None
        self._fix_received = 0.0
        self._stale = False
        self._hold: Blocked | None = None  # while not commandable
        self._held = ""  # why the agent held the vehicle, until it is in GUIDED again
        self._in_guided = False  # the latest status() saw GUIDED
        self._out_of_guided: Blocked | None = None  # why not in GUIDED, judged when it left
        self._breaches_at_control = 0  # FENCE_STATUS breach_count when last in GUIDED
        self._guided_since = 0.0  # monotonic time GUIDED was last seen (failsafe texts after)
        self._logged: Blocked | None = None  # the latest not-commandable state in the log
        self._left_unlogged = False  # it left GUIDED, and the log has not said so yet
        self._target: _Target | None = None
        self._refused = ""  # why the vehicle did not take the waypoint in hand
        self._t0 = time.monotonic()
        self._params: VehicleParams | None = None
        self._fence_verified = not config.upload_fence
        self._reboots_handled = 0
        self._rates_due = False
        self._next_recover = 0.0
        self._detections: DetectionSource | None = None
        self._handover = [m.upper() for m in config.handover_modes or
                          ["MANUAL", _HOLD_MODE[self.profile.name]]]
        bad = [m for m in self._handover if not self._is_mode(m)]
        if bad:
            raise AdapterError(f"handover_modes: {', '.join(bad)} not a {self.profile.mode_enum} "
                               "mode")

    @property
    def _name(self) -> str:
        return f"vehicle {self.config.target_system}"

    # VehicleAdapter

    def now_s(self) -> float:
        """The vehicle's seconds: monotonic wall time times ``vehicle_speedup``."""
        return time.monotonic() * self.config.vehicle_speedup

    def start(self, startup: Startup | None = None) -> None:
        startup = startup or Startup()
        self._stop = startup.stop
        cfg = self.config
        startup.check(f"connecting to {cfg.connection}")
        link = open_link(parse_endpoint(cfg.connection, cfg.baud), cfg.connect_timeout_s)
        self._session = Session(link, source_system=cfg.source_system,
                                source_component=cfg.source_component,
                                target_system=cfg.target_system,
                                target_component=cfg.target_component,
                                heartbeat_hz=cfg.gcs_heartbeat_hz)
        self._session.start()
        startup.watch(self._session.thread.name, self._session.thread)
        started = False
        try:
            self._wait_heartbeat(startup)
            self._wait_booted(startup)
            self._request_rates()
            startup.check("reading the vehicle's parameters")
            self._params = self._read_params(startup.accept_radius_m)
            if cfg.position_source == "trn":  # before the EKF: it may wait for these estimates
                self._trn = self._trn_source()
            self._wait_ekf(startup)
            if cfg.upload_fence:
                startup.check("uploading the fence")
                self._install_fence()
                startup.check("reading the fence status")
                self._read_fence_status()
            self._report_health()
            self._reboots_handled = len(self._session.reboots)
            if self._zenoh is not None and self.robot_id:
                self._detections = DetectionSource(
                    self._zenoh, robot_detections(self.mission.mission, self.robot_id))
            started = True
        finally:
            if not started:
                self.close()
        log.info("%s connected on %s: %s, mode %s, %s, position from %s", self._name, link,
                 self.profile.name, self.profile.mode_name(self._mode()),
                 "armed" if self._armed() else "disarmed", cfg.position_source)

    def take_control(self) -> VehicleStatus:
        """Decide from the vehicle's state, then take control (arm, then GUIDED) where that is
        safe; otherwise leave it as it is and say what the agent waits for."""
        blocked = self._decide_control()
        if blocked is not None:
            self._out_of_guided = blocked
            self._hold = self._logged = self._why_blocked()  # said here, not by status()
            kind, why, detail = blocked
            log.warning("%s is in %s: not taking control (%s%s); waiting for %s", self._name,
                        self.profile.mode_name(self._mode()), why,
                        f": {detail}" if detail else "", kind.waits_for)
            return self.status()
        armed_here = False
        if not self._armed() and self.config.allow_arming:
            self._command_seen(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming",
                               seen=self._armed_flag, shows="armed")
            armed_here = True
            log.info("%s armed (allow_arming is set)", self._name)
        found = self._mode()
        if found != self.profile.guided:
            try:
                self._set_mode(self.profile.guided)
            except AdapterError:
                if armed_here:  # leave it as it was found
                    self._command_seen(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, what="disarming",
                                       seen=lambda hb: not self._armed_flag(hb),
                                       shows="disarmed")
                raise
            log.info("%s: took control from %s (a handover mode)", self._name,
                     self.profile.mode_name(found))
        else:
            log.info("%s is already in GUIDED: in control", self._name)
        state = self.status()
        if state.hold is HoldKind.DISARMED:
            log.warning("%s is disarmed and allow_arming is off: waiting for an operator to "
                        "arm it", self._name)
        return state

    def close(self) -> None:
        if self._detections is not None:
            self._detections.close()
            self._detections = None
        if self._trn is not None:
            self._trn.close()
            self._trn = None
        if self._session is not None:
            self._session.close()
            self._session = None

    def status(self) -> VehicleStatus:
        self._service_reboots()
        hold = self._why_blocked()
        if hold != self._logged and self._settled(hold):
            self._log_transition(self._logged, hold)
            self._logged = hold
        resumed, self._hold = hold is None and self._hold is not None, hold
        if hold is not None:
            self._refused = ""  # judged afresh once the vehicle is back
            kind, why, detail = hold
            return VehicleStatus(commandable=False, reason=f"{why}: {detail}" if detail else why,
                                 hold=kind)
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
            return VehicleStatus(commandable=False, reason=self._refused, hold=HoldKind.VEHICLE)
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
        """What the vehicle's payload process published since the last call."""
        return self._detections.take() if self._detections is not None else []

    def hold(self, reason: str) -> None:
        """Switch to HOLD (ArduSub: POSHOLD); the waypoint stays in hand for when an operator
        selects GUIDED again."""
        mode = self.profile.mode_number(_HOLD_MODE[self.profile.name])
        log.warning("%s: holding it (%s): %s", self._name, self.profile.mode_name(mode), reason)
        self._set_mode(mode)
        self._held = reason or "held by the agent"  # once HOLD shows: the next status sees it

    def cruise_speed_m_s(self) -> float:
        if self.config.cruise_speed_m_s is not None:
            return self.config.cruise_speed_m_s
        if self._params is not None and self._params.cruise_m_s:
            return self._params.cruise_m_s
        return 1.0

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
            if self._echo_within(target, wait_s):
                target.confirmed = True
                return
            if self._stop.is_set() or not session.alive:
                return  # stopping, or blind: status() says so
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

    def _echo_within(self, target: _Target, wait_s: float) -> bool:
        """Whether POSITION_TARGET_GLOBAL_INT shows ``target`` within ``wait_s``; waits in
        short slices, so that the agent's stop event and a dead reader end the wait."""
        session, deadline = self._require_session(), time.monotonic() + wait_s
        while True:
            try:
                session.wait_for({"POSITION_TARGET_GLOBAL_INT"}, target.first_sent,
                                 max(0.0, min(_WAIT_SLICE_S, deadline - time.monotonic())),
                                 lambda m: self._shows(m, target))
                return True
            except ReplyTimeout:
                if time.monotonic() >= deadline or self._stop.is_set() or not session.alive:
                    return False

    def _shows(self, echo: mavlink.MAVLink_message, target: _Target) -> bool:
        """Whether POSITION_TARGET_GLOBAL_INT shows ``target``: the same point, or, once Rover
        counts it reached inside WP_RADIUS, its loiter point near it."""
        if abs(echo.lat_int - target.lat_e7) <= 1 and abs(echo.lon_int - target.lon_e7) <= 1:
            return True
        radius_m = self._params.radius_m if self._params is not None else None
        if radius_m is None or (echo.lat_int == 0 and echo.lon_int == 0):
            return False
        x_m, y_m = self.frame.to_local(echo.lon_int / 1e7, echo.lat_int / 1e7)
        wp = target.waypoint
        return math.hypot(float(x_m) - wp.x_m, float(y_m) - wp.y_m) <= radius_m + _LOITER_SLACK_M

    # start-up steps

    def _require_session(self) -> Session:
        if self._session is None:
            raise AdapterError("the MAVLink adapter is not started")
        return self._session

    def _wait_heartbeat(self, startup: Startup) -> None:
        session, cfg = self._require_session(), self.config
        deadline = time.monotonic() + cfg.connect_timeout_s
        while True:
            startup.check(f"waiting for the HEARTBEAT of {self._name}")
            try:
                hb = session.wait_for({"HEARTBEAT"}, 0.0,
                                      max(0.0, min(0.5, deadline - time.monotonic())))
                break
            except ReplyTimeout:
                if time.monotonic() < deadline:
                    continue
            heard = ", ".join(f"system {s} component {c} ({kind})"
                              for (s, c), kind in sorted(session.others.items()))
            raise AdapterError(
                f"no HEARTBEAT from system {cfg.target_system} component {cfg.target_component} "
                f"on {session.link} within {cfg.connect_timeout_s:.1f} s; "
                + (f"heard only from {heard}: check target_system/target_component" if heard
                   else "heard nothing: check the connection string and that the vehicle sends "
                        "to it"))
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

    def _booting(self) -> bool:
        hb = self._heartbeat()
        return hb is None or hb[1].system_status == mavlink.MAV_STATE_BOOT or (
            self.profile.name == "usv" and hb[1].custom_mode == mavlink.ROVER_MODE_INITIALIZING)

    def _wait_booted(self, startup: Startup) -> None:
        """ArduPilot boots through INITIALISING (MAV_STATE_BOOT) and refuses modes until done."""
        deadline = time.monotonic() + self.config.connect_timeout_s
        if self._booting():
            log.info("waiting for %s to finish booting (INITIALISING)", self._name)
        while self._booting():
            startup.check(f"waiting for {self._name} to finish booting")
            if time.monotonic() > deadline:
                raise AdapterError(f"{self._name} is still booting (INITIALISING) after "
                                   f"{self.config.connect_timeout_s:.0f} s")
            time.sleep(0.05)

    def _read_params(self, accept_radius_m: float | None) -> VehicleParams:
        """Read what decides the vehicle's behaviour; check it against the agent's settings."""
        session, cfg = self._require_session(), self.config
        values = {name: session.get_param(name, timeout_s=cfg.command_timeout_s, retries=1)
                  for name in VehicleParams.names(self.profile.name)}
        missing = [n for n, v in values.items() if v is None]
        if missing:
            log.warning("%s did not answer for parameter(s) %s: not checked", self._name,
                        ", ".join(missing))
        params = VehicleParams.of(self.profile.name, values)
        log.info("%s parameters: %s", self._name,
                 ", ".join(f"{n} {v:g}" for n, v in values.items() if v is not None))
        if accept_radius_m is not None and params.radius_m is not None \
                and params.radius_m > accept_radius_m:
            params = self._fix_radius(params, accept_radius_m)
        self._check_failsafes(params)
        return params

    def _fix_radius(self, params: VehicleParams, accept_radius_m: float) -> VehicleParams:
        name, radius_m = params.radius_name, params.radius_m
        if not self.config.set_wp_radius:
            raise AdapterError(
                f"{self._name} has {name} = {radius_m:g} m, more than the agent's accept radius "
                f"{accept_radius_m:g} m: it would stop that far from each waypoint and the agent "
                f"would wait for it in vain; lower {name} (e.g. to {accept_radius_m / 2:g} m), "
                "raise accept_radius_m, or set set_wp_radius = true in [mavlink]")
        new_m = accept_radius_m / 2
        scale = 100 if self.profile.name == "auv" else 1
        self._require_session().set_param(name, new_m * scale,
                                          timeout_s=self.config.command_timeout_s,
                                          retries=self.config.retries)
        log.warning("%s: set %s from %g m to %g m (half the accept radius %g m; set_wp_radius)",
                    self._name, name, radius_m, new_m, accept_radius_m)
        return dataclasses.replace(params, radius_m=new_m)

    def _check_failsafes(self, params: VehicleParams) -> None:
        """Warn about settings that would fight the agent."""
        cfg = self.config
        if params.fs_gcs_enable:
            if params.gcs_sysid is not None and int(params.gcs_sysid) != cfg.source_system:
                log.warning("%s: FS_GCS_ENABLE = %g but MAV_GCS_SYSID = %d is not our "
                            "source_system %d: its GCS failsafe ignores our heartbeats",
                            self._name, params.fs_gcs_enable, params.gcs_sysid, cfg.source_system)
            every_s = cfg.vehicle_speedup / cfg.gcs_heartbeat_hz  # vehicle seconds
            if params.fs_gcs_timeout_s is not None and params.fs_gcs_timeout_s < 3 * every_s:
                log.warning("%s: FS_GCS_TIMEOUT = %g s but our heartbeat comes every %g s of the "
                            "vehicle's time (gcs_heartbeat_hz %g, vehicle_speedup %g): its GCS "
                            "failsafe would fire; raise gcs_heartbeat_hz", self._name,
                            params.fs_gcs_timeout_s, every_s, cfg.gcs_heartbeat_hz,
                            cfg.vehicle_speedup)
        if cfg.upload_fence and (params.fence_action == 0 or not self.profile.fence_acts):
            why = ("FENCE_ACTION = 0" if self.profile.fence_acts else
                   f"{self.profile.firmware} takes no action on a fence breach")
            log.warning("%s: %s: a fence breach is only reported, the vehicle carries on; the "
                        "agent's supervision holds it instead", self._name, why)

    def _decide_control(self) -> Blocked | None:
        """Whether the agent may take control now, from the vehicle's whole state; None: yes."""
        hb = self._heartbeat()
        assert hb is not None, "start() saw a HEARTBEAT"
        mode = self.profile.mode_name(hb[1].custom_mode)
        if hb[1].custom_mode == self.profile.guided:
            return None
        if not self.config.set_guided:
            return (HoldKind.OPERATOR, "set_guided is off", "")
        failsafe = self._failsafe_signal(0.0, breach_chose_mode=mode != "MANUAL")
        if failsafe:
            return (HoldKind.FAILSAFE, "a failsafe", failsafe)
        if mode not in self._handover:
            return (HoldKind.OPERATOR, "not a handover mode", ", ".join(self._handover))
        return None

    def _trn_source(self) -> TrnSource:
        """The TRN estimates; with ``trn_to_autopilot`` each also goes to the vehicle as
        GPS_INPUT, after saying which parameters it needs for that and what it has."""
        forward = None
        if self.config.trn_to_autopilot:
            session, cfg = self._require_session(), self.config
            for warning in check_params(lambda name: session.get_param(
                    name, timeout_s=cfg.command_timeout_s, retries=1), self._name):
                log.warning("%s", warning)
            forward = ExternalNav(session, self.frame, max_age_s=cfg.max_fix_age_s,
                                  speedup=self.config.vehicle_speedup).forward
        return TrnSource(self._zenoh, robot_trn(self.mission.mission, self.robot_id),
                         clock=self.now_s, speedup=self.config.vehicle_speedup,
                         on_estimate=forward)

    def _failsafe_signal(self, since: float, *, breach_chose_mode: bool) -> str:
        """What says a failsafe of the vehicle chose its mode ("" if nothing): its system status,
        its FENCE_STATUS (Rover's fence breach sends neither a CRITICAL status nor a breach
        text), what it said since ``since`` (a GCS failsafe clears with our first heartbeat,
        but the mode it chose stays).

        :param breach_chose_mode: a breach counted since boot (not only one that lasts) may
            have chosen the mode the vehicle is in.
        """
        hb = self._heartbeat()
        if hb is not None and hb[1].system_status in _FAILSAFE_STATES:
            return f"system status {enum_name('MAV_STATE', hb[1].system_status)}"
        fence = self._fence_status()
        if fence is not None and (fence.breach_status or (
                breach_chose_mode and fence.breach_count > self._breaches_at_control)):
            return (f"fence breach (FENCE_STATUS breach_status {fence.breach_status}, "
                    f"breach_count {fence.breach_count}, "
                    f"{enum_name('FENCE_BREACH', fence.breach_type)})")
        texts = self._require_session().recent_text(since).split("; ")
        said = "; ".join(t for t in texts if "failsafe" in t.lower() or "breach" in t.lower())
        return f"it said: {said}" if said else ""

    def _fence_status(self):
        """The latest FENCE_STATUS (sent while the fence is enabled), or None."""
        latest = self._require_session().latest("FENCE_STATUS")
        return latest[1] if latest is not None else None

    def _report_health(self) -> None:
        """Warn about the sensors the vehicle's SYS_STATUS says are enabled but unhealthy."""
        latest = self._require_session().latest("SYS_STATUS")
        if latest is None:
            log.info("%s sent no SYS_STATUS yet: its sensors' health is not known", self._name)
            return
        m = latest[1]
        bad = m.onboard_control_sensors_present & m.onboard_control_sensors_enabled \
            & ~m.onboard_control_sensors_health
        names = [enum_name("MAV_SYS_STATUS_SENSOR", 1 << bit).removeprefix("MAV_SYS_STATUS_")
                 .removeprefix("SENSOR_")
                 for bit in range(32) if bad >> bit & 1]
        if names:
            log.warning("%s reports unhealthy sensors: %s", self._name, ", ".join(names))
        else:
            log.info("%s reports its enabled sensors healthy", self._name)

    def _read_fence_status(self) -> None:
        """Wait briefly for the enabled fence's first FENCE_STATUS: without it a breach that
        chose the vehicle's mode cannot be told at start."""
        deadline = time.monotonic() + _FENCE_STATUS_WAIT_S
        while self._fence_status() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        fence = self._fence_status()
        if fence is None:
            log.warning("%s sends no FENCE_STATUS with its fence enabled: a fence breach "
                        "shows only in its system status and texts", self._name)
        else:
            log.info("%s fence status: breach_status %d, breach_count %d (%s)", self._name,
                     fence.breach_status, fence.breach_count,
                     enum_name("FENCE_BREACH", fence.breach_type))

    def _install_fence(self) -> None:
        area = fence_area(self.mission.aoi_polygon, self.config.fence_margin_m)
        install_fence(self._require_session(), fence_items(area, self.frame),
                      timeout_s=self.config.command_timeout_s, retries=self.config.retries)
        self._fence_area = area
        self._fence_verified = True

    def _service_reboots(self) -> None:
        """After a reboot the fence is off (unless FENCE_ENABLE was set) and the rates are the
        defaults: upload and verify the fence again, set FENCE_ENABLE, request the rates; the
        vehicle is not commandable until the fence is verified."""
        session = self._session
        if session is None:
            return
        if len(session.reboots) > self._reboots_handled:
            self._reboots_handled = len(session.reboots)
            self._fence_verified = not self.config.upload_fence
            self._rates_due, self._next_recover = True, 0.0
            log.warning("%s rebooted: not commandable until its fence is uploaded and verified "
                        "again", self._name)
        if (self._fence_verified and not self._rates_due) or time.monotonic() < self._next_recover:
            return
        if self._booting() or self._heartbeat_age() > self.config.heartbeat_timeout_s:
            return
        try:
            if self._rates_due:
                self._request_rates()
                self._rates_due = False
            if not self._fence_verified:
                self._install_fence()
                log.info("%s: fence verified again after the reboot", self._name)
                self._breaches_at_control = 0  # the count starts again with the boot
        except AdapterError as exc:
            self._next_recover = time.monotonic() + _RECOVER_RETRY_S
            log.warning("%s after a reboot: %s; trying again in %.0f s", self._name, exc,
                        _RECOVER_RETRY_S)

    def _request_rates(self) -> None:
        for name, (msg_id, hz) in self._rates.items():
            if hz == 0 or (name == "POSITION_TARGET_GLOBAL_INT" and not self._confirm):
                continue
            try:
                self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz,
                              what=f"MAV_CMD_SET_MESSAGE_INTERVAL {name} {hz:g} Hz")
            except CommandRefused as exc:
                log.warning("%s; relying on the vehicle's stream rate parameters (MAVn_*) for it",
                            exc)

    def _wait_ekf(self, startup: Startup) -> None:
        session, timeout_s = self._require_session(), self.config.ekf_timeout_s
        start = time.monotonic()
        next_log = start
        waited = False
        while not self._ekf_ok():
            waited = True
            startup.check(f"waiting for the EKF of {self._name}")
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
        if waited:  # the wait's end, after its "waiting for the EKF" lines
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

    def _heartbeat_age(self) -> float:
        hb = self._heartbeat()
        return time.monotonic() - hb[0] if hb else float("inf")

    def _is_mode(self, name: str) -> bool:
        try:
            self.profile.mode_number(name)
        except ValueError:
            return False
        return True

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

    def _why_blocked(self) -> Blocked | None:
        if self._session is None:
            return (HoldKind.LINK, "not started", "")
        if not self._session.alive:
            return (HoldKind.LINK, "MAVLink reader stopped", "see the log")
        hb = self._heartbeat()
        age = self._heartbeat_age()
        if hb is None or age > self.config.heartbeat_timeout_s:
            return (HoldKind.LINK, "heartbeat lost", f"none for {age:.1f} s" if hb else "none yet")
        if not self._fence_verified:
            return (HoldKind.VEHICLE, "fence not verified", "the autopilot rebooted")
        if hb[1].custom_mode != self.profile.guided:
            return self._not_guided(self.profile.mode_name(hb[1].custom_mode))
        if not self._in_guided:
            self._in_guided, self._out_of_guided, self._held = True, None, ""
        self._guided_since = time.monotonic()
        fence = self._fence_status()
        self._breaches_at_control = fence.breach_count if fence is not None else 0
        if not self._armed():
            return (HoldKind.DISARMED, "disarmed", "")
        if self._trn is not None and (stale := self._stale_trn()):  # the cause, before the
            return (HoldKind.STALE_FIX, "TRN estimates stopped", stale)  # EKF loses the fix
        if not self._ekf_ok():
            return (HoldKind.VEHICLE, "EKF has no absolute position", "")
        return None

    def _stale_trn(self) -> str:
        """Why the TRN estimates are not to be driven on ('' while fresh)."""
        assert self._trn is not None
        fix = self._trn.latest()
        if fix is None:
            return "none yet"
        age_s = self.now_s() - fix.time_s
        return f"newest {age_s:.1f} s old" if age_s > self.config.max_fix_age_s else ""

    def _not_guided(self, mode: str) -> Blocked:
        """Who took the vehicle out of GUIDED: the agent's hold, a failsafe (a fence breach
        counted since, a failsafe status or text) or an operator. Judged when it left, and
        again while it is out, since FENCE_STATUS may come after the mode change."""
        if self._in_guided:
            self._in_guided, self._left_unlogged = False, True
        judged = self._out_of_guided
        if self._held:
            judged = (HoldKind.SUPERVISION, "held by the agent", self._held)
        elif judged is None or judged[0] is HoldKind.OPERATOR:
            failsafe = self._failsafe_signal(self._guided_since, breach_chose_mode=True)
            if failsafe:
                judged = (HoldKind.FAILSAFE, "a failsafe", failsafe)
            elif judged is None:
                judged = (HoldKind.OPERATOR, "an operator", "")
        self._out_of_guided = judged
        kind, who, detail = judged
        return (kind, "not in GUIDED", f"{mode} ({who}" + (f": {detail})" if detail else ")"))

    def _settled(self, hold: Blocked | None) -> bool:
        """Whether the judgement of who took the vehicle out of GUIDED can go to the log:
        an operator is named only once a FENCE_STATUS sent after the mode change shows no
        breach (or none comes within ``_FENCE_STATUS_WAIT_S``)."""
        if hold is None or hold[1] != "not in GUIDED" or hold[0] is not HoldKind.OPERATOR \
                or not self._left_unlogged:
            return True
        fence = self._require_session().latest("FENCE_STATUS")
        now = time.monotonic()
        return fence is None or fence[0] > self._guided_since + 0.05 \
            or now - self._guided_since > _FENCE_STATUS_WAIT_S

    def _log_transition(self, old: Blocked | None, new: Blocked | None) -> None:
        if new is None:
            log.info("%s commandable again (was %s)", self._name, old[1] if old else "starting")
        elif new[1] == "not in GUIDED":
            if self._left_unlogged:
                self._left_unlogged = False
                log.warning("%s left GUIDED for %s: not commanding it until GUIDED is back",
                            self._name, new[2])
            elif old is None or old[:2] != new[:2]:
                log.warning("%s is in %s, not GUIDED: waiting for %s", self._name, new[2],
                            new[0].waits_for)
        elif old is None or new[:2] != old[:2]:
            log.warning("%s not commandable: %s%s", self._name, new[1],
                        f" ({new[2]})" if new[2] else "")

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
                                accuracy_m=self._gps_accuracy(),
                                time_s=t * self.config.vehicle_speedup, source="gps")
        self._fix_received = t
        return self._fix

    def _gps_accuracy(self) -> float:
        raw = self._require_session().latest("GPS_RAW_INT")
        if raw is not None and raw[1].h_acc > 0:
            return raw[1].h_acc / 1000
        if raw is not None and 0 < raw[1].eph < 65535:
            return raw[1].eph / 100 * self.config.gps_uere_m
        return self.config.default_accuracy_m
