"""A stand-in for systemd's ``$NOTIFY_SOCKET``: what a process under systemd tells it."""

from __future__ import annotations

import socket
import struct


class FakeSystemd:
    """A bound datagram socket that receives sd_notify messages, with the sender's pid."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.bind(address.replace("@", "\0", 1) if address.startswith("@") else address)
        self.sock.settimeout(10.0)
        self.env = {"NOTIFY_SOCKET": address}

    def receive(self) -> tuple[list[str], int]:
        data, ancdata, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(12))
        pid = -1
        for level, kind, payload in ancdata:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid = struct.unpack("iII", payload[:12])[0]
        return data.decode().split("\n"), pid

    def pending(self) -> bool:
        self.sock.setblocking(False)
        try:
            self.sock.recv(4096, socket.MSG_PEEK)
            return True
        except BlockingIOError:
            return False
        finally:
            self.sock.settimeout(10.0)

    def close(self) -> None:
        self.sock.close()

    def until(self, wanted: str, timeout_s: float = 10.0) -> list[str]:
        """Every assignment received up to and including ``wanted``, each within
        ``timeout_s``."""
        self.sock.settimeout(timeout_s)
        seen: list[str] = []
        try:
            while wanted not in seen:
                seen += self.receive()[0]
        finally:
            self.sock.settimeout(10.0)
        return seen
