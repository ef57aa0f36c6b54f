"""A simulated vehicle behind the ``VehicleAdapter`` protocol: kinematic (straight at constant
speed toward the last waypoint, stopping on it), with optional Gaussian noise on the fixes it
reports and a target sensor that sees the scenario's static targets within a range of the
track it drove. Its clock is passed in: scaled wall time, or a stepped mission clock.

A hold stops it and leaves it not commandable until :meth:`SimVehicle.hand_back`, an
operator's hand-back, as the adapter protocol says."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np

from adapters.base import AdapterError, Detection, PositionFix, Startup, VehicleStatus, Waypoint
from adapters.range_sensor import KnownTarget, RangeSensor
from protocol.records import HoldKind

SimTarget = KnownTarget
"""A target of the simulated vehicle's sensor."""


class ScaledClock:
    """``time_scale`` simulated seconds per wall second, from 0 at creation."""

    def __init__(self, time_scale: float, monotonic: Callable[[], float]) -> None:
        self.time_scale = time_scale
        self._monotonic = monotonic
        self._t0 = monotonic()

    def __call__(self) -> float:
        return (self._monotonic() - self._t0) * self.time_scale


class SimVehicle:
    """A real :class:`adapters.base.VehicleAdapter` for simulated missions and tests.

    :param clock: seconds of simulated time (the adapter's clock, :meth:`now_s`).
    :param noise_m: one-sigma Gaussian error added to each reported fix (not to the track).
    :param sensor_range_m: a target within this distance of the track is detected, once.
    """

    def __init__(self, *, start_x_m: float, start_y_m: float, speed_m_s: float,
                 clock: Callable[[], float], noise_m: float = 0.0, seed: int = 0,
                 targets: Iterable[SimTarget] = (), sensor_range_m: float = 0.0,
                 depth_m: float = 0.0) -> None:
        if not (speed_m_s > 0 and math.isfinite(speed_m_s)):
            raise AdapterError(f"speed_m_s={speed_m_s!r}: must be a positive speed")
        self.x_m, self.y_m = float(start_x_m), float(start_y_m)
        self.speed_m_s = speed_m_s
        self.depth_m = depth_m
        self.noise_m = noise_m
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._sensor = RangeSensor(targets, sensor_range_m)
        self._new: list[Detection] = []
        self._goal: tuple[float, float] | None = None
        self._t = 0.0
        self._started = False
        self._held = ""  # why supervision held it, until an operator hands it back
        self._pending: tuple[float, float] | None = None  # a waypoint given while held

    def start(self, startup: Startup | None = None) -> None:
        if startup is not None:
            startup.check("starting the simulated vehicle")
        self._t = self._clock()
        self._started = True
        self._sense(self.x_m, self.y_m)

    def close(self) -> None:
        self._started = False

    def now_s(self) -> float:
        return self._clock()

    def take_control(self) -> VehicleStatus:
        return self.status()

    def status(self) -> VehicleStatus:
        if not self._started:
            return VehicleStatus(commandable=False, reason="not started", hold=HoldKind.LINK)
        if self._held:
            return VehicleStatus(commandable=False, reason=f"held: {self._held}",
                                 hold=HoldKind.SUPERVISION)
        return VehicleStatus(commandable=True)

    def position(self) -> PositionFix | None:
        if not self._started:
            return None
        self._advance()
        dx, dy = self._rng.normal(0.0, self.noise_m, 2) if self.noise_m > 0 else (0.0, 0.0)
        return PositionFix(x_m=self.x_m + dx, y_m=self.y_m + dy, depth_m=self.depth_m,
                           accuracy_m=self.noise_m, time_s=self._t, source="sim")

    def goto(self, waypoint: Waypoint) -> None:
        if not self._started:
            raise AdapterError("goto before start()")
        self._advance()
        self.depth_m = waypoint.depth_m
        if self._held:  # kept for the hand-back, as a real vehicle's adapter keeps it
            self._pending = (waypoint.x_m, waypoint.y_m)
            return
        self._goal = (waypoint.x_m, waypoint.y_m)

    def detections(self) -> list[Detection]:
        self._advance()
        out, self._new = self._new, []
        return out

    def hold(self, reason: str) -> None:
        self._advance()
        self._pending, self._goal = self._goal, None
        self._held = reason or "held"

    def hand_back(self) -> None:
        """An operator hands the held vehicle back: it drives to the waypoint in hand."""
        self._advance()
        self._held = ""
        self._goal, self._pending = self._pending, None

    def cruise_speed_m_s(self) -> float:
        return self.speed_m_s

    def _advance(self) -> None:
        now = self._clock()
        dt, self._t = max(0.0, now - self._t), now
        if self._goal is None or dt == 0.0:
            return
        gx, gy = self._goal
        dist = math.hypot(gx - self.x_m, gy - self.y_m)
        step = min(dist, self.speed_m_s * dt)
        if dist > 0:
            x0, y0 = self.x_m, self.y_m
            self.x_m += (gx - x0) * step / dist
            self.y_m += (gy - y0) * step / dist
            self._sense(x0, y0)
        if step >= dist:
            self._goal = None

    def _sense(self, x0: float, y0: float) -> None:
        """Detect every unseen target within range of the segment just driven."""
        self._new.extend(Detection(target_id=t.target_id, x_m=t.x_m, y_m=t.y_m, time_s=self._t)
                         for t in self._sensor.sense(x0, y0, self.x_m, self.y_m))
