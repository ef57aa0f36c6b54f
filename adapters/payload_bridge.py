"""``robot-payload``: the vehicle's payload process, publishing target detections on
``pheronet/<mission>/robot/<robot>/detections`` (``protocol.keys.robot_detections``) for the
agent's MAVLink adapter (:mod:`adapters.payload`).

Two sources, which may run together:

- A sensor's software (``--input``): JSON lines on stdin (``-``), in UDP datagrams
  (``udp:HOST:PORT``, one or more lines each) or over TCP (``tcp:HOST:PORT``, listening; any
  number of clients), each a :class:`protocol.messages.PayloadDetection`::

      {"target_id": "t01", "x_m": 12.5, "y_m": -40.0, "time_unix_s": 1718000000.2}

  ``kind`` may be left out, and so may ``time_unix_s`` (the line's arrival time is taken). A
  bad line is one warning naming its source, line number and what is wrong; the bridge goes on.
- A rehearsal (``--rehearse CONNECTION``): the mission's ``[[targets]]`` (``id``, ``x_m``,
  ``y_m``, local metres) and the vehicle's own position, GLOBAL_POSITION_INT on a MAVLink
  connection of the payload's own (a mavlink-router endpoint on the companion computer, SITL's
  second port), taken while the EKF has an absolute position as the adapter does; every target
  within ``--sensor-range-m`` of the track is detected once, as the vehicle simulator's payload
  does. The payload heartbeats as an onboard component of the vehicle's own system, never as
  the GCS, so that it cannot keep the vehicle's GCS failsafe from firing.

Publication is best effort: each target's latest detection is repeated every ``REPEAT_S``
(an agent that starts later, or a link to the node routers that comes back, still hears it);
the adapter reports each target once.
"""

from __future__ import annotations

import json
import logging
import os
import select
import socket
import sys
import threading
import time
from collections.abc import Callable

from pydantic import ValidationError

from adapters.base import AdapterError
from adapters.range_sensor import KnownTarget, RangeSensor
from protocol.config import ConfigError, MissionConfig
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    Code,
    PayloadDetection,
    WireError,
    encode,
    validation_error,
)

log = logging.getLogger("robot-payload")

REPEAT_S = 1.0
"""Every target's latest detection goes out again this often."""
MAX_LINE_BYTES = MAX_MESSAGE_BYTES
MAX_TCP_CLIENTS = 16
REHEARSAL_POLL_S = 0.1
_BAD_LINES_LOGGED = 20
"""Bad lines logged one by one per source; after that every 100th."""


def parse_line(raw: bytes, arrived_unix_s: float) -> PayloadDetection:
    """One line of a sensor's software as a detection; :class:`WireError` says what is wrong.
    ``kind`` defaults to ``detection``, ``time_unix_s`` to ``arrived_unix_s``."""
    if len(raw) > MAX_LINE_BYTES:
        raise WireError(Code.OVERSIZED, f"{len(raw)} bytes, more than {MAX_LINE_BYTES}")
    try:
        doc = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise WireError(Code.MALFORMED, f"not JSON: {exc}"[:200]) from None
    if not isinstance(doc, dict):
        raise WireError(Code.INVALID, f"want a JSON object, got {type(doc).__name__}")
    doc.setdefault("kind", "detection")
    doc.setdefault("time_unix_s", arrived_unix_s)
    try:
        return PayloadDetection.model_validate(doc)
    except ValidationError as exc:
        raise validation_error(exc) from None


class DetectionPublisher:
    """Puts detections on the robot's key; repeats each target's latest every ``repeat_s``.
    Thread-safe: every input calls :meth:`publish`."""

    def __init__(self, session, key: str, *, repeat_s: float = REPEAT_S) -> None:
        import zenoh

        self.key = key
        self.repeat_s = repeat_s
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self._next_repeat = time.monotonic() + repeat_s
        self.published = 0
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)

    def publish(self, detection: PayloadDetection) -> None:
        payload = encode(detection)
        with self._lock:
            first = detection.target_id not in self._latest
            self._latest[detection.target_id] = payload
            self._pub.put(payload)
            self.published += 1
        if first:
            log.info("detected %s at (%.1f, %.1f)", detection.target_id, detection.x_m,
                     detection.y_m)

    def repeat_due(self) -> None:
        now = time.monotonic()
        with self._lock:
            if now < self._next_repeat:
                return
            self._next_repeat = now + self.repeat_s
            for payload in self._latest.values():
                self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()


class LineSource:
    """Splits one source's bytes into lines and hands each good one to ``publish``."""

    def __init__(self, name: str, publish: Callable[[PayloadDetection], None]) -> None:
        self.name = name
        self._publish = publish
        self._buffer = b""
        self.lines = 0
        self.bad = 0

    def feed(self, data: bytes, *, final: bool = False) -> None:
        self._buffer += data
        *lines, self._buffer = self._buffer.split(b"\n")
        if (final and self._buffer) or len(self._buffer) > MAX_LINE_BYTES:  # too long: an error
            lines, self._buffer = [*lines, self._buffer], b""
        for line in lines:
            self.line(line)

    def line(self, raw: bytes) -> None:
        raw = raw.strip()
        if not raw:
            return
        self.lines += 1
        try:
            detection = parse_line(raw, time.time())
        except WireError as exc:
            self.bad += 1
            if self.bad <= _BAD_LINES_LOGGED or self.bad % 100 == 0:
                log.warning("%s line %d: ignored (%s)", self.name, self.lines, exc)
            return
        self._publish(detection)


def parse_endpoint(spec: str) -> tuple[str, str, int]:
    kind, _, rest = spec.partition(":")
    host, _, port = rest.rpartition(":")
    if kind not in ("udp", "tcp") or not host or not port.isdigit():
        raise ConfigError(f"--input {spec}: want '-', udp:HOST:PORT or tcp:HOST:PORT")
    return kind, host, int(port)


class Inputs:
    """The sensor inputs: stdin, UDP sockets and TCP servers, read on one thread with select."""

    def __init__(self, specs: list[str], publish: Callable[[PayloadDetection], None]) -> None:
        self._publish = publish
        self._sources: dict[int, tuple[socket.socket | None, LineSource, str]] = {}
        self.bound: list[str] = []
        self.stdin_open = False
        for spec in specs:
            if spec == "-":
                self._sources[sys.stdin.fileno()] = (None, LineSource("stdin", publish), "stdin")
                self.stdin_open = True
                self.bound.append("stdin")
                continue
            kind, host, port = parse_endpoint(spec)
            sock = socket.socket(socket.AF_INET,
                                 socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM)
            if kind == "tcp":
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind((host, port))
            except OSError as exc:
                sock.close()
                self.close()
                raise ConfigError(f"--input {spec}: cannot bind: {exc.strerror}") from None
            if kind == "tcp":
                sock.listen(MAX_TCP_CLIENTS)
            name = f"{kind}:{host}:{sock.getsockname()[1]}"
            self.bound.append(name)
            self._sources[sock.fileno()] = (sock, LineSource(name, publish), kind)

    @property
    def endless(self) -> bool:
        """Whether an input that never ends (a socket) is open."""
        return any(kind in ("udp", "tcp") for _s, _l, kind in self._sources.values())

    def poll(self, timeout_s: float) -> None:
        """Read what is ready within ``timeout_s``."""
        if not self._sources:
            time.sleep(timeout_s)
            return
        ready, _, _ = select.select(list(self._sources), [], [], timeout_s)
        for fd in ready:
            sock, source, kind = self._sources[fd]
            if kind == "stdin":
                chunk = os.read(fd, 65536)
                source.feed(chunk, final=not chunk)
                if not chunk:
                    del self._sources[fd]
                    self.stdin_open = False
            elif kind == "udp":
                assert sock is not None
                data, peer = sock.recvfrom(65535)
                source.name = f"udp from {peer[0]}:{peer[1]}"
                source.feed(data, final=True)  # a datagram ends its last line
            elif kind == "tcp":
                assert sock is not None
                self._accept(sock)
            else:  # a TCP client
                assert sock is not None
                try:
                    chunk = sock.recv(65536)
                except OSError:
                    chunk = b""
                source.feed(chunk, final=not chunk)
                if not chunk:
                    del self._sources[fd]
                    sock.close()

    def _accept(self, server: socket.socket) -> None:
        conn, peer = server.accept()
        clients = sum(1 for _s, _l, kind in self._sources.values() if kind == "client")
        if clients >= MAX_TCP_CLIENTS:
            log.warning("tcp client %s:%d refused: %d clients already", *peer, clients)
            conn.close()
            return
        self._sources[conn.fileno()] = (conn, LineSource(f"tcp from {peer[0]}:{peer[1]}",
                                                         self._publish), "client")

    def close(self) -> None:
        for sock, _source, _kind in self._sources.values():
            if sock is not None:
                sock.close()
        self._sources.clear()


def check_rehearsal(mission: MissionConfig) -> None:
    """A rehearsal needs targets and the AOI tied to WGS84; :class:`ConfigError` if not."""
    if mission.frame is None:
        raise ConfigError(f"mission {mission.mission!r} has neither origin nor aoi_geojson: a "
                          "rehearsal needs the AOI tied to WGS84")
    if not mission.targets:
        raise ConfigError(f"mission {mission.mission!r} has no [[targets]] (id, x_m, y_m) to "
                          "rehearse with")


class Rehearsal:
    """A simulated sensor on a real (or SITL) vehicle: the mission's targets, the vehicle's
    GLOBAL_POSITION_INT on the payload's own MAVLink connection, a range."""

    def __init__(self, connection: str, mission: MissionConfig, range_m: float, *,
                 target_system: int, publish: Callable[[PayloadDetection], None],
                 rates_hz: float = 5.0) -> None:
        from adapters.mavlink_link import open_link, parse_endpoint
        from adapters.mavlink_session import Session

        check_rehearsal(mission)
        assert mission.frame is not None, "checked"
        self.frame = mission.frame
        self.sensor = RangeSensor([KnownTarget(target_id=t.id, x_m=t.x_m, y_m=t.y_m)
                                   for t in mission.targets], range_m)
        self._publish = publish
        self._rates_hz = rates_hz
        self._last: tuple[float, float] | None = None
        self._last_received = 0.0
        self._rates_requested = False
        self.connection = connection
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self._mavlink = mavlink
        link = open_link(parse_endpoint(connection))
        # An onboard component of the vehicle's own system: never counted as its GCS.
        self.session = Session(link, source_system=target_system,
                               source_component=mavlink.MAV_COMP_ID_CAMERA,
                               target_system=target_system, target_component=1,
                               heartbeat_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
        self.session.start()

    def poll(self) -> None:
        from adapters.mavlink_state import ekf_position_ok

        session, mavlink = self.session, self._mavlink
        if not self._rates_requested and session.latest("HEARTBEAT") is not None:
            self._rates_requested = True
            self._request_rates()
        received = session.latest("GLOBAL_POSITION_INT")
        ekf = session.latest("EKF_STATUS_REPORT")
        hb = session.latest("HEARTBEAT")
        if received is None or received[0] <= self._last_received or ekf is None:
            return
        self._last_received = received[0]
        armed = hb is not None and bool(hb[1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        gpi = received[1]
        if not ekf_position_ok(ekf[1].flags, armed) or (gpi.lat == 0 and gpi.lon == 0):
            self._last = None  # an untrusted stretch: no track across it
            return
        x, y = (float(v) for v in self.frame.to_local(gpi.lon / 1e7, gpi.lat / 1e7))
        x0, y0 = self._last if self._last is not None else (x, y)
        self._last = (x, y)
        for t in self.sensor.sense(x0, y0, x, y):
            self._publish(PayloadDetection(target_id=t.target_id, x_m=t.x_m, y_m=t.y_m,
                                           time_unix_s=time.time()))

    def _request_rates(self) -> None:
        mavlink = self._mavlink
        for name in ("GLOBAL_POSITION_INT", "EKF_STATUS_REPORT"):
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
            try:
                self.session.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id,
                                     1e6 / self._rates_hz, what=f"{name} at {self._rates_hz:g} Hz",
                                     timeout_s=1.0, retries=2)
            except AdapterError as exc:
                log.warning("%s; relying on the vehicle's stream rates", exc)

    def close(self) -> None:
        self.session.close()
