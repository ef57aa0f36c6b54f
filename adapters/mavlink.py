"""The :class:`VehicleAdapter` for ArduPilot vehicles over MAVLink 2: Rover in boat frame (USV)
and ArduSub (AUV), positioned by the autopilot (GPS) or by an external TRN estimator, whose
estimates can also go to the autopilot as its GPS (:mod:`adapters.mavlink_nav`).

``start()`` connects, waits for the vehicle's HEARTBEAT and the end of its boot, requests
message rates, reads the parameters that decide how it will behave (WP_RADIUS against the
agent's accept radius, GCS failsafe, fence action, cruise speed), waits for the EKF's absolute
position, uploads the AOI as an inclusion fence (verified by read-back), enables it
persistently (FENCE_ENABLE) and reads its FENCE_STATUS: it changes neither the mode nor the
arming (:mod:`adapters.mavlink_start`). ``take_control()``, once the agent has checked the
start, decides from the vehicle's whole state (mode, armed, system status, failsafe texts,
FENCE_STATUS) and only then takes control: GUIDED only from a handover mode without a failsafe
or a fence breach that chose the mode, arming first (only if the config allows), so that a
refusal leaves the vehicle in the mode it was found in. Every wait honours the agent's stop
event and reports progress (:class:`adapters.base.Startup`).

Its clock (:meth:`MavlinkAdapter.now_s`) is the vehicle's: wall time times
``vehicle_speedup`` (SITL's ``--speedup``), so that fix ages and the agent's supervision judge
the vehicle in its own seconds.

Afterwards ``status()`` says whether the vehicle can be commanded (heartbeat, fence verified,
GUIDED, armed, EKF: :mod:`adapters.mavlink_supervision`) and handles reboots (fence,
FENCE_ENABLE and rates again), ``position()`` gives the latest trusted fix in the mission's
local frame (:mod:`adapters.mavlink_position`), and ``goto()`` sends the waypoint as a GUIDED
position target, on Rover confirmed from its echo (:mod:`adapters.mavlink_targets`). A
waypoint given while the vehicle is not commandable is held, and sent once it is again.
``detections()`` are a payload process's, over Zenoh (:mod:`adapters.payload`).

The adapter holds one part per concern rather than inheriting them: the :class:`Vehicle`
(its session and what its latest messages show), the :class:`Supervisor`, the
:class:`Positioning` and the :class:`Targets`, each with the state only it changes. What stays
here is the order of things: the start, taking control, recovering from a reboot, and what
each call of the protocol asks of which part.
"""

from __future__ import annotations

import logging
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from shapely.geometry import Point, Polygon

from adapters.base import AdapterError, Detection, PositionFix, Startup, VehicleStatus, Waypoint
from adapters.mavlink_config import MavlinkConfig
from adapters.mavlink_fence import fence_area, fence_items, install_fence
from adapters.mavlink_link import open_link, parse_endpoint
from adapters.mavlink_position import Positioning, trn_source
from adapters.mavlink_session import PROFILES, Session, message_id
from adapters.mavlink_start import (
    VehicleParams,
    read_fence_status,
    read_params,
    report_health,
    request_rates,
    wait_booted,
    wait_ekf,
    wait_heartbeat,
)
from adapters.mavlink_state import Vehicle
from adapters.mavlink_supervision import Supervisor
from adapters.mavlink_targets import Targets
from adapters.payload import DetectionSource
from protocol.config import MissionConfig
from protocol.keys import robot_detections, robot_trn
from protocol.records import HoldKind

log = logging.getLogger(__name__)

_RECOVER_RETRY_S = 2.0
_HOLD_MODE = {"usv": "HOLD", "auv": "POSHOLD"}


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
        self._vehicle = Vehicle(config, self.profile)
        self._fixes = Positioning(self._vehicle, self.frame, self.now_s)
        self._supervisor = Supervisor(self._vehicle, self._fixes,
                                      fence_verified=not config.upload_fence)
        self._targets = Targets(self._vehicle, self.frame, confirm=self._confirm)
        try:
            self._rates = {name: (message_id(name), hz) for name, hz in config.rates_hz.items()}
        except ValueError as exc:
            raise AdapterError(f"rates_hz: {exc}") from None
        self._fence_area: Polygon | None = None
        self._params: VehicleParams | None = None
        self._reboots_handled = 0
        self._rates_due = False
        self._next_recover = 0.0
        self._detections: DetectionSource | None = None
        self._handover = [m.upper() for m in config.handover_modes or
                          ["MANUAL", _HOLD_MODE[self.profile.name]]]
        bad = [m for m in self._handover if not self._vehicle.is_mode(m)]
        if bad:
            raise AdapterError(f"handover_modes: {', '.join(bad)} not a {self.profile.mode_enum} "
                               "mode")

    @property
    def _name(self) -> str:
        return self._vehicle.name

    # VehicleAdapter

    def now_s(self) -> float:
        """The vehicle's seconds: monotonic wall time times ``vehicle_speedup``."""
        return time.monotonic() * self.config.vehicle_speedup

    def start(self, startup: Startup | None = None) -> None:
        startup = startup or Startup()
        self._targets.stop = startup.stop
        cfg = self.config
        startup.check(f"connecting to {cfg.connection}")
        link = open_link(parse_endpoint(cfg.connection, cfg.baud), cfg.connect_timeout_s)
        self._vehicle.session = session = Session(link, source_system=cfg.source_system,
                                                  source_component=cfg.source_component,
                                                  target_system=cfg.target_system,
                                                  target_component=cfg.target_component,
                                                  heartbeat_hz=cfg.gcs_heartbeat_hz)
        session.start()
        startup.watch(session.thread.name, session.thread)
        started = False
        try:
            wait_heartbeat(self._vehicle, startup)
            wait_booted(self._vehicle, startup)
            self._request_rates()
            startup.check("reading the vehicle's parameters")
            self._params = read_params(self._vehicle, startup.accept_radius_m)
            self._targets.radius_m = self._params.radius_m
            if cfg.position_source == "trn":  # before the EKF: it may wait for these estimates
                self._fixes.trn = trn_source(
                    self._vehicle, self.frame, self._zenoh,
                    robot_trn(self.mission.mission, self.robot_id), self.now_s)
            wait_ekf(self._vehicle, startup)
            if cfg.upload_fence:
                startup.check("uploading the fence")
                self._install_fence()
                startup.check("reading the fence status")
                read_fence_status(self._vehicle)
            report_health(self._vehicle)
            self._reboots_handled = len(session.reboots)
            if self._zenoh is not None and self.robot_id:
                self._detections = DetectionSource(
                    self._zenoh, robot_detections(self.mission.mission, self.robot_id))
            started = True
        finally:
            if not started:
                self.close()
        log.info("%s connected on %s: %s, mode %s, %s, position from %s", self._name, link,
                 self.profile.name, self.profile.mode_name(self._vehicle.mode()),
                 "armed" if self._vehicle.armed() else "disarmed", cfg.position_source)

    def take_control(self) -> VehicleStatus:
        """Decide from the vehicle's state, then take control (arm, then GUIDED) where that is
        safe; otherwise leave it as it is and say what the agent waits for."""
        vehicle = self._vehicle
        blocked = self._supervisor.decide_control(self._handover)
        if blocked is not None:
            self._supervisor.refuse_control(blocked)  # said here, not by status()
            kind, why, detail = blocked
            log.warning("%s is in %s: not taking control (%s%s); waiting for %s", self._name,
                        self.profile.mode_name(vehicle.mode()), why,
                        f": {detail}" if detail else "", kind.waits_for)
            return self.status()
        armed_here = False
        if not vehicle.armed() and self.config.allow_arming:
            vehicle.command_seen(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming",
                                 seen=vehicle.armed_flag, shows="armed")
            armed_here = True
            log.info("%s armed (allow_arming is set)", self._name)
        found = vehicle.mode()
        if found != self.profile.guided:
            try:
                vehicle.set_mode(self.profile.guided)
            except AdapterError:
                if armed_here:  # leave it as it was found
                    vehicle.command_seen(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, what="disarming",
                                         seen=lambda hb: not vehicle.armed_flag(hb),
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
        if self._fixes.trn is not None:
            self._fixes.trn.close()
            self._fixes.trn = None
        if self._vehicle.session is not None:
            self._vehicle.session.close()
            self._vehicle.session = None

    def status(self) -> VehicleStatus:
        self._service_reboots()
        hold, resumed = self._supervisor.judge()
        if hold is not None:
            self._targets.refused = ""  # judged afresh once the vehicle is back
            kind, why, detail = hold
            return VehicleStatus(commandable=False, reason=f"{why}: {detail}" if detail else why,
                                 hold=kind)
        self._targets.keep_up(resumed=resumed)
        if self._targets.refused:
            return VehicleStatus(commandable=False, reason=self._targets.refused,
                                 hold=HoldKind.VEHICLE)
        return VehicleStatus(commandable=True)

    def position(self) -> PositionFix | None:
        return self._fixes.position()

    def goto(self, waypoint: Waypoint) -> None:
        """Send ``waypoint``; on Rover, wait until the vehicle shows it as its target. While the
        vehicle is not commandable the waypoint is held and sent once it is again."""
        if self._fence_area is not None and not self._fence_area.covers(
                Point(waypoint.x_m, waypoint.y_m)):
            raise AdapterError(f"waypoint ({waypoint.x_m:.1f}, {waypoint.y_m:.1f}) lies outside "
                               "the fence uploaded to the vehicle, which would refuse it")
        target = self._targets.aim(waypoint)
        state = self.status()
        if not state.commandable:
            log.info("%s: holding the waypoint (%.1f, %.1f) until the vehicle is commandable "
                     "(%s)", self._name, waypoint.x_m, waypoint.y_m, state.reason)
            return
        self._targets.deliver(target)

    def detections(self) -> list[Detection]:
        """What the vehicle's payload process published since the last call."""
        return self._detections.take() if self._detections is not None else []

    def hold(self, reason: str) -> None:
        """Switch to HOLD (ArduSub: POSHOLD); the waypoint stays in hand for when an operator
        selects GUIDED again."""
        mode = self.profile.mode_number(_HOLD_MODE[self.profile.name])
        log.warning("%s: holding it (%s): %s", self._name, self.profile.mode_name(mode), reason)
        self._vehicle.set_mode(mode)
        # once HOLD shows, the next status() sees it
        self._supervisor.held = reason or "held by the agent"

    def cruise_speed_m_s(self) -> float:
        if self.config.cruise_speed_m_s is not None:
            return self.config.cruise_speed_m_s
        if self._params is not None and self._params.cruise_m_s:
            return self._params.cruise_m_s
        return 1.0

    def _install_fence(self) -> None:
        area = fence_area(self.mission.aoi_polygon, self.config.fence_margin_m)
        install_fence(self._vehicle.require_session(), fence_items(area, self.frame),
                      timeout_s=self.config.command_timeout_s, retries=self.config.retries)
        self._fence_area = area
        self._supervisor.fence_verified = True

    def _service_reboots(self) -> None:
        """After a reboot the fence is off (unless FENCE_ENABLE was set) and the rates are the
        defaults: upload and verify the fence again, set FENCE_ENABLE, request the rates; the
        vehicle is not commandable until the fence is verified."""
        session, supervisor = self._vehicle.session, self._supervisor
        if session is None:
            return
        if len(session.reboots) > self._reboots_handled:
            self._reboots_handled = len(session.reboots)
            supervisor.fence_verified = not self.config.upload_fence
            self._rates_due, self._next_recover = True, 0.0
            log.warning("%s rebooted: not commandable until its fence is uploaded and verified "
                        "again", self._name)
        if (supervisor.fence_verified and not self._rates_due) or time.monotonic() < self._next_recover:
            return
        if self._vehicle.booting() or self._vehicle.heartbeat_age() > self.config.heartbeat_timeout_s:
            return
        try:
            if self._rates_due:
                self._request_rates()
                self._rates_due = False
            if not supervisor.fence_verified:
                self._install_fence()
                log.info("%s: fence verified again after the reboot", self._name)
                supervisor.breaches_at_control = 0  # the count starts again with the boot
        except AdapterError as exc:
            self._next_recover = time.monotonic() + _RECOVER_RETRY_S
            log.warning("%s after a reboot: %s; trying again in %.0f s", self._name, exc,
                        _RECOVER_RETRY_S)

    def _request_rates(self) -> None:
        request_rates(self._vehicle, self._rates, self._confirm)
