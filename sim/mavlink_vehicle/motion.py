"""How the vehicle moves and what stops it: driving toward the target with the overshoot and
drift of a real hull, the fence's area and Rover's avoidance short of it, and the mode changes
that a fence breach or a lost GCS force, on the simulator's own clock."""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry

from sim.mavlink_vehicle.boot import Boot

log = logging.getLogger(__package__)


class Motion(Boot):
    """Motion, the fence and the failsafes; a boot ends here, once its time is up."""

    # modes

    def change_mode(self, mode: int, why: str) -> None:
        if mode != self.mode and self.breached and why in ("GCS", "operator"):
            self.text(mavlink.MAV_SEVERITY_INFO, "Manual recovery started")  # AC_Fence's
        if mode != self.mode:
            log.info("mode %s -> %s (%s)", self.profile.mode_name(self.mode),
                     self.profile.mode_name(mode), why)
            self.target, self.reached = None, False  # entering GUIDED holds position
            if mode == self._rtl_mode():
                self.target = (0.0, 0.0, 0.0)  # home: where it booted first
        self.mode = mode

    def _rtl_mode(self) -> int:
        return mavlink.ROVER_MODE_RTL if self.profile.name == "usv" else mavlink.SUB_MODE_SURFACE

    def _hold_mode(self) -> int:
        return mavlink.ROVER_MODE_HOLD if self.profile.name == "usv" else mavlink.SUB_MODE_POSHOLD

    # the fence

    def fence_area(self) -> BaseGeometry:
        """Inside every inclusion polygon and outside every exclusion polygon."""
        if self._fence_area is not None and self._fence_area[0] == id(self.fence):
            return self._fence_area[1]
        area: BaseGeometry | None = None
        holes: list[BaseGeometry] = []
        i = 0
        while i < len(self.fence):
            ring = self.fence[i:i + max(1, int(self.fence[i].param1))]
            i += len(ring)
            if ring[0].command not in (mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                       mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
                continue
            xs, ys = self.frame.to_local([v.y / 1e7 for v in ring], [v.x / 1e7 for v in ring])
            polygon = Polygon(zip(xs, ys, strict=True)) if len(ring) >= 3 else Polygon()
            if ring[0].command == mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION:
                area = polygon if area is None else area.intersection(polygon)
            else:
                holes.append(polygon)
        area = (area if area is not None else Polygon([(-1e9, -1e9), (1e9, -1e9), (1e9, 1e9),
                                                      (-1e9, 1e9)]))
        for hole in holes:
            area = area.difference(hole)
        self._fence_area = (id(self.fence), area)
        return area

    def inside_fence(self, x: float, y: float) -> bool:
        return self.fence_area().contains(Point(x, y))

    def avoidance_stop(self, tx: float, ty: float) -> tuple[float, float]:
        """Where Rover's avoidance (AVOID_ENABLE) stops a boat driven toward ``(tx, ty)``:
        FENCE_MARGIN inside the fence on the way there, or the target itself."""
        if (self.profile.name != "usv" or not self.params.get("AVOID_ENABLE")
                or not self.fence_active()):
            return tx, ty
        inner = self.fence_area().buffer(-self.params["FENCE_MARGIN"])
        here = Point(self.x_m, self.y_m)
        if inner.covers(Point(tx, ty)):
            return tx, ty
        if not inner.covers(here):
            return self.x_m, self.y_m  # within the margin already: no further out
        way = LineString([(self.x_m, self.y_m), (tx, ty)]).intersection(inner)
        parts = getattr(way, "geoms", [way])
        for part in parts:
            if part.distance(here) < 1e-6 and isinstance(part, LineString):
                ends = [Point(c) for c in part.coords]
                far = max(ends, key=lambda p: p.distance(here))
                return far.x, far.y
        return self.x_m, self.y_m

    def fence_active(self) -> bool:
        return self.fence_enabled and bool(self.fence)

    # motion

    def driving(self) -> bool:
        return (self.armed and self.target is not None and not self.reached
                and self.mode in (self.profile.guided, self._rtl_mode()))

    def radius_m(self) -> float:
        if self.profile.name == "auv":
            return self.params["WPNAV_RADIUS"] / 100
        return self.params["WP_RADIUS"]

    def step(self, dt_s: float) -> None:
        """Advance ``dt_s`` wall seconds (``speedup`` times as much simulated time)."""
        if self.booting:
            if self.sim_s() >= self.config.boot_s:
                self.finish_boot()
            return
        dt = dt_s * self.config.speedup
        drift = (self.wind[0] + self.current[0], self.wind[1] + self.current[1])
        want = drift
        if self.driving():
            assert self.target is not None
            tx, ty, tdepth = self.target
            sx, sy = self.avoidance_stop(tx, ty) if self.mode == self.profile.guided else (tx, ty)
            dx, dy = tx - self.x_m, ty - self.y_m
            dist = math.hypot(dx, dy)
            short = math.hypot(sx - self.x_m, sy - self.y_m)
            if (sx, sy) != (tx, ty):  # avoidance: slows to stop short of the fence
                want = (0.0, 0.0) if short < 1e-6 else self._driven_velocity(
                    (sx - self.x_m) / short, (sy - self.y_m) / short, drift,
                    min(self.config.speed_m_s, short / max(self.config.response_s, 0.1)))
            elif dist <= self.radius_m():
                self.reached = True  # Rover: reached, stop driving, report the loiter point
                lon, lat = self.frame.to_wgs84(self.x_m, self.y_m)
                self.target_e7 = (round(lat * 1e7), round(lon * 1e7))
                log.info("reached the target within %.1f m: undriven", self.radius_m())
            else:
                want = self._driven_velocity(dx / dist, dy / dist, drift)
                self.heading_rad = math.atan2(dx, dy)
            dz = tdepth - self.depth_m
            self.depth_m += math.copysign(min(abs(dz), self.config.vertical_speed_m_s * dt), dz)
        gain = 1.0 - math.exp(-dt / self.config.response_s) if self.config.response_s > 0 else 1.0
        self.vx += (want[0] - self.vx) * gain
        self.vy += (want[1] - self.vy) * gain
        x0, y0 = self.x_m, self.y_m
        self.x_m += self.vx * dt
        self.y_m += self.vy * dt
        if self.payload is not None:
            self.payload.sense(x0, y0, self.x_m, self.y_m)
            if self.payload.trn is not None:
                self.payload.trn.tick(self.x_m, self.y_m, self.depth_m)
        self.nav.step(self.sim_s())
        self.check_fence()
        self.check_gcs_failsafe()

    def _driven_velocity(self, ux: float, uy: float, drift: tuple[float, float],
                         speed: float | None = None) -> tuple[float, float]:
        """Over ground: cruise speed (or ``speed``) toward the target, the autopilot cancelling
        the drift as far as the hull can (at most ``--max-water-speed-m-s`` through the water)."""
        speed = self.config.speed_m_s if speed is None else speed
        tx, ty = ux * speed - drift[0], uy * speed - drift[1]
        thrust, limit = math.hypot(tx, ty), self.config.max_water_speed_m_s or 2 * speed
        if thrust > limit:
            tx, ty = tx * limit / thrust, ty * limit / thrust
        return drift[0] + tx, drift[1] + ty

    # the fence breach and the GCS failsafe

    def check_fence(self) -> None:
        """Breaches count only while armed, as in ArduPilot."""
        if not self.fence_active() or not self.armed:
            self.breached = False
            return
        inside = self.inside_fence(self.x_m, self.y_m)
        if inside or self.breached:
            self.breached = not inside
            return
        self.breached = True
        self.breach_count += 1
        action = int(self.params["FENCE_ACTION"])
        log.info("fence breach %d (FENCE_ACTION %d)", self.breach_count, action)
        if action in (1, 2) and self.profile.fence_acts:  # no text, no CRITICAL: as Rover does
            self.change_mode(self._rtl_mode() if action == 1 else self._hold_mode(), "fence breach")

    def check_gcs_failsafe(self) -> None:
        enabled = int(self.params["FS_GCS_ENABLE"])
        if (not enabled or self.gcs_failsafe or self.last_gcs_s is None or not self.armed
                or self.sim_s() - self.last_gcs_s <= self.params["FS_GCS_TIMEOUT"]):
            return
        self.gcs_failsafe = True
        self.text(mavlink.MAV_SEVERITY_CRITICAL, "GCS Failsafe")
        if self.profile.name == "auv":
            if enabled == 2:
                self.armed = False
                log.info("GCS failsafe: disarmed")
            elif enabled >= 3:
                self.change_mode(self._hold_mode() if enabled == 3 else self._rtl_mode(),
                                 "GCS failsafe")
        else:
            self.change_mode(self._hold_mode(), "GCS failsafe")

    def on_heartbeat(self, msg) -> None:
        """ArduPilot's GCS failsafe counts heartbeats from system MAV_GCS_SYSID only."""
        if msg.get_srcSystem() == int(self.params["MAV_GCS_SYSID"]):
            self.last_gcs_s = self.sim_s()
            if self.gcs_failsafe:
                self.gcs_failsafe = False
                self.text(mavlink.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")
