"""Supervision of the vehicle in its own time: whether it can be commanded now (heartbeat,
fence verified, GUIDED, armed, fresh TRN estimates, EKF), and, when it is out of GUIDED, who
took it out: the agent's hold, a failsafe (a fence breach counted since, a failsafe status or
text) or an operator. Every change goes to the log once, as a transition, and an operator is
named only once a FENCE_STATUS sent after the mode change shows no breach.

The same judgement decides, before ``take_control()``, whether the agent may take control at
all (:meth:`Supervisor.decide_control`): GUIDED only from a handover mode, and never from a
mode a failsafe or a fence breach chose.

One class (:class:`Supervisor`), since the judgement needs what was seen before: when GUIDED was
last seen, the breach count then, why the vehicle left it, what the log last said.
"""

from __future__ import annotations

import logging
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.mavlink_position import Positioning
from adapters.mavlink_session import enum_name
from adapters.mavlink_state import FENCE_STATUS_WAIT_S, Vehicle
from protocol.records import HoldKind

log = logging.getLogger(__name__)

FAILSAFE_STATES = (mavlink.MAV_STATE_CRITICAL, mavlink.MAV_STATE_EMERGENCY)
"""ArduPilot's HEARTBEAT system status while a failsafe (GCS, fence breach, battery) lasts."""

Blocked = tuple[HoldKind, str, str]
"""Why the vehicle is not commandable: its kind, what, and a detail (may be "")."""


class Supervisor:
    """Judges one vehicle's commandability on each look, remembering what it saw before."""

    def __init__(self, vehicle: Vehicle, positioning: Positioning, *,
                 fence_verified: bool) -> None:
        self.vehicle = vehicle
        self.positioning = positioning
        self.fence_verified = fence_verified  # False from a reboot until the fence is verified again
        self.hold: Blocked | None = None  # while not commandable
        self.held = ""  # why the agent held the vehicle, until it is in GUIDED again
        self._in_guided = False  # the latest look saw GUIDED
        self._out_of_guided: Blocked | None = None  # why not in GUIDED, judged when it left
        self.breaches_at_control = 0  # FENCE_STATUS breach_count when last in GUIDED
        self._guided_since = 0.0  # monotonic time GUIDED was last seen (failsafe texts after)
        self._logged: Blocked | None = None  # the latest not-commandable state in the log
        self._left_unlogged = False  # it left GUIDED, and the log has not said so yet

    def judge(self) -> tuple[Blocked | None, bool]:
        """Why the vehicle is not commandable now (None: it is), logged once it is settled,
        and whether it has just become commandable again."""
        hold = self.why_blocked()
        if hold != self._logged and self.settled(hold):
            self.log_transition(self._logged, hold)
            self._logged = hold
        resumed, self.hold = hold is None and self.hold is not None, hold
        return hold, resumed

    def refuse_control(self, blocked: Blocked) -> None:
        """``take_control()`` found the vehicle ``blocked``: that is why it is out of GUIDED,
        and the refusal's own log line says so (not a transition)."""
        self._out_of_guided = blocked
        self.hold = self._logged = self.why_blocked()

    def why_blocked(self) -> Blocked | None:
        if self.vehicle.session is None:
            return (HoldKind.LINK, "not started", "")
        if not self.vehicle.session.alive:
            return (HoldKind.LINK, "MAVLink reader stopped", "see the log")
        hb = self.vehicle.heartbeat()
        age = self.vehicle.heartbeat_age()
        if hb is None or age > self.vehicle.config.heartbeat_timeout_s:
            return (HoldKind.LINK, "heartbeat lost", f"none for {age:.1f} s" if hb else "none yet")
        if not self.fence_verified:
            return (HoldKind.VEHICLE, "fence not verified", "the autopilot rebooted")
        if hb[1].custom_mode != self.vehicle.profile.guided:
            return self.not_guided(self.vehicle.profile.mode_name(hb[1].custom_mode))
        if not self._in_guided:
            self._in_guided, self._out_of_guided, self.held = True, None, ""
        self._guided_since = time.monotonic()
        fence = self.vehicle.fence_status()
        self.breaches_at_control = fence.breach_count if fence is not None else 0
        if not self.vehicle.armed():
            return (HoldKind.DISARMED, "disarmed", "")
        fixes = self.positioning
        if fixes.trn is not None and (stale := fixes.stale_trn()):  # the cause, before the
            return (HoldKind.STALE_FIX, "TRN estimates stopped", stale)  # EKF loses the fix
        if not self.vehicle.ekf_ok():
            return (HoldKind.VEHICLE, "EKF has no absolute position", "")
        return None

    def not_guided(self, mode: str) -> Blocked:
        """Who took the vehicle out of GUIDED: the agent's hold, a failsafe (a fence breach
        counted since, a failsafe status or text) or an operator. Judged when it left, and
        again while it is out, since FENCE_STATUS may come after the mode change."""
        if self._in_guided:
            self._in_guided, self._left_unlogged = False, True
        judged = self._out_of_guided
        if self.held:
            judged = (HoldKind.SUPERVISION, "held by the agent", self.held)
        elif judged is None or judged[0] is HoldKind.OPERATOR:
            failsafe = self.failsafe_signal(self._guided_since, breach_chose_mode=True)
            if failsafe:
                judged = (HoldKind.FAILSAFE, "a failsafe", failsafe)
            elif judged is None:
                judged = (HoldKind.OPERATOR, "an operator", "")
        self._out_of_guided = judged
        kind, who, detail = judged
        return (kind, "not in GUIDED", f"{mode} ({who}" + (f": {detail})" if detail else ")"))

    def settled(self, hold: Blocked | None) -> bool:
        """Whether the judgement of who took the vehicle out of GUIDED can go to the log:
        an operator is named only once a FENCE_STATUS sent after the mode change shows no
        breach (or none comes within ``FENCE_STATUS_WAIT_S``)."""
        if hold is None or hold[1] != "not in GUIDED" or hold[0] is not HoldKind.OPERATOR \
                or not self._left_unlogged:
            return True
        fence = self.vehicle.require_session().latest("FENCE_STATUS")
        now = time.monotonic()
        return fence is None or fence[0] > self._guided_since + 0.05 \
            or now - self._guided_since > FENCE_STATUS_WAIT_S

    def log_transition(self, old: Blocked | None, new: Blocked | None) -> None:
        if new is None:
            log.info("%s commandable again (was %s)", self.vehicle.name, old[1] if old else "starting")
        elif new[1] == "not in GUIDED":
            if self._left_unlogged:
                self._left_unlogged = False
                log.warning("%s left GUIDED for %s: not commanding it until GUIDED is back",
                            self.vehicle.name, new[2])
            elif old is None or old[:2] != new[:2]:
                log.warning("%s is in %s, not GUIDED: waiting for %s", self.vehicle.name, new[2],
                            new[0].waits_for)
        elif old is None or new[:2] != old[:2]:
            log.warning("%s not commandable: %s%s", self.vehicle.name, new[1],
                        f" ({new[2]})" if new[2] else "")

    def decide_control(self, handover: list[str]) -> Blocked | None:
        """Whether the agent may take control now, from the vehicle's whole state; None: yes."""
        hb = self.vehicle.heartbeat()
        assert hb is not None, "start() saw a HEARTBEAT"
        mode = self.vehicle.profile.mode_name(hb[1].custom_mode)
        if hb[1].custom_mode == self.vehicle.profile.guided:
            return None
        if not self.vehicle.config.set_guided:
            return (HoldKind.OPERATOR, "set_guided is off", "")
        failsafe = self.failsafe_signal(0.0, breach_chose_mode=mode != "MANUAL")
        if failsafe:
            return (HoldKind.FAILSAFE, "a failsafe", failsafe)
        if mode not in handover:
            return (HoldKind.OPERATOR, "not a handover mode", ", ".join(handover))
        return None

    def failsafe_signal(self, since: float, *, breach_chose_mode: bool) -> str:
        """What says a failsafe of the vehicle chose its mode ("" if nothing): its system status,
        its FENCE_STATUS (Rover's fence breach sends neither a CRITICAL status nor a breach
        text), what it said since ``since`` (a GCS failsafe clears with our first heartbeat,
        but the mode it chose stays).

        :param breach_chose_mode: a breach counted since boot (not only one that lasts) may
            have chosen the mode the vehicle is in.
        """
        hb = self.vehicle.heartbeat()
        if hb is not None and hb[1].system_status in FAILSAFE_STATES:
            return f"system status {enum_name('MAV_STATE', hb[1].system_status)}"
        fence = self.vehicle.fence_status()
        if fence is not None and (fence.breach_status or (
                breach_chose_mode and fence.breach_count > self.breaches_at_control)):
            return (f"fence breach (FENCE_STATUS breach_status {fence.breach_status}, "
                    f"breach_count {fence.breach_count}, "
                    f"{enum_name('FENCE_BREACH', fence.breach_type)})")
        texts = self.vehicle.require_session().recent_text(since).split("; ")
        said = "; ".join(t for t in texts if "failsafe" in t.lower() or "breach" in t.lower())
        return f"it said: {said}" if said else ""
