"""Configuration of the MAVLink adapter: link, ids, vehicle profile, position source, safety.

A frozen pydantic model that forbids unknown keys, so that it can sit inside the agent's
config file. It imports nothing from pymavlink: message names are checked when the adapter
starts.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

SystemId = Annotated[int, Field(ge=1, le=255)]
ComponentId = Annotated[int, Field(ge=0, le=255)]
Seconds = Annotated[float, Field(gt=0, allow_inf_nan=False)]

DEFAULT_RATES_HZ = {
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 2.0,
    "EKF_STATUS_REPORT": 2.0,
    "POSITION_TARGET_GLOBAL_INT": 2.0,
    "SYSTEM_TIME": 1.0,
    "FENCE_STATUS": 1.0,
    "SYS_STATUS": 1.0,
}
"""Message rates the adapter requests (MAV_CMD_SET_MESSAGE_INTERVAL), again after a reboot; 0
leaves a rate alone. SYSTEM_TIME shows reboots (its time since boot goes backwards);
FENCE_STATUS (sent while the fence is enabled) shows a breach, which Rover reports neither in
its system status nor in a text; SYS_STATUS the health of the vehicle's sensors."""


class MavlinkConfig(BaseModel):
    """How to reach one ArduPilot vehicle and how to drive it.

    :param connection: as in MAVProxy/QGroundControl: ``udpin:0.0.0.0:14550`` (listen),
        ``udpout:192.168.2.2:14550`` (send to), ``tcp:127.0.0.1:5760`` (connect, SITL),
        ``tcpin:0.0.0.0:5760`` (listen), or a serial device ``/dev/ttyUSB0`` with an
        optional baud rate ``/dev/ttyUSB0:57600`` (``,57600`` works too).
    :param baud: serial baud rate when ``connection`` names none.
    :param target_system: the vehicle's MAV_SYSID (SYSID_THISMAV in older firmware).
    :param target_component: the autopilot's component id (1 for ArduPilot).
    :param source_system: our system id; ArduPilot's GCS failsafe counts only heartbeats from
        MAV_GCS_SYSID (SYSID_MYGCS in older firmware; 255 by default).
    :param source_component: our component id (190 = MAV_COMP_ID_MISSIONPLANNER, like a GCS;
        191 = MAV_COMP_ID_ONBOARD_COMPUTER for a companion computer).
    :param profile: ``usv`` (ArduPilot Rover, boat frame) or ``auv`` (ArduSub).
    :param depth_m: AUV cruise depth, used when a waypoint carries no depth.
    :param position_source: ``gps`` (the autopilot's GLOBAL_POSITION_INT) or ``trn``
        (terrain-referenced estimates on Zenoh, see ``adapters.trn``).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    connection: str = Field(min_length=1)
    baud: int = Field(default=57600, gt=0)
    target_system: SystemId = 1
    target_component: ComponentId = 1
    source_system: SystemId = 255
    source_component: ComponentId = 190
    profile: Literal["usv", "auv"] = "usv"
    depth_m: float = Field(default=0.0, ge=0, allow_inf_nan=False)
    position_source: Literal["gps", "trn"] = "gps"
    trn_to_autopilot: bool = False
    """With ``position_source = "trn"``: forward each estimate to the autopilot as GPS_INPUT,
    its absolute position where it has no GPS (an AUV below the surface); the vehicle needs
    GPS1_TYPE 14 and EK3_SRC1_POSXY 3 (``adapters.mavlink_nav``, checked at start)."""

    max_fix_age_s: Seconds = 5.0
    """A fix older than this (the vehicle's seconds) is logged as stale. The agent judges trust by its own
    ``max_fix_age_s`` (no deposit, no exchange): keep the two equal."""
    default_accuracy_m: float = Field(default=5.0, gt=0, allow_inf_nan=False)
    """Accuracy claimed for a GPS fix when GPS_RAW_INT gives neither h_acc nor a usable HDOP."""
    gps_uere_m: float = Field(default=3.0, gt=0, allow_inf_nan=False)
    """User-equivalent range error: accuracy = HDOP * this, when the receiver reports no h_acc."""

    connect_timeout_s: Seconds = 30.0
    """How long start() waits for the vehicle's first HEARTBEAT (and a TCP link to connect)."""
    heartbeat_timeout_s: Seconds = 3.0
    """No HEARTBEAT for this long: the vehicle is not commandable until one arrives."""
    ekf_timeout_s: Seconds = 120.0
    """How long start() waits for the EKF's absolute horizontal position after boot."""
    command_timeout_s: Seconds = 1.0
    """Wait for a COMMAND_ACK (or a mission reply) this long before resending."""
    retries: int = Field(default=4, ge=0, le=20)
    """Resends of a command or mission message before giving up."""

    gcs_heartbeat_hz: float = Field(default=1.0, gt=0, le=50, allow_inf_nan=False)
    """Our HEARTBEAT rate, wall time. The vehicle's GCS failsafe runs on its own clock: SITL at
    ``--speedup N`` sees N times fewer per simulated second, so raise this with it."""
    vehicle_speedup: float = Field(default=1.0, gt=0, allow_inf_nan=False)
    """The vehicle's seconds per wall second (SITL's ``--speedup``; 1 for a real vehicle): the
    adapter's clock runs at this rate, so that fix ages (``max_fix_age_s``) and the agent's
    supervision are in the vehicle's seconds; FS_GCS_TIMEOUT is checked against
    ``gcs_heartbeat_hz`` with it at start."""
    handover_modes: list[str] | None = None
    """Modes the agent takes control from at start (switching to GUIDED), e.g. MANUAL or HOLD
    after an operator armed; never while a failsafe is active. From any other mode it waits
    for an operator to select GUIDED. None: MANUAL and HOLD (ArduSub: MANUAL and POSHOLD)."""
    set_wp_radius: bool = False
    """If the vehicle's WP_RADIUS (ArduSub WPNAV_RADIUS) exceeds the agent's accept radius, set
    it to half that radius instead of refusing to start."""
    cruise_speed_m_s: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    """Transit speed for arrival deadlines; None: the vehicle's WP_SPEED / CRUISE_SPEED
    (ArduSub WPNAV_SPEED)."""
    allow_arming: bool = False
    """Arm a disarmed vehicle at start. Off by default: an operator arms it."""
    set_guided: bool = True
    """Switch to GUIDED at start. Never done again once an operator has left GUIDED."""
    upload_fence: bool = True
    """Upload the AOI as an inclusion fence, verify it by reading it back, and enable it
    persistently (FENCE_ENABLE = 1); again after every reboot of the autopilot."""
    fence_margin_m: float = Field(default=0.0, ge=0, allow_inf_nan=False)
    """Grow the uploaded fence beyond the AOI by this much (holes shrink by as much)."""
    confirm_targets: bool | None = None
    """Check that the vehicle took each position target (POSITION_TARGET_GLOBAL_INT echo);
    None: by profile (Rover echoes its target, ArduSub does not)."""
    rates_hz: dict[str, float] = Field(default_factory=lambda: dict(DEFAULT_RATES_HZ))

    @field_validator("rates_hz")
    @classmethod
    def _rates(cls, v: dict[str, float]) -> dict[str, float]:
        for name, hz in v.items():
            if not name.isupper() or not (math.isfinite(hz) and hz >= 0):
                raise ValueError(f"{name}={hz}: want an upper-case message name and Hz >= 0")
        return v

    @model_validator(mode="after")
    def _trn_to_autopilot(self) -> MavlinkConfig:
        if self.trn_to_autopilot and self.position_source != "trn":
            raise ValueError("trn_to_autopilot needs position_source = 'trn'")
        return self
