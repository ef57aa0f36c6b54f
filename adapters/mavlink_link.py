"""Byte links to a MAVLink peer, named by the connection strings MAVProxy and QGroundControl use.

``udpin:HOST:PORT`` listens and answers whoever spoke last; ``udpout:HOST:PORT`` sends to a
listening peer; ``tcp:HOST:PORT`` connects (ArduPilot SITL listens on 5760) and reconnects when
the peer goes away; ``tcpin:HOST:PORT`` accepts one client at a time; a path such as
``/dev/ttyUSB0``, ``/dev/ttyUSB0:57600`` or ``serial:/dev/ttyUSB0,57600`` is a serial port in raw
mode. No pymavlink here: the MAVLink framing lives in the session above.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import socket
import termios
import time
import tty
from dataclasses import dataclass
from typing import Literal

from adapters.base import AdapterError

log = logging.getLogger(__name__)

Kind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]
_ALIASES: dict[str, Kind] = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout",
                             "tcp": "tcp", "tcpin": "tcpin"}
_USAGE = ("expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT "
          "or a serial device such as /dev/ttyUSB0:57600")
_RECONNECT_S = 1.0


class LinkError(AdapterError):
    """A link that cannot be opened or used; the message names the connection string."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string."""

    kind: Kind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(text: str, baud: int = 57600) -> Endpoint:
    """Parse ``text``; ``baud`` applies to a serial device that names no baud rate."""
    text = text.strip()
    if text.startswith("serial:"):
        text = text.removeprefix("serial:")
    if text.startswith("/"):
        device, sep, rate = text.replace(",", ":").partition(":")
        if sep and not rate.isdigit():
            raise LinkError(f"connection {text!r}: baud rate {rate!r} is not a number")
        return Endpoint("serial", device=device, baud=int(rate) if sep else baud)
    scheme, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in _ALIASES or not host or not port.isdigit() or int(port) > 65535:
        raise LinkError(f"connection {text!r}: {_USAGE}")
    return Endpoint(_ALIASES[scheme], host=host, port=int(port))


def open_link(endpoint: Endpoint, connect_timeout_s: float = 10.0) -> Link:
    """Open ``endpoint``; a ``tcp`` client retries until ``connect_timeout_s`` has passed."""
    if endpoint.kind == "serial":
        return SerialLink(endpoint)
    if endpoint.kind in ("udpin", "udpout"):
        return UdpLink(endpoint)
    if endpoint.kind == "tcpin":
        return TcpServerLink(endpoint)
    return TcpClientLink(endpoint, connect_timeout_s)


class Link:
    """Bytes to and from one peer. ``recv`` waits at most ``timeout_s`` and may return b""."""

    endpoint: Endpoint

    @property
    def connected(self) -> bool:
        """Whether there is a peer to send to (a listening link has heard from one)."""
        return True

    @property
    def local_port(self) -> int:
        """The bound port, for links opened on port 0."""
        return self.endpoint.port

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def recv(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __str__(self) -> str:
        return str(self.endpoint)


def _readable(fd, timeout_s: float) -> bool:
    return bool(select.select([fd], [], [], max(0.0, timeout_s))[0])


class UdpLink(Link):
    """``udpin`` binds and replies to the last sender; ``udpout`` sends to a fixed address."""

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        try:
            if endpoint.kind == "udpin":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind((endpoint.host, endpoint.port))
            else:
                self._peer = (socket.gethostbyname(endpoint.host), endpoint.port)
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"connection {endpoint}: {exc.strerror or exc}") from None

    @property
    def connected(self) -> bool:
        return self._peer is not None

    @property
    def local_port(self) -> int:
        return self._sock.getsockname()[1]

    def send(self, data: bytes) -> None:
        if self._peer is None:
            return  # udpin: nobody has spoken yet
        try:
            self._sock.sendto(data, self._peer)
        except OSError as exc:
            log.debug("%s: send failed: %s", self, exc)

    def recv(self, timeout_s: float) -> bytes:
        if not _readable(self._sock, timeout_s):
            return b""
        try:
            data, addr = self._sock.recvfrom(65535)
        except OSError as exc:  # e.g. ICMP port unreachable reported on the next read
            log.debug("%s: receive failed: %s", self, exc)
            return b""
        if self.endpoint.kind == "udpin" and addr != self._peer:
            if self._peer is not None:
                log.info("%s: peer changed from %s:%d to %s:%d", self, *self._peer, *addr)
            self._peer = addr
        return data

    def close(self) -> None:
        self._sock.close()


class _StreamLink(Link):
    """A TCP link: one connected socket at a time, which may come and go."""

    _conn: socket.socket | None = None

    @property
    def connected(self) -> bool:
        return self._conn is not None

    def send(self, data: bytes) -> None:
        if self._conn is None:
            return
        try:
            self._conn.sendall(data)
        except OSError as exc:
            self._drop(f"send failed: {exc.strerror or exc}")

    def _read(self, timeout_s: float) -> bytes:
        assert self._conn is not None
        if not _readable(self._conn, timeout_s):
            return b""
        try:
            data = self._conn.recv(65536)
        except OSError as exc:
            self._drop(f"receive failed: {exc.strerror or exc}")
            return b""
        if not data:
            self._drop("peer closed the connection")
        return data

    def _drop(self, why: str) -> None:
        log.warning("%s: %s", self, why)
        if self._conn is not None:
            self._conn.close()
        self._conn = None

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


class TcpClientLink(_StreamLink):
    """Connects to a listening vehicle (ArduPilot SITL's serial port 0 is tcp:5760)."""

    def __init__(self, endpoint: Endpoint, connect_timeout_s: float) -> None:
        self.endpoint = endpoint
        self._next_try = 0.0
        deadline = time.monotonic() + connect_timeout_s
        while not self._connect():
            if time.monotonic() >= deadline:
                raise LinkError(
                    f"connection {endpoint}: nothing accepts TCP connections there "
                    f"after {connect_timeout_s:.1f} s"
                )
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))

    def _connect(self) -> bool:
        self._next_try = time.monotonic() + _RECONNECT_S
        try:
            conn = socket.create_connection((self.endpoint.host, self.endpoint.port), timeout=2.0)
        except OSError:
            return False
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        return True

    def recv(self, timeout_s: float) -> bytes:
        if self._conn is None:
            if time.monotonic() < self._next_try or not self._connect():
                time.sleep(min(timeout_s, 0.05))
                return b""
            log.info("%s: reconnected", self)
        return self._read(timeout_s)


class TcpServerLink(_StreamLink):
    """Listens and serves one client at a time; a new client replaces a lost one. With
    ``listening=False`` the port is bound but refuses connections until :meth:`listen`, as
    SITL's further serial ports do until its first has a client."""

    def __init__(self, endpoint: Endpoint, *, listening: bool = True) -> None:
        self.endpoint = endpoint
        self.listening = False
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._server.bind((endpoint.host, endpoint.port))
        except OSError as exc:
            self._server.close()
            raise LinkError(f"connection {endpoint}: {exc.strerror or exc}") from None
        if listening:
            self.listen()

    def listen(self) -> None:
        # a backlog of one: a second client's connection completes and waits, hearing nothing
        self._server.listen(1)
        self.listening = True

    @property
    def local_port(self) -> int:
        return self._server.getsockname()[1]

    def recv(self, timeout_s: float) -> bytes:
        if self._conn is None:
            if not self.listening:
                time.sleep(timeout_s)
                return b""
            if not _readable(self._server, timeout_s):
                return b""
            conn, addr = self._server.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conn = conn
            log.info("%s: client %s:%d connected", self, *addr)
            return b""
        return self._read(timeout_s)

    def close(self) -> None:
        super().close()
        self._server.close()


class SerialLink(Link):
    """A serial port in raw mode at the endpoint's baud rate (termios; no pyserial needed)."""

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        speed = getattr(termios, f"B{endpoint.baud}", None)
        if speed is None:
            raise LinkError(f"connection {endpoint}: unsupported baud rate {endpoint.baud}")
        try:
            self._fd = os.open(endpoint.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkError(f"connection {endpoint}: {exc.strerror}") from None
        try:
            tty.setraw(self._fd)
            attrs = termios.tcgetattr(self._fd)
            attrs[2] |= termios.CLOCAL | termios.CREAD
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(self._fd)
            raise LinkError(f"connection {endpoint}: not a serial port ({exc})") from None

    def send(self, data: bytes) -> None:
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view and time.monotonic() < deadline:
            try:
                view = view[os.write(self._fd, view):]
            except BlockingIOError:
                select.select([], [self._fd], [], 0.05)
            except OSError as exc:
                log.warning("%s: write failed: %s", self, exc.strerror)
                return

    def recv(self, timeout_s: float) -> bytes:
        if not _readable(self._fd, timeout_s):
            return b""
        try:
            return os.read(self._fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno != errno.EAGAIN:
                log.warning("%s: read failed: %s", self, exc.strerror)
                time.sleep(min(timeout_s, 0.1))
            return b""

    def close(self) -> None:
        if self._fd >= 0:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = -1
