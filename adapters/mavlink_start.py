"""The start steps, in the order the adapter's ``start()`` takes them: wait for the vehicle's
HEARTBEAT and the end of its boot, request message rates, read the parameters that decide how
it will behave (WP_RADIUS against the agent's accept radius, GCS failsafe, fence action, cruise
speed), wait for the EKF's absolute position, read the enabled fence's FENCE_STATUS and report
the sensors' health. None of them changes the mode or the arming: that is ``take_control()``'s,
once the agent has checked the start.

Functions of the :class:`Vehicle` rather than methods of the adapter: each step reads the
vehicle and raises :class:`AdapterError` with what to check, and keeps no state of its own
beyond what it returns (:class:`VehicleParams`); a reboot takes the rates step again.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.base import AdapterError, Startup
from adapters.mavlink_session import CommandRefused, ReplyTimeout, enum_name
from adapters.mavlink_state import FENCE_STATUS_WAIT_S, Vehicle

log = logging.getLogger(__name__)

_EKF_LOG_EVERY_S = 10.0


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



def wait_heartbeat(vehicle: Vehicle, startup: Startup) -> None:
    session, cfg = vehicle.require_session(), vehicle.config
    deadline = time.monotonic() + cfg.connect_timeout_s
    while True:
        startup.check(f"waiting for the HEARTBEAT of {vehicle.name}")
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
        raise AdapterError(f"{vehicle.name} runs {enum_name('MAV_AUTOPILOT', hb.autopilot)}, "
                           "not ArduPilot")
    if hb.type not in vehicle.profile.mav_types:
        raise AdapterError(
            f"profile {vehicle.profile.name!r} expects {vehicle.profile.type_names()}, but "
            f"{vehicle.name} is {enum_name('MAV_TYPE', hb.type)}: its mode numbers differ; "
            "check `profile`")
    log.info("%s found on %s: %s, mode %s", vehicle.name, session.link,
             enum_name("MAV_TYPE", hb.type), vehicle.profile.mode_name(hb.custom_mode))


def wait_booted(vehicle: Vehicle, startup: Startup) -> None:
    """ArduPilot boots through INITIALISING (MAV_STATE_BOOT) and refuses modes until done."""
    deadline = time.monotonic() + vehicle.config.connect_timeout_s
    if vehicle.booting():
        log.info("waiting for %s to finish booting (INITIALISING)", vehicle.name)
    while vehicle.booting():
        startup.check(f"waiting for {vehicle.name} to finish booting")
        if time.monotonic() > deadline:
            raise AdapterError(f"{vehicle.name} is still booting (INITIALISING) after "
                               f"{vehicle.config.connect_timeout_s:.0f} s")
        time.sleep(0.05)

def read_params(vehicle: Vehicle, accept_radius_m: float | None) -> VehicleParams:
    """Read what decides the vehicle's behaviour; check it against the agent's settings."""
    session, cfg = vehicle.require_session(), vehicle.config
    values = {name: session.get_param(name, timeout_s=cfg.command_timeout_s, retries=1)
              for name in VehicleParams.names(vehicle.profile.name)}
    missing = [n for n, v in values.items() if v is None]
    if missing:
        log.warning("%s did not answer for parameter(s) %s: not checked", vehicle.name,
                    ", ".join(missing))
    params = VehicleParams.of(vehicle.profile.name, values)
    log.info("%s parameters: %s", vehicle.name,
             ", ".join(f"{n} {v:g}" for n, v in values.items() if v is not None))
    if accept_radius_m is not None and params.radius_m is not None \
            and params.radius_m > accept_radius_m:
        params = fix_radius(vehicle, params, accept_radius_m)
    check_failsafes(vehicle, params)
    return params

def fix_radius(vehicle: Vehicle, params: VehicleParams, accept_radius_m: float) -> VehicleParams:
    name, radius_m = params.radius_name, params.radius_m
    if not vehicle.config.set_wp_radius:
        raise AdapterError(
            f"{vehicle.name} has {name} = {radius_m:g} m, more than the agent's accept radius "
            f"{accept_radius_m:g} m: it would stop that far from each waypoint and the agent "
            f"would wait for it in vain; lower {name} (e.g. to {accept_radius_m / 2:g} m), "
            "raise accept_radius_m, or set set_wp_radius = true in [mavlink]")
    new_m = accept_radius_m / 2
    scale = 100 if vehicle.profile.name == "auv" else 1
    vehicle.require_session().set_param(name, new_m * scale,
                                      timeout_s=vehicle.config.command_timeout_s,
                                      retries=vehicle.config.retries)
    log.warning("%s: set %s from %g m to %g m (half the accept radius %g m; set_wp_radius)",
                vehicle.name, name, radius_m, new_m, accept_radius_m)
    return dataclasses.replace(params, radius_m=new_m)

def check_failsafes(vehicle: Vehicle, params: VehicleParams) -> None:
    """Warn about settings that would fight the agent."""
    cfg = vehicle.config
    if params.fs_gcs_enable:
        if params.gcs_sysid is not None and int(params.gcs_sysid) != cfg.source_system:
            log.warning("%s: FS_GCS_ENABLE = %g but MAV_GCS_SYSID = %d is not our "
                        "source_system %d: its GCS failsafe ignores our heartbeats",
                        vehicle.name, params.fs_gcs_enable, params.gcs_sysid, cfg.source_system)
        every_s = cfg.vehicle_speedup / cfg.gcs_heartbeat_hz  # vehicle seconds
        if params.fs_gcs_timeout_s is not None and params.fs_gcs_timeout_s < 3 * every_s:
            log.warning("%s: FS_GCS_TIMEOUT = %g s but our heartbeat comes every %g s of the "
                        "vehicle's time (gcs_heartbeat_hz %g, vehicle_speedup %g): its GCS "
                        "failsafe would fire; raise gcs_heartbeat_hz", vehicle.name,
                        params.fs_gcs_timeout_s, every_s, cfg.gcs_heartbeat_hz,
                        cfg.vehicle_speedup)
    if cfg.upload_fence and (params.fence_action == 0 or not vehicle.profile.fence_acts):
        why = ("FENCE_ACTION = 0" if vehicle.profile.fence_acts else
               f"{vehicle.profile.firmware} takes no action on a fence breach")
        log.warning("%s: %s: a fence breach is only reported, the vehicle carries on; the "
                    "agent's supervision holds it instead", vehicle.name, why)


def report_health(vehicle: Vehicle) -> None:
    """Warn about the sensors the vehicle's SYS_STATUS says are enabled but unhealthy."""
    latest = vehicle.require_session().latest("SYS_STATUS")
    if latest is None:
        log.info("%s sent no SYS_STATUS yet: its sensors' health is not known", vehicle.name)
        return
    m = latest[1]
    bad = m.onboard_control_sensors_present & m.onboard_control_sensors_enabled \
        & ~m.onboard_control_sensors_health
    names = [enum_name("MAV_SYS_STATUS_SENSOR", 1 << bit).removeprefix("MAV_SYS_STATUS_")
             .removeprefix("SENSOR_")
             for bit in range(32) if bad >> bit & 1]
    if names:
        log.warning("%s reports unhealthy sensors: %s", vehicle.name, ", ".join(names))
    else:
        log.info("%s reports its enabled sensors healthy", vehicle.name)


def read_fence_status(vehicle: Vehicle) -> None:
    """Wait briefly for the enabled fence's first FENCE_STATUS: without it a breach that
    chose the vehicle's mode cannot be told at start."""
    deadline = time.monotonic() + FENCE_STATUS_WAIT_S
    while vehicle.fence_status() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    fence = vehicle.fence_status()
    if fence is None:
        log.warning("%s sends no FENCE_STATUS with its fence enabled: a fence breach "
                    "shows only in its system status and texts", vehicle.name)
    else:
        log.info("%s fence status: breach_status %d, breach_count %d (%s)", vehicle.name,
                 fence.breach_status, fence.breach_count,
                 enum_name("FENCE_BREACH", fence.breach_type))


def request_rates(vehicle: Vehicle, rates: dict[str, tuple[int, float]], confirm: bool) -> None:
    for name, (msg_id, hz) in rates.items():
        if hz == 0 or (name == "POSITION_TARGET_GLOBAL_INT" and not confirm):
            continue
        try:
            vehicle.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz,
                          what=f"MAV_CMD_SET_MESSAGE_INTERVAL {name} {hz:g} Hz")
        except CommandRefused as exc:
            log.warning("%s; relying on the vehicle's stream rate parameters (MAVn_*) for it",
                        exc)

def wait_ekf(vehicle: Vehicle, startup: Startup) -> None:
    session, timeout_s = vehicle.require_session(), vehicle.config.ekf_timeout_s
    start = time.monotonic()
    next_log = start
    waited = False
    while not vehicle.ekf_ok():
        waited = True
        startup.check(f"waiting for the EKF of {vehicle.name}")
        now = time.monotonic()
        report = session.latest("EKF_STATUS_REPORT")
        flags = f"flags 0x{report[1].flags:03x}" if report else "no EKF_STATUS_REPORT yet"
        if now - start > timeout_s:
            raise AdapterError(f"{vehicle.name}: EKF has no absolute horizontal position after "
                               f"{timeout_s:.0f} s ({flags}): check its GPS or external "
                               "navigation source")
        if now >= next_log:
            log.info("waiting for the EKF of %s to report an absolute position (%s, %.0f of "
                     "%.0f s)", vehicle.name, flags, now - start, timeout_s)
            next_log = now + _EKF_LOG_EVERY_S
        time.sleep(0.05)
    if waited:  # the wait's end, after its "waiting for the EKF" lines
        log.info("EKF of %s has an absolute position after %.1f s", vehicle.name,
                 time.monotonic() - start)

