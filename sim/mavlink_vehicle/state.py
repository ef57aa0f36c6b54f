"""What every concern of the vehicle shares: its state, declared here once (``Simulator``
gives it its first values), the two clocks, and the channels it sends and receives on. The
link's faults (an outage, a lossy radio, dropped messages) act here, so that every concern's
messages suffer them alike."""

from __future__ import annotations

import logging
import random
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from shapely.geometry.base import BaseGeometry

from adapters.mavlink_link import Link
from adapters.mavlink_session import Profile
from protocol.geo import LocalFrame
from sim.mavlink_vehicle.config import VehicleConfig

if TYPE_CHECKING:
    from sim.mavlink_vehicle.navigation import Navigation
    from sim.mavlink_vehicle.payload import Payload

log = logging.getLogger(__package__)

STREAMS = ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "EKF_STATUS_REPORT", "POSITION_TARGET_GLOBAL_INT",
           "SYSTEM_TIME", "FENCE_STATUS", "SYS_STATUS")
DEFAULT_INTERVAL_S = 1.0
"""Every stream's interval after boot (the MAVn_* rates), wall seconds."""


@dataclass(eq=False)
class Channel:
    """One MAVLink channel (a serial port of ArduPilot's): its link, its own parser (each link
    is a byte stream of its own), its own packet sequence and message rates, as ArduPilot keeps
    them per channel, so that a second GCS's rate requests leave the agent's alone."""

    link: Link
    parser: mavlink.MAVLink = field(default_factory=lambda: _parser())
    seq: int = 0
    intervals: dict[str, float] = field(default_factory=dict)
    """Wall seconds between a stream's messages."""
    next_send: dict[str, float] = field(default_factory=dict)
    """Wall time each stream (and HEARTBEAT) is due."""


def _parser() -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return parser


@dataclass
class Upload:
    """A fence upload in progress (``mission_protocol``)."""

    count: int
    peer: tuple[int, int]
    channel: Channel | None
    """Where the uploader is: the vehicle's re-asks go there."""
    items: list = field(default_factory=list)
    last_request: float = 0.0
    last_item: float = 0.0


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
    rng: random.Random
    channels: list[Channel]
    """The first is the one the simulation waits for (SITL's SERIAL0)."""
    replying: Channel | None
    """The channel of the message being handled: where its answers go."""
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

    @property
    def link(self) -> Link:
        """The first channel's link."""
        return self.channels[0].link

    # sending

    def send(self, msg: mavlink.MAVLink_message, channel: Channel | None = None) -> None:
        """Send on ``channel``; else an answer goes where its request came from and the rest
        to every channel. Texts go to every channel, as ArduPilot's do."""
        name = msg.get_type()
        if channel is None and name != "STATUSTEXT":
            channel = self.replying
        for chan in self.channels if channel is None else [channel]:
            if not chan.link.connected or not self.link_on or self._lost():
                continue
            if self.drop_out[name] > 0:
                self.drop_out[name] -= 1
                log.info("fault: dropped outgoing %s", name)
                continue
            self.mav.seq = chan.seq
            chan.link.send(msg.pack(self.mav))
            chan.seq = (chan.seq + 1) % 256

    def _lost(self) -> bool:
        return self.config.loss > 0 and self.rng.random() < self.config.loss

    def text(self, severity: int, text: str) -> None:
        log.info("statustext: %s", text)
        self.send(self.mav.statustext_encode(severity, text.encode()[:50]))

    # receiving

    def receive(self, channel: Channel, data: bytes) -> None:
        for msg in channel.parser.parse_buffer(data) or ():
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
                self.replying = channel
                try:
                    handler(msg)
                finally:
                    self.replying = None
