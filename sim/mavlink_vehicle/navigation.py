"""Where the vehicle's position comes from: the EKF's sources (a GPS receiver, GPS_INPUT from
a companion computer, dead reckoning), which decide whether ArduPilot takes GUIDED at all. The
estimates sent as GPS_INPUT come from the payload's TRN estimator (``payload``)."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from adapters.mavlink_session import Profile
    from sim.mavlink_vehicle.config import VehicleConfig

log = logging.getLogger(__package__)

GPS_TYPE_MAVLINK = 14
"""GPS1_TYPE: the GPS is GPS_INPUT from a companion computer."""
GPS_TIMEOUT_S = 4.0
"""Simulated seconds without a fix after which ArduPilot's GPS driver reports none."""


class Vehicle(Protocol):
    """What navigation reads of the vehicle (``state.VehicleState`` has it)."""

    config: VehicleConfig
    profile: Profile
    params: dict[str, float]
    depth_m: float


class Navigation:
    """Where the EKF's absolute position comes from (the package docstring, "Position"): the
    GPS receiver, or GPS_INPUT with GPS1_TYPE 14; dead reckoning for a while without either."""

    def __init__(self, sim: Vehicle) -> None:
        self.sim = sim
        self.last_aided_s: float | None = None
        """Simulated time of the latest position the EKF fused."""
        self.input_s: float | None = None
        self.input_accuracy_m = 0.0
        self.inputs = 0

    def _param(self, name: str) -> int:
        return int(self.sim.params[name])

    def fix(self, now_s: float) -> bool:
        """Whether the GPS (receiver or GPS_INPUT) has a fix now."""
        if self._param("GPS1_TYPE") == GPS_TYPE_MAVLINK:
            return self.input_s is not None and now_s - self.input_s <= GPS_TIMEOUT_S
        return self.sim.profile.name != "auv" or self.sim.depth_m <= self.sim.config.gps_max_depth_m

    def aided(self, now_s: float) -> bool:
        return self._param("EK3_SRC1_POSXY") == 3 and self.fix(now_s)

    def step(self, now_s: float) -> None:
        if self.aided(now_s):
            self.last_aided_s = now_s

    def has_position(self, now_s: float) -> bool:
        return self.aided(now_s) or (self.last_aided_s is not None and
                                     now_s - self.last_aided_s <= self.sim.config.dead_reckoning_s)

    def gps_input(self, msg, now_s: float) -> None:
        if self._param("GPS1_TYPE") != GPS_TYPE_MAVLINK or msg.fix_type < 3:
            return  # ArduPilot's MAVLink GPS driver runs only with GPS1_TYPE 14
        self.input_s, self.input_accuracy_m = now_s, float(msg.horiz_accuracy)
        self.inputs += 1
        if self.inputs == 1:
            log.info("GPS_INPUT: first fix (%.1f m)", msg.horiz_accuracy)
        self.step(now_s)

    def h_acc_m(self, receiver_m: float) -> float:
        if self._param("GPS1_TYPE") == GPS_TYPE_MAVLINK:
            return self.input_accuracy_m
        return receiver_m
