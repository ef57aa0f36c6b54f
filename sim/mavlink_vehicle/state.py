"""What every concern of the vehicle shares: its state, declared here once (``Simulator``
gives it its first values), the two clocks, and the link it sends and receives on. The link's
faults (an outage, a lossy radio, dropped messages) act here, so that every concern's
messages suffer them alike."""

from __future__ import annotations

import logging
import random
import time
from collections import Counter
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from shapely.geometry.base import BaseGeometry

from adapters.mavlink_link import Link
from adapters.mavlink_session import Profile
from protocol.geo import LocalFrame
from sim.mavlink_vehicle.config import VehicleConfig

if TYPE_CHECKING:
    from sim.mavlink_vehicle.mission_protocol import Upload
    from sim.mavlink_vehicle.navigation import Navigation
    from sim.mavlink_vehicle.payload import Payload

log = logging.getLogger(__package__)

STREAMS = ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "EKF_STATUS_REPORT", "POSITION_TARGET_GLOBAL_INT",
           "SYSTEM_TIME", "FENCE_STATUS", "SYS_STATUS")
DEFAULT_INTERVAL_S = 1.0
"""Every stream's interval after boot (the MAVn_* rates), wall seconds."""


class VehicleState:
    """The vehicle as each concern sees it. Positions are local metres from where it booted
    first, velocities over ground in m/s of simulated time."""

    config: VehicleConfig
    profile: Profile
    frame: LocalFrame
    params: dict[str, float]
    param_names: list[str]
    mav: mavlink.MAVLink
    """Encodes what the vehicle sends; a new one at each boot, as its sequence restarts."""
    parser: mavlink.MAVLink
    rng: random.Random
    link: Link
    # the vehicle
    x_m: float
    y_m: float
    depth_m: float
    heading_rad: float
    vx: float
    vy: float
    wind: tuple[float, float]
    current: tuple[float, float]
    mode: int
    armed: bool
    target: tuple[float, float, float] | None
    target_e7: tuple[int, int]
    reached: bool
    nav: Navigation
    # the fence
    fence: list
    fence_enabled: bool
    breached: bool
    breach_count: int  # since boot (FENCE_STATUS)
    _fence_area: tuple[int, BaseGeometry] | None  # (id of the fence list, area)
    upload: Upload | None
    # the GCS failsafe
    gcs_failsafe: bool
    last_gcs_s: float | None  # simulated time of the last GCS heartbeat
    # boot, clocks and message rates
    booting: bool
    booted: float  # monotonic time of the latest boot
    start: float  # monotonic time the simulation started
    intervals: dict[str, float]  # wall seconds between a stream's messages
    next_send: dict[str, float]  # wall time each stream (and HEARTBEAT) is due
    # faults
    heartbeat_on: bool
    link_on: bool
    ekf_lost: bool
    denied: set[int]
    unhealthy: int  # SYS_STATUS sensor bits reported unhealthy
    drop_out: Counter[str]
    drop_in: Counter[str]
    fence_nack: int | None
    schedule: list[tuple[float, str]]
    payload: Payload | None

    # time

    def sim_s(self) -> float:
        """Simulated seconds since boot (SYSTEM_TIME's time_boot_ms)."""
        return (time.monotonic() - self.booted) * self.config.speedup

    def wall_s(self) -> float:
        return time.monotonic() - self.start

    def ekf_ready(self) -> bool:
        return (not self.ekf_lost and not self.booting and self.sim_s() >= self.config.ekf_delay_s
                and self.nav.has_position(self.sim_s()))

    # sending

    def send(self, msg: mavlink.MAVLink_message) -> None:
        name = msg.get_type()
        if not self.link_on or self._lost():
            return
        if self.drop_out[name] > 0:
            self.drop_out[name] -= 1
            log.info("fault: dropped outgoing %s", name)
            return
        self.link.send(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def _lost(self) -> bool:
        return self.config.loss > 0 and self.rng.random() < self.config.loss

    def text(self, severity: int, text: str) -> None:
        log.info("statustext: %s", text)
        self.send(self.mav.statustext_encode(severity, text.encode()[:50]))

    # receiving

    def receive(self, data: bytes) -> None:
        for msg in self.parser.parse_buffer(data) or ():
            name = msg.get_type()
            if name == "BAD_DATA" or not self.link_on or self._lost():
                continue
            if self.drop_in[name] > 0:
                self.drop_in[name] -= 1
                log.info("fault: ignored incoming %s", name)
                continue
            if getattr(msg, "target_system", self.mav.srcSystem) not in (0, self.mav.srcSystem):
                continue
            handler = getattr(self, f"on_{name.lower()}", None)
            if handler is not None:
                handler(msg)
