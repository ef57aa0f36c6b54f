"""One MAVLink 2 conversation with one vehicle over a :mod:`adapters.mavlink_link` link.

A reader thread parses what arrives, keeps the latest message of each type from the target
system/component, queues replies (acks, mission messages, parameter values) for the caller,
notices autopilot reboots (:class:`BootWatch`), and sends our own HEARTBEAT at
``heartbeat_hz``, so that the vehicle's GCS failsafe sees us even while the agent is busy
elsewhere. Commands go out on the
caller's thread and wait for their COMMAND_ACK; parameters are read and set as ArduPilot
answers (PARAM_REQUEST_READ / PARAM_SET, each answered with PARAM_VALUE).

ArduPilot sends STATUSTEXT at 1 Hz and in bursts while booting: texts of severity NOTICE and
below go to the debug log, warnings and worse to the log at most once per ``_TEXT_REPEAT_S``
for the same text.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from adapters.base import AdapterError
from adapters.mavlink_link import Link

log = logging.getLogger(__name__)

_REPLY_TYPES = frozenset({
    "COMMAND_ACK", "HEARTBEAT", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM_INT",
    "MISSION_REQUEST", "MISSION_REQUEST_INT", "PARAM_VALUE", "POSITION_TARGET_GLOBAL_INT",
})
_GARBAGE_REPORT_S = 10.0
_TEXT_REPEAT_S = 30.0
class ReplyTimeout(AdapterError):
    """The vehicle did not answer in time."""


class CommandRefused(AdapterError):
    """The vehicle answered a command with something other than MAV_RESULT_ACCEPTED."""

    def __init__(self, what: str, result: int, vehicle_text: str = "") -> None:
        self.what = what
        self.result = result
        said = f" (vehicle says: {vehicle_text})" if vehicle_text else ""
        super().__init__(f"vehicle refused {what}: {enum_name('MAV_RESULT', result)}{said}")


def enum_name(enum: str, value: int) -> str:
    """``MAV_RESULT_DENIED`` for ``("MAV_RESULT", 2)``; the number where the dialect has none."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum} {value}"


def enum_value(enum: str, name: str) -> int:
    """The value of ``name`` (with or without the enum's prefix); ValueError names the choices."""
    entries = mavlink.enums[enum]
    for value, entry in entries.items():
        if entry.name in (name, f"{enum}_{name}") and not entry.name.endswith("_ENUM_END"):
            return value
    names = [e.name for e in entries.values() if not e.name.endswith("_ENUM_END")]
    choices = ", ".join(names) if len(names) <= 25 else "see the ardupilotmega dialect"
    raise ValueError(f"{name!r} is not a {enum}: {choices}")


def message_id(name: str) -> int:
    """The MAVLink id of message ``name``; ValueError if the ardupilotmega dialect lacks it."""
    msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
    if msg_id is None:
        raise ValueError(f"{name!r} is not a MAVLink message of the ardupilotmega dialect")
    return msg_id


@dataclass(frozen=True)
class Profile:
    """What differs between the ArduPilot firmwares the adapter drives."""

    name: str
    firmware: str
    mav_types: tuple[int, ...]
    mode_enum: str
    guided: int
    echoes_target: bool
    """Rover streams POSITION_TARGET_GLOBAL_INT in GUIDED; ArduSub does not."""
    fence_acts: bool
    """Rover takes FENCE_ACTION on a breach; ArduSub stores and verifies a polygon fence but
    takes no action on a breach."""

    def mode_name(self, number: int) -> str:
        return enum_name(self.mode_enum, number).removeprefix(self.mode_enum + "_")

    def mode_number(self, name: str) -> int:
        return enum_value(self.mode_enum, name.upper())

    def type_names(self) -> str:
        return " or ".join(enum_name("MAV_TYPE", t) for t in self.mav_types)


PROFILES = {
    "usv": Profile("usv", "ArduRover",
                   (mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_TYPE_GROUND_ROVER),
                   "ROVER_MODE", mavlink.ROVER_MODE_GUIDED, echoes_target=True, fence_acts=True),
    "auv": Profile("auv", "ArduSub", (mavlink.MAV_TYPE_SUBMARINE,), "SUB_MODE",
                   mavlink.SUB_MODE_GUIDED, echoes_target=False, fence_acts=False),
}
"""Rover (boat frame) GUIDED is mode 15, ArduSub GUIDED is mode 4."""


_BOOT_CLOCKS = {"SYSTEM_TIME": "time_boot_ms", "GLOBAL_POSITION_INT": "time_boot_ms"}
"""Messages whose time since boot goes backwards when the autopilot reboots."""
_BOOT_TEXT = re.compile(r"^(Ardu[A-Za-z]+ V\d+\.\d+|ArduPilot Ready|Initialising ArduPilot)")
"""ArduPilot's boot STATUSTEXT: the firmware banner ("ArduRover V4.6.2 (c1a2b3d4)", any vehicle,
any version) and the lines that open and close its set-up."""
_SEQ_RESTART_MAX = 32
"""A sequence number that breaks the count and is below this looks like a restart from 0."""
_SEQ_CYCLE = 256


class BootWatch:
    """The one place that decides the vehicle rebooted, from each message of the target.

    Signals, each judged only against what the current boot has shown (declaring a reboot
    starts a new boot with no evidence, so one reboot seen by several signals counts once):

    - the time since boot (SYSTEM_TIME, GLOBAL_POSITION_INT) goes back by more than 1 s;
    - a HEARTBEAT in MAV_STATE_BOOT after one that was not, in this boot;
    - a boot STATUSTEXT (firmware banner, "ArduPilot Ready", "Initialising ArduPilot") while the
      packet sequence has restarted within the last 256 packets and no reboot was declared
      since. ArduPilot sends its banner again whenever any GCS asks for the parameter list
      (GCS_MAVLINK::handle_param_request_list calls send_banner), so a text alone would
      false-trigger; a restarted sequence alone would too (it wraps at 256, and lost packets
      make it jump), so it only corroborates a boot text and is never a signal by itself. A
      restart is a number that is not the successor of the last one (nor a duplicate) and is
      below 32, where ArduPilot's count starts again after a reboot. A reboot whose first
      number happens to follow on from the old count or repeat its last number (2 in 256) is
      not seen by its text; the time since boot and the heartbeat still show it.
    """

    def __init__(self) -> None:
        self._boot_ms: dict[str, int] = {}
        self._up = False  # a HEARTBEAT of this boot said it is not booting
        self._last_seq: int | None = None
        self._since_restart: int | None = None  # packets since the sequence restarted

    def observe(self, msg: mavlink.MAVLink_message) -> str:
        """How ``msg`` (from the target, in arrival order) shows a new boot, or ""."""
        self._count(msg.get_seq())
        msg_type = msg.get_type()
        reason = ""
        if msg_type == "HEARTBEAT":
            booting = msg.system_status == mavlink.MAV_STATE_BOOT
            if booting and self._up:
                reason = "its HEARTBEAT says it is booting"
            self._up = not booting
        elif msg_type == "STATUSTEXT":
            text = msg.text
            if _BOOT_TEXT.match(text) and self._since_restart is not None:
                reason = f"boot message {text!r} with its packet sequence restarted"
        elif msg_type in _BOOT_CLOCKS:
            boot_ms = getattr(msg, _BOOT_CLOCKS[msg_type])
            last = self._boot_ms.get(msg_type)
            self._boot_ms[msg_type] = boot_ms
            if last is not None and boot_ms + 1000 < last:
                reason = (f"{msg_type} time since boot went back from {last / 1000:.1f} s to "
                          f"{boot_ms / 1000:.1f} s")
        if reason:
            self._new_boot(msg_type, msg)
        return reason

    def _count(self, seq: int) -> None:
        last, self._last_seq = self._last_seq, seq
        if self._since_restart is not None:
            self._since_restart += 1
            if self._since_restart >= _SEQ_CYCLE:
                self._since_restart = None  # too long ago to be this boot's start
        if last is not None and seq not in ((last + 1) % _SEQ_CYCLE, last) \
                and seq < _SEQ_RESTART_MAX:
            self._since_restart = 0

    def _new_boot(self, msg_type: str, msg: mavlink.MAVLink_message) -> None:
        """Forget the old boot's evidence; keep what ``msg`` says about the new one."""
        self._boot_ms = {msg_type: getattr(msg, _BOOT_CLOCKS[msg_type])} \
            if msg_type in _BOOT_CLOCKS else {}
        self._up = False
        self._since_restart = None  # this restart is spent: the boot's other texts are no news


class Session:
    """The MAVLink side of one vehicle: state, replies, our heartbeat, commands with ACKs."""

    def __init__(self, link: Link, *, source_system: int, source_component: int,
                 target_system: int, target_component: int, heartbeat_hz: float = 1.0,
                 heartbeat_type: int = mavlink.MAV_TYPE_GCS) -> None:
        self.link = link
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.heartbeat_type = heartbeat_type
        """Our HEARTBEAT's MAV_TYPE: a GCS (the agent), or an onboard component (a payload)."""
        self.target = (target_system, target_component)
        self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._latest: dict[str, tuple[float, mavlink.MAVLink_message]] = {}
        self._inbox: deque[tuple[float, mavlink.MAVLink_message]] = deque(maxlen=256)
        self._texts: deque[tuple[float, str]] = deque(maxlen=16)
        self.others: dict[tuple[int, int], str] = {}
        """Systems/components heard that are not the target, with their MAV_TYPE if known."""
        self._garbage = _GarbageReport(str(link))
        self._boot = BootWatch()
        self._text_logged: dict[str, float] = {}
        self.reboots: list[tuple[float, str]] = []
        """Reboots noticed: when, and how."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink reader", daemon=True)

    # lifecycle

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.link.close()

    # sending

    @property
    def mav(self) -> mavlink.MAVLink:
        """The encoder (``session.mav.heartbeat_encode(...)``); send with :meth:`send`."""
        return self._mav

    def send(self, msg: mavlink.MAVLink_message) -> None:
        with self._send_lock:
            data = msg.pack(self._mav)
            self._mav.seq = (self._mav.seq + 1) % 256
        self.link.send(data)

    def command(self, command: int, *params: float, what: str, timeout_s: float,
                retries: int) -> None:
        """COMMAND_LONG until its COMMAND_ACK arrives; raise :class:`CommandRefused` or
        :class:`ReplyTimeout`. IN_PROGRESS acks extend the wait."""
        args = (list(params) + [0.0] * 7)[:7]
        for attempt in range(retries + 1):
            since = time.monotonic()
            self.send(self._mav.command_long_encode(*self.target, command, attempt, *args))
            try:
                ack = self._wait_ack(command, since, timeout_s)
            except ReplyTimeout:
                log.warning("no COMMAND_ACK for %s within %.1f s (try %d of %d)",
                            what, timeout_s, attempt + 1, retries + 1)
                continue
            if ack.result != mavlink.MAV_RESULT_ACCEPTED:
                raise CommandRefused(what, ack.result, self.recent_text(since))
            return
        raise ReplyTimeout(f"no COMMAND_ACK for {what} from system {self.target[0]} component "
                           f"{self.target[1]} after {retries + 1} tries on {self.link}")

    def _wait_ack(self, command: int, since: float, timeout_s: float) -> mavlink.MAVLink_message:
        own = (0, self._mav.srcSystem)
        while True:
            ack = self.wait_for({"COMMAND_ACK"}, since, timeout_s,
                                lambda m: m.command == command and m.target_system in own)
            if ack.result != mavlink.MAV_RESULT_IN_PROGRESS:
                return ack
            since = time.monotonic()

    # receiving

    @property
    def alive(self) -> bool:
        """Whether the reader thread runs."""
        return self._thread.is_alive()

    @property
    def thread(self) -> threading.Thread:
        """The reader thread (the agent's process supervises it as a stage)."""
        return self._thread

    def latest(self, msg_type: str) -> tuple[float, mavlink.MAVLink_message] | None:
        """The newest ``msg_type`` from the target and when it arrived, or None."""
        with self._cond:
            return self._latest.get(msg_type)

    def wait_for(self, types: Iterable[str], since: float, timeout_s: float,
                 match: Callable[[mavlink.MAVLink_message], bool] | None = None
                 ) -> mavlink.MAVLink_message:
        """Take the first reply of ``types`` that arrived after ``since`` and matches;
        raise :class:`ReplyTimeout` after ``timeout_s``."""
        wanted = set(types)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for item in self._inbox:
                    t, msg = item
                    if t >= since and msg.get_type() in wanted and (match is None or match(msg)):
                        self._inbox.remove(item)
                        return msg
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ReplyTimeout(f"no {'/'.join(sorted(wanted))} within {timeout_s:.1f} s")
                self._cond.wait(remaining)

    def get_param(self, name: str, *, timeout_s: float, retries: int) -> float | None:
        """The vehicle's value of parameter ``name``; None if it never answers (ArduPilot does
        not answer for a parameter it lacks)."""
        for _ in range(retries + 1):
            since = time.monotonic()
            self.send(self._mav.param_request_read_encode(*self.target, name.encode(), -1))
            try:
                return float(self.wait_for({"PARAM_VALUE"}, since, timeout_s,
                                           lambda m: m.param_id == name).param_value)
            except ReplyTimeout:
                continue
        return None

    def set_param(self, name: str, value: float, *, timeout_s: float, retries: int) -> None:
        """PARAM_SET until the PARAM_VALUE echo shows ``value`` (ArduPilot stores it: it
        persists across reboots); raise :class:`ReplyTimeout` naming the parameter."""
        for attempt in range(retries + 1):
            since = time.monotonic()
            self.send(self._mav.param_set_encode(*self.target, name.encode(), value,
                                                 mavlink.MAV_PARAM_TYPE_REAL32))
            try:
                self.wait_for({"PARAM_VALUE"}, since, timeout_s,
                              lambda m: m.param_id == name and abs(m.param_value - value) < 1e-4)
                return
            except ReplyTimeout:
                log.warning("no PARAM_VALUE for %s = %g within %.1f s (try %d of %d)", name,
                            value, timeout_s, attempt + 1, retries + 1)
        raise ReplyTimeout(f"vehicle {self.target[0]} did not confirm {name} = {value:g} after "
                           f"{retries + 1} tries: check the parameter exists in its firmware")

    def recent_text(self, since: float) -> str:
        """STATUSTEXT the vehicle sent after ``since``, joined, for error messages."""
        with self._cond:
            return "; ".join(dict.fromkeys(text for t, text in self._texts if t >= since))

    def _run(self) -> None:
        next_heartbeat = 0.0
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_heartbeat:
                    self.send(self._mav.heartbeat_encode(
                        self.heartbeat_type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                        mavlink.MAV_STATE_ACTIVE))
                    next_heartbeat = now + self.heartbeat_period_s
                data = self.link.recv(min(0.05, max(0.0, next_heartbeat - now)))
                if data:
                    for msg in self._parser.parse_buffer(data) or ():
                        self._dispatch(msg)
                self._garbage.maybe_report()
        except Exception:  # the reader must not die silently: the adapter would go blind
            log.exception("MAVLink reader on %s stopped", self.link)

    def _dispatch(self, msg: mavlink.MAVLink_message) -> None:
        msg_type = msg.get_type()
        if msg_type == "BAD_DATA":
            self._garbage.add(len(msg.data), msg.reason)
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if source != self.target:
            self._note_other(source, msg)
            return
        self._garbage.heard()
        now = time.monotonic()
        rebooted = self._boot.observe(msg)
        with self._cond:
            if rebooted:
                self.reboots.append((now, rebooted))
            self._latest[msg_type] = (now, msg)
            if msg_type in _REPLY_TYPES:
                self._inbox.append((now, msg))
                self._cond.notify_all()
            elif msg_type == "STATUSTEXT":
                self._texts.append((now, msg.text))
        if rebooted:
            log.warning("vehicle %d rebooted (%s)", self.target[0], rebooted)
        if msg_type == "STATUSTEXT":
            self._log_text(now, msg)

    def _log_text(self, now: float, msg: mavlink.MAVLink_message) -> None:
        if msg.severity > mavlink.MAV_SEVERITY_WARNING:
            log.debug("vehicle %d says: %s", self.target[0], msg.text)
            return
        if now - self._text_logged.get(msg.text, -_TEXT_REPEAT_S) < _TEXT_REPEAT_S:
            return
        self._text_logged[msg.text] = now
        log.warning("vehicle %d says: %s", self.target[0], msg.text)

    def _note_other(self, source: tuple[int, int], msg: mavlink.MAVLink_message) -> None:
        known = source in self.others
        if msg.get_type() == "HEARTBEAT":
            self.others[source] = enum_name("MAV_TYPE", msg.type)
        elif not known:
            self.others[source] = "type unknown"
        if not known:
            log.info("ignoring MAVLink from system %d component %d (%s): the target is system %d "
                     "component %d", *source, msg.get_type(), *self.target)


class _GarbageReport:
    """Counts bytes that are not MAVLink; logs the first burst at once, then every 10 s.

    Bytes before the first message from the vehicle are the tail of a frame that was on its
    way when we connected (a TCP port that streamed before, "Bad prefix"): debug, not a
    warning."""

    def __init__(self, link_name: str) -> None:
        self._link = link_name
        self._pending = 0
        self._reason = ""
        self._next_report = 0.0
        self._connecting = True

    def heard(self) -> None:
        """A message from the vehicle arrived: garbage from now on is worth a warning."""
        if self._connecting:
            self._connecting = False
            self.maybe_report()
            self._pending, self._next_report = 0, 0.0

    def add(self, nbytes: int, reason: str) -> None:
        self._pending += nbytes
        self._reason = reason
        self.maybe_report()

    def maybe_report(self) -> None:
        now = time.monotonic()
        if self._pending and (now >= self._next_report or self._connecting):
            log.log(logging.DEBUG if self._connecting else logging.WARNING,
                    "discarded %d bytes that are not valid MAVLink on %s (%s)%s",
                    self._pending, self._link, self._reason,
                    " while connecting" if self._connecting else "")
            self._pending = 0
            self._next_report = now + _GARBAGE_REPORT_S
