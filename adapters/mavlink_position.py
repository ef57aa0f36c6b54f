"""Where the vehicle is: the latest trusted fix in the mission's local frame, from the
autopilot (GLOBAL_POSITION_INT, while its EKF has an absolute position) or from an external TRN
estimator (:mod:`adapters.trn`), whose estimates can also go to the autopilot as its GPS
(:mod:`adapters.mavlink_nav`).

A fix's age is counted in the vehicle's seconds (the adapter's clock), so that a fix older than
``max_fix_age_s`` is called stale in the same seconds the autopilot and the estimator run in.
One small class, since the fix in hand and whether it was last called stale outlive each call.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from adapters.base import PositionFix
from adapters.mavlink_nav import ExternalNav, check_params
from adapters.mavlink_state import Vehicle
from adapters.trn import TrnSource
from protocol.geo import LocalFrame

log = logging.getLogger(__name__)


def trn_source(vehicle: Vehicle, frame: LocalFrame, zenoh_session, key: str,
               clock: Callable[[], float]) -> TrnSource:
    """The TRN estimates; with ``trn_to_autopilot`` each also goes to the vehicle as
    GPS_INPUT, after saying which parameters it needs for that and what it has."""
    forward = None
    if vehicle.config.trn_to_autopilot:
        session, cfg = vehicle.require_session(), vehicle.config
        for warning in check_params(lambda name: session.get_param(
                name, timeout_s=cfg.command_timeout_s, retries=1), vehicle.name):
            log.warning("%s", warning)
        forward = ExternalNav(session, frame, max_age_s=cfg.max_fix_age_s,
                              speedup=vehicle.config.vehicle_speedup).forward
    return TrnSource(zenoh_session, key, clock=clock, speedup=vehicle.config.vehicle_speedup,
                     on_estimate=forward)


class Positioning:
    """The fixes of one vehicle, from its autopilot or, once set, from ``trn``."""

    def __init__(self, vehicle: Vehicle, frame: LocalFrame, clock: Callable[[], float]) -> None:
        self.vehicle = vehicle
        self.config = vehicle.config
        self.frame = frame
        self.now_s = clock
        self.trn: TrnSource | None = None
        self._fix: PositionFix | None = None
        self._fix_received = 0.0
        self._stale = False

    def position(self) -> PositionFix | None:
        fix = self.trn.latest() if self.trn is not None else self._gps_fix()
        if fix is not None:
            stale = self.now_s() - fix.time_s > self.config.max_fix_age_s
            if stale != self._stale:
                self._stale = stale
                if stale:
                    log.warning("%s: %s fix is %.1f s old (max_fix_age_s %.1f): no deposits or "
                                "exchanges until a fresh one", self.vehicle.name, fix.source,
                                self.now_s() - fix.time_s, self.config.max_fix_age_s)
                else:
                    log.info("%s: fresh %s fix again", self.vehicle.name, fix.source)
        return fix

    def stale_trn(self) -> str:
        """Why the TRN estimates are not to be driven on ('' while fresh)."""
        assert self.trn is not None
        fix = self.trn.latest()
        if fix is None:
            return "none yet"
        age_s = self.now_s() - fix.time_s
        return f"newest {age_s:.1f} s old" if age_s > self.config.max_fix_age_s else ""

    def _gps_fix(self) -> PositionFix | None:
        session = self.vehicle.require_session()
        received = session.latest("GLOBAL_POSITION_INT")
        if received is None or received[0] <= self._fix_received or not self.vehicle.ekf_ok():
            return self._fix
        t, gpi = received
        if gpi.lat == 0 and gpi.lon == 0:
            return self._fix
        x_m, y_m = self.frame.to_local(gpi.lon / 1e7, gpi.lat / 1e7)
        depth_m = max(0.0, -gpi.relative_alt / 1000) if self.vehicle.profile.name == "auv" \
            else 0.0
        self._fix = PositionFix(x_m=float(x_m), y_m=float(y_m), depth_m=depth_m,
                                accuracy_m=self._gps_accuracy(),
                                time_s=t * self.config.vehicle_speedup, source="gps")
        self._fix_received = t
        return self._fix

    def _gps_accuracy(self) -> float:
        raw = self.vehicle.require_session().latest("GPS_RAW_INT")
        if raw is not None and raw[1].h_acc > 0:
            return raw[1].h_acc / 1000
        if raw is not None and 0 < raw[1].eph < 65535:
            return raw[1].eph / 100 * self.config.gps_uere_m
        return self.config.default_accuracy_m
