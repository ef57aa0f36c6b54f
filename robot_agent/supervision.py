"""Supervision of motion: is the vehicle still going to the waypoint it took? Pure: no I/O,
the caller passes times (the adapter's clock) and positions (mission-local metres).

ArduPilot echoing a waypoint does not mean the vehicle gets there: Rover counts a target
reached inside WP_RADIUS and stops driving, an undriven boat drifts with wind and tide
(docs/MAVLINK.md, "ArduPilot as measured"), a failing thruster or a foul current slows it. A :class:`Leg`
judges one waypoint's leg, from when it was commanded, on three counts:

- the vehicle stays inside the AOI (grown by ``aoi_slack_m``: overshoot at the edge cells),
  judged from one ``window_s`` after the leg (re)started: a vehicle commanded again from
  outside gets that long to come back;
- it arrives before a deadline ``deadline_factor * d0 / v + grace_s`` from the distance
  ``d0`` at the command and the cruise speed ``v``;
- the distance shrinks: over every ``window_s`` by at least ``min_speed_fraction * v *
  window_s`` (a plausible speed), unless it is already within ``near_m`` of the waypoint.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import shapely
from shapely.geometry import Point
from shapely.geometry.base import BaseGeometry


@dataclass(frozen=True)
class LegSlack:
    """How much slack the supervision gives; seconds on the adapter's clock."""

    min_speed_fraction: float = 0.2
    window_s: float = 20.0
    deadline_factor: float = 2.0
    grace_s: float = 20.0
    aoi_slack_m: float = 5.0


@functools.lru_cache(maxsize=4)
def supervised_area(aoi: BaseGeometry, slack_m: float) -> BaseGeometry:
    """The AOI grown by ``slack_m``, prepared for point tests. Built once per mission, not
    once per leg: a buffer costs ~70 us (far more under load), a leg is one stepped tick."""
    area = aoi.buffer(slack_m) if slack_m > 0 else aoi
    shapely.prepare(area)
    return area


class Leg:
    """One waypoint's leg: started at ``t_s`` from ``(x_m, y_m)``; restart it when the vehicle
    is commanded again (re-command, operator's hand-back)."""

    def __init__(self, goal_xy_m: tuple[float, float], accept_radius_m: float,
                 cruise_m_s: float, aoi: BaseGeometry, limits: LegSlack) -> None:
        self.goal = goal_xy_m
        self.accept_radius_m = accept_radius_m
        self.cruise_m_s = cruise_m_s
        self.limits = limits
        self.area = supervised_area(aoi, limits.aoi_slack_m)
        self.near_m = 2 * accept_radius_m
        self.started_s: float | None = None
        self.deadline_s = math.inf
        self._window: tuple[float, float] | None = None  # (time, distance) at the window start
        self._area_from_s = math.inf  # the AOI is judged from then on

    def distance_m(self, x_m: float, y_m: float) -> float:
        return math.hypot(x_m - self.goal[0], y_m - self.goal[1])

    def restart(self, t_s: float, x_m: float, y_m: float) -> None:
        d0 = self.distance_m(x_m, y_m)
        self.started_s = t_s
        self.deadline_s = t_s + self.limits.deadline_factor * d0 / self.cruise_m_s \
            + self.limits.grace_s
        self._window = (t_s, d0)
        self._area_from_s = t_s + self.limits.window_s

    @property
    def started(self) -> bool:
        return self.started_s is not None

    def check(self, t_s: float, x_m: float, y_m: float) -> str | None:
        """Why the leg failed at ``t_s`` with the vehicle at ``(x_m, y_m)``, or None if fine."""
        if self._window is None or self.started_s is None:
            self.restart(t_s, x_m, y_m)
            return None
        lim, d = self.limits, self.distance_m(x_m, y_m)
        if t_s >= self._area_from_s and not self.area.covers(Point(x_m, y_m)):
            return (f"outside the AOI at ({x_m:.1f}, {y_m:.1f}) m, {d:.0f} m from the waypoint "
                    f"({self.goal[0]:.1f}, {self.goal[1]:.1f})")
        if t_s > self.deadline_s:
            return (f"not at the waypoint ({self.goal[0]:.1f}, {self.goal[1]:.1f}) after "
                    f"{t_s - self.started_s:.0f} s (deadline from the distance at "
                    f"{self.cruise_m_s:g} m/s), still {d:.1f} m away")
        t0, d0 = self._window
        if t_s - t0 >= lim.window_s:
            want_m = lim.min_speed_fraction * self.cruise_m_s * (t_s - t0)
            if d > self.near_m and d0 - d < want_m:
                return (f"no progress to the waypoint ({self.goal[0]:.1f}, {self.goal[1]:.1f}): "
                        f"{d0:.1f} m -> {d:.1f} m in {t_s - t0:.0f} s, want at least "
                        f"{want_m:.1f} m closer")
            self._window = (t_s, d)
        return None
