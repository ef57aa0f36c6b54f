"""The ``VehicleAdapter`` protocol the robot agent drives, and the values it exchanges.

Positions are in the mission's local frame (east/north metres, ``protocol.geo.LocalFrame``);
an adapter that talks WGS84 to its vehicle converts at its edge. Times are seconds on the
adapter's clock (``time.monotonic()`` for hardware, the simulated clock for the sim adapter).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from protocol.records import HoldKind


class AdapterError(RuntimeError):
    """The vehicle cannot be reached or refused what was asked; the message says which."""


class StartCancelled(AdapterError):
    """``start()`` gave up because the agent's stop event was set."""


def _no_progress(_status: str) -> None:
    """Nobody listens."""


def _unwatched(_name: str, _thread: threading.Thread) -> None:
    """Nobody supervises."""


@dataclass(frozen=True, kw_only=True)
class Startup:
    """What the agent gives ``start()``: its stop event (honoured while waiting), a progress
    callback for every wait step (the agent tells systemd, so a slow cold start is not taken
    for a hang), its waypoint acceptance radius, which the vehicle's own must not exceed, and
    ``watch``, which takes every thread the adapter starts for its work (a link's reader) so
    that the process supervises it as a stage (``runtime.lifecycle.Stages.watch``).

    :param accept_radius_m: None: nothing to check (adapter tests, tools).
    """

    stop: threading.Event = field(default_factory=threading.Event)
    progress: Callable[[str], None] = _no_progress
    accept_radius_m: float | None = None
    watch: Callable[[str, threading.Thread], None] = _unwatched

    def check(self, doing: str) -> None:
        """Report ``doing``; raise :class:`StartCancelled` once stopped."""
        if self.stop.is_set():
            raise StartCancelled(f"stopped while {doing}")
        self.progress(doing)


@dataclass(frozen=True, kw_only=True)
class PositionFix:
    """One position estimate.

    :param x_m: east of the mission origin, metres.
    :param y_m: north of the mission origin, metres.
    :param depth_m: depth below the surface, metres (0 for a USV).
    :param accuracy_m: one-sigma horizontal error the source claims, metres.
    :param time_s: when the fix was valid, seconds on the adapter's clock.
    :param source: ``"gps"``, ``"trn"`` or ``"sim"``.
    """

    x_m: float
    y_m: float
    depth_m: float
    accuracy_m: float
    time_s: float
    source: str


@dataclass(frozen=True, kw_only=True)
class Waypoint:
    """Where the agent sends the vehicle next: a cell centre, reached within ``accept_radius_m``."""

    x_m: float
    y_m: float
    depth_m: float
    accept_radius_m: float


@dataclass(frozen=True, kw_only=True)
class Detection:
    """A static target the vehicle's sensor saw, at an estimated local position."""

    target_id: str
    x_m: float
    y_m: float
    time_s: float


@dataclass(frozen=True, kw_only=True)
class VehicleStatus:
    """Whether the agent may command the vehicle now, and why not.

    ``commandable`` is False while the heartbeat is lost, an operator or a failsafe has taken
    the vehicle out of the mode the agent commands in, or the agent held it; ``hold`` says
    which kind, ``reason`` in words, for the log.
    """

    commandable: bool
    reason: str = ""
    hold: HoldKind | None = None


@runtime_checkable
class VehicleAdapter(Protocol):
    """What the robot agent needs from a vehicle, real or simulated."""

    def start(self, startup: Startup | None = None) -> None:
        """Connect, prepare (fence, rates) and read the vehicle's state, taking no control
        (its mode and arming stay as found, so that a start the agent refuses leaves the
        vehicle as it was); raise :class:`AdapterError` on failure, :class:`StartCancelled`
        once ``startup.stop`` is set."""

    def take_control(self) -> VehicleStatus:
        """After ``start()`` and the agent's own checks: take control where that is safe
        (the mode the agent commands in, arming where allowed) and say what is still missing
        (``commandable`` False, ``hold`` its kind: an operator to arm, a failsafe's handover).
        Raise :class:`AdapterError` if the vehicle refuses, leaving it as it was found."""

    def close(self) -> None:
        """Release the link; safe to call twice."""

    def now_s(self) -> float:
        """The adapter's clock, seconds."""

    def status(self) -> VehicleStatus:
        """Service the link and say whether the vehicle can be commanded."""

    def position(self) -> PositionFix | None:
        """The latest fix, or None before the first one. The agent judges its age."""

    def goto(self, waypoint: Waypoint) -> None:
        """Command the vehicle toward ``waypoint``; raise :class:`AdapterError` if refused."""

    def detections(self) -> list[Detection]:
        """Targets detected since the last call (empty if the vehicle has no target sensor)."""

    def hold(self, reason: str) -> None:
        """Stop driving the vehicle (supervision gave up); it stays not commandable (hold
        kind ``SUPERVISION``) until an operator hands it back. Raise :class:`AdapterError`
        if the vehicle refuses."""

    def cruise_speed_m_s(self) -> float:
        """The speed the vehicle transits at, m/s of the adapter's clock (for deadlines)."""
