"""Terrain-referenced navigation (TRN) fixes from an external estimator, over Zenoh.

The TRN process (on the vehicle's companion computer) publishes each estimate on
``pheronet/<mission>/robot/<robot>/trn`` as JSON in the mission's local frame::

    {"x_m": 12.5, "y_m": -40.0, "depth_m": 8.2, "accuracy_m": 3.0, "time_unix_s": 1718000000.25}

``accuracy_m`` is the one-sigma horizontal error the estimator claims; ``time_unix_s`` is when
the estimate was valid (UNIX time on the vehicle's clock), so that the agent sees the real age
of a fix, latency included. That age is counted in the vehicle's seconds, as a GPS fix's is
(:func:`vehicle_age_s`). A malformed estimate is logged and ignored.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from adapters.base import PositionFix

log = logging.getLogger(__name__)

_Finite = Field(allow_inf_nan=False)


class TrnEstimate(BaseModel):
    """One TRN estimate as published (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    x_m: float = _Finite
    y_m: float = _Finite
    depth_m: float = Field(default=0.0, ge=0, allow_inf_nan=False)
    accuracy_m: float = Field(gt=0, allow_inf_nan=False)
    time_unix_s: float = Field(gt=0, allow_inf_nan=False)


def vehicle_age_s(estimate: TrnEstimate, wall_s: float, speedup: float) -> float:
    """How old ``estimate`` is at UNIX time ``wall_s``, in the vehicle's seconds: its age on the
    wall clock times ``speedup`` (the vehicle's seconds per wall second, ``vehicle_speedup``),
    so that a sped-up vehicle's estimates are judged stale by the rule its GPS fixes are."""
    return max(0.0, wall_s - estimate.time_unix_s) * speedup


class TrnSource:
    """Keeps the newest TRN estimate for one robot, as a :class:`PositionFix` on ``clock``
    (the vehicle's seconds, ``speedup`` of them a wall second).

    :param on_estimate: called with each estimate newer than the last (on Zenoh's thread),
        e.g. to forward it to the autopilot (:mod:`adapters.mavlink_nav`).
    """

    def __init__(self, session, key: str, *, clock: Callable[[], float] = time.monotonic,
                 speedup: float = 1.0, wall: Callable[[], float] = time.time,
                 on_estimate: Callable[[TrnEstimate], None] | None = None) -> None:
        self.key = key
        self._on_estimate = on_estimate
        self._clock, self._speedup, self._wall = clock, speedup, wall
        self._lock = threading.Lock()
        self._latest: TrnEstimate | None = None
        self._rejected = 0
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            estimate = TrnEstimate.model_validate_json(sample.payload.to_bytes())
        except ValidationError as exc:
            self._rejected += 1
            if self._rejected == 1 or self._rejected % 100 == 0:
                err = exc.errors()[0]
                where = ".".join(str(p) for p in err["loc"]) or "payload"
                log.warning("ignoring TRN estimate #%d on %s: %s: %s", self._rejected, self.key,
                            where, err["msg"])
            return
        with self._lock:
            newer = self._latest is None or estimate.time_unix_s >= self._latest.time_unix_s
            if newer:
                self._latest = estimate
        if newer and self._on_estimate is not None:
            self._on_estimate(estimate)

    def latest(self) -> PositionFix | None:
        """The newest estimate, timed on ``clock``; None before the first one."""
        with self._lock:
            estimate = self._latest
        if estimate is None:
            return None
        age_s = vehicle_age_s(estimate, self._wall(), self._speedup)
        return PositionFix(x_m=estimate.x_m, y_m=estimate.y_m, depth_m=estimate.depth_m,
                           accuracy_m=estimate.accuracy_m, time_s=self._clock() - age_s,
                           source="trn")

    def close(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
