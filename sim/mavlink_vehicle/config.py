"""The vehicle's settings as one typed value, built once from the command line (``cli``) or
directly by a test or the mission runner."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from adapters.range_sensor import KnownTarget


@dataclass(frozen=True, kw_only=True)
class VehicleConfig:
    """What a simulated vehicle is started with, typed, so that a test or the mission runner
    can build a :class:`Simulator` without argparse. Each field is the command-line option of
    that name (``speed_m_s`` is ``--speed-m-s``, described by ``--help``), with its default;
    the options written as text (E,N; NAME=VALUE; TYPE[:N]; T:COMMAND; ID:X:Y) are parsed."""

    listen: str
    serial_ports: bool = True
    """With a ``tcpin`` listen port P, also serve P+2 and P+3, as SITL does."""
    profile: str = "usv"
    system_id: int = 1
    component_id: int = 1
    lat: float = 41.934899
    lon: float = 123.653555
    speed_m_s: float = 1.5
    vertical_speed_m_s: float = 0.5
    response_s: float = 1.0
    max_water_speed_m_s: float = 0.0
    wind: tuple[float, float] = (0.0, 0.0)
    """(east, north) m/s of drift, as ``current``."""
    current: tuple[float, float] = (0.0, 0.0)
    speedup: float = 1.0
    mode: str | None = None
    armed: bool = False
    boot_s: float = 2.0
    heartbeat_hz: float = 1.0
    ekf_delay_s: float = 0.0
    h_acc_m: float = 2.0
    gps_max_depth_m: float = 0.5
    dead_reckoning_s: float = 10.0
    param: Mapping[str, float] = field(default_factory=dict)
    """A parameter's value at boot, by name."""
    mission_request: str = "request"
    mission_retry_s: float = 1.0
    max_fence_items: int = 100
    deny: tuple[str, ...] = ()
    prearm_failure: str | None = None
    drop_out: Mapping[str, int] = field(default_factory=dict)
    """How many of the next outgoing messages of each type to drop; ``drop_in`` incoming."""
    drop_in: Mapping[str, int] = field(default_factory=dict)
    loss: float = 0.0
    fence_nack: str | None = None
    at: tuple[tuple[float, str], ...] = ()
    """(wall seconds after the start, control command)."""
    control: bool = True
    zenoh_connect: tuple[str, ...] = ()
    mission: str | None = None
    robot_id: str | None = None
    mission_origin: tuple[float, float] = (0.0, 0.0)
    target: tuple[KnownTarget, ...] = ()
    sensor_range_m: float = 10.0
    trn_hz: float = 0.0
    trn_accuracy_m: float = 2.0
    trn_noise_m: float = 0.0
    seed: int = 0
