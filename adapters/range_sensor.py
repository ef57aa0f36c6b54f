"""A target sensor of a given range, for simulated and rehearsed vehicles: every static target
within ``range_m`` of the track is detected, once. Pure: no clock, no I/O."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class KnownTarget:
    """A static target at a known position, mission-local metres."""

    target_id: str
    x_m: float
    y_m: float


def segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance from point P to the segment AB."""
    vx, vy = bx - ax, by - ay
    seg2 = vx * vx + vy * vy
    u = 0.0 if seg2 == 0 else max(0.0, min(1.0, ((px - ax) * vx + (py - ay) * vy) / seg2))
    return math.hypot(px - (ax + u * vx), py - (ay + u * vy))


class RangeSensor:
    """Sees each target within ``range_m`` of the segments it is shown, the first time."""

    def __init__(self, targets: Iterable[KnownTarget], range_m: float) -> None:
        self.targets = list(targets)
        self.range_m = range_m
        self.seen: set[str] = set()

    def sense(self, x0: float, y0: float, x1: float, y1: float) -> list[KnownTarget]:
        """The targets first seen while moving from (x0, y0) to (x1, y1)."""
        new = [t for t in self.targets if t.target_id not in self.seen
               and segment_distance(t.x_m, t.y_m, x0, y0, x1, y1) <= self.range_m]
        self.seen.update(t.target_id for t in new)
        return new
