"""Robot-agent settings: a TOML file (``robot-agent --config agent.toml``) with flag overrides.

Example::

    robot_id = "r1"
    mission_file = "mission.toml"
    connect = ["tcp/192.168.1.10:7447"]    # node routers; the first reachable is used
    state_dir = "state/r1"
    max_fix_age_s = 5.0                    # older fixes: no deposit, no exchange
    [sim]                                   # the simulated vehicle (adapter = "sim")
    start_x_m = 155.0
    start_y_m = 155.0
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from adapters.mavlink_config import MavlinkConfig
from protocol.config import Frozen, Identifier, TargetSpec
from runtime.settings import ProcessSettings


class SimSettings(Frozen):
    """The simulated vehicle and its target sensor (``adapters.sim``)."""

    start_x_m: float
    start_y_m: float
    speed_m_s: float = Field(default=2.0, gt=0)
    noise_m: float = Field(default=0.0, ge=0)
    time_scale: float = Field(default=1.0, gt=0)
    """Simulated seconds per wall second (realtime clock)."""
    sensor_range_m: float = Field(default=10.0, ge=0)
    targets: list[TargetSpec] = []


class SupervisionSettings(Frozen):
    """Supervision of motion (``robot_agent.supervision``); seconds on the adapter's clock."""

    enabled: bool = True
    min_speed_fraction: float = Field(default=0.2, gt=0, le=1)
    """Over each window the distance to the waypoint must shrink at this fraction of the
    cruise speed."""
    window_s: float = Field(default=20.0, gt=0)
    deadline_factor: float = Field(default=2.0, ge=1)
    """Arrival deadline: this times distance / cruise speed, plus ``grace_s``."""
    grace_s: float = Field(default=20.0, ge=0)
    aoi_slack_m: float = Field(default=5.0, ge=0)
    """How far outside the AOI the vehicle may overshoot before it counts as having left it."""


class AgentConfig(ProcessSettings):
    robot_id: Identifier
    connect: list[str] = Field(min_length=1)
    """Zenoh routers of the node servers, tried in order (client mode)."""
    sim_control: list[str] = []
    """Simulated missions with real links (``swarm-sim mission --network netns``): the
    runner's endpoint for the stepped clock, the step reports and the positions, a second
    session that stays up while the links to the nodes come and go."""
    seed: int = 0
    adapter: Literal["sim", "mavlink"] = "sim"
    sim: SimSettings | None = None
    mavlink: MavlinkConfig | None = None
    """The vehicle over MAVLink (adapter = "mavlink"): see docs/MAVLINK.md."""
    clock: Literal["realtime", "stepped"] = "realtime"
    """``stepped``: take one step per tick of the mission runner's clock (simulation only)."""
    max_steps: int | None = Field(default=None, ge=0)
    """Stop moving after this many steps (waypoints reached) and hold; None: run until SIGTERM.
    Steps count across restarts (the ledger keeps them, :mod:`robot_agent.ledger`)."""
    max_fix_age_s: float = Field(default=5.0, gt=0)
    """A fix older than this (adapter clock) is not trusted: no deposit, no exchange, the agent
    waits for a fresh one. The MAVLink adapter relies on this to hold during GPS/TRN loss."""
    accept_radius_m: float | None = Field(default=None, gt=0)
    """Waypoint acceptance radius; default a quarter cell, at most half the gate radius."""
    supervision: SupervisionSettings = SupervisionSettings()
    """Check that the vehicle goes where it was sent; re-command, then hold and alert."""
    exchange_timeout_s: float = Field(default=3.0, gt=0)
    exchange_attempts: int = Field(default=2, ge=1)
    """Tries per visit when an exchange times out (a refusal is not retried)."""
    poll_s: float = Field(default=0.02, gt=0)
    """Realtime clock: how often to check the vehicle, wall seconds."""
    record_decisions: bool = True
    """Record every law decision (3x3 P_local / P_global): the heaviest record."""
    record_map: bool = True
    """Record the robot's map (foxglove.Grid) after each report."""

    def identity(self) -> tuple[Literal["robot", "node"], str]:
        return "robot", self.robot_id
