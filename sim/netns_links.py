"""The links of a netns mission (sim/netns.py): set up and down by netlink messages on a
socket held open in each namespace (no process per change), as the vehicles' fixes bring the
robots within and out of range of the nodes."""

from __future__ import annotations

import ctypes
import functools
import math
import os
import socket
import struct
import threading
import time

import zenoh

from protocol import keys
from protocol.messages import Fix, WireError, decode
from sim.mission_procs import CLONE_NEWNET, MissionError
from sim.netns import NETNS_DIR
from sim.netns_topology import Topology, in_range

_LIBC = ctypes.CDLL(None, use_errno=True)

RTM_SETLINK, NLM_F_REQUEST, NLM_F_ACK, NLMSG_ERROR = 19, 1, 4, 2
IFLA_IFNAME, IFF_UP = 3, 1


class Netlink:
    """A NETLINK_ROUTE socket opened inside one network namespace (a thread enters it and
    opens the socket; the socket stays bound to that namespace): links set up or down with
    one message and its acknowledgement, no process per change."""

    def __init__(self, netns: str) -> None:
        box: list[socket.socket | BaseException] = []

        def open_inside() -> None:  # setns(2) moves only the calling thread
            try:
                fd = os.open(NETNS_DIR / netns, os.O_RDONLY)
                try:
                    if _LIBC.setns(fd, CLONE_NEWNET) != 0:
                        raise OSError(ctypes.get_errno(), f"setns {netns}")
                finally:
                    os.close(fd)
                box.append(socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, 0))
            except BaseException as exc:  # handed to the caller
                box.append(exc)

        t = threading.Thread(target=open_inside)
        t.start()
        t.join()
        if isinstance(box[0], BaseException):
            raise MissionError(f"netlink in {netns}: {box[0]}")
        self.sock = box[0]
        self.sock.bind((0, 0))
        self._seq = 0
        self._lock = threading.Lock()

    def set_up(self, ifname: str, up: bool) -> None:
        name = ifname.encode() + b"\0"
        attr = struct.pack("HH", 4 + len(name), IFLA_IFNAME) + name
        attr += b"\0" * (-len(attr) % 4)
        body = struct.pack("BxHiII", socket.AF_UNSPEC, 0, 0, IFF_UP if up else 0, IFF_UP) + attr
        with self._lock:
            self._seq += 1
            self.sock.send(struct.pack("IHHII", 16 + len(body), RTM_SETLINK,
                                       NLM_F_REQUEST | NLM_F_ACK, self._seq, 0) + body)
            reply = self.sock.recv(4096)
        _len, kind, _flags, _seq, _pid = struct.unpack_from("IHHII", reply)
        error = struct.unpack_from("i", reply, 16)[0] if kind == NLMSG_ERROR else 0
        if error:
            raise MissionError(f"netlink: set {ifname} {'up' if up else 'down'}: "
                               f"{os.strerror(-error)}")

    def close(self) -> None:
        self.sock.close()


class LinkDriver:
    """Drives every robot's links from its vehicle's trusted fixes (``keys.robot_position``
    on the runner's control session): the link to node k is up while the robot is within
    ``link_range_m`` of it. Counts what the network did."""

    def __init__(self, topo: Topology, nodes: dict[str, tuple[float, float]], range_m: float
                 ) -> None:
        self.topo, self.nodes, self.range_m = topo, nodes, range_m
        self.up: dict[str, set[str]] = {r: set() for r in topo.robot_ids}
        self.link_ups = dict.fromkeys(topo.robot_ids, 0)
        self.reconnects = dict.fromkeys(topo.robot_ids, 0)
        """Link-ups that found the robot with no other link: its client had to reconnect."""
        self.events: list[tuple[str, str, bool, int]] = []
        """(robot, node, up, wall time_ns) of every link that came up or went down."""
        self.frozen: set[str] = set()
        """Robots whose links the driver no longer changes (held by a test, or recovered)."""
        self.position: dict[str, tuple[float, float]] = {}
        self._nl = {r: Netlink(topo.ns(r)) for r in topo.robot_ids}
        self._backbone = Netlink(topo.backbone_ns)
        self._ap: dict[str, Netlink] = {}
        self._subs: list[zenoh.Subscriber] = []
        self._lock = threading.Lock()

    def follow(self, session: zenoh.Session, mission: str) -> None:
        for r in self.topo.robot_ids:
            self._subs.append(session.declare_subscriber(
                keys.robot_position(mission, r), functools.partial(self._on_position, r)))

    def _on_position(self, robot_id: str, sample: zenoh.Sample) -> None:
        try:
            fix = decode(sample.payload.to_bytes(), Fix)
        except WireError:
            return
        self.position[robot_id] = (fix.x_m, fix.y_m)
        if robot_id not in self.frozen:
            self.set_links(robot_id, in_range(fix.x_m, fix.y_m, self.nodes, self.range_m))

    def nearest(self, robot_id: str, default_xy: tuple[float, float]) -> str:
        x, y = self.position.get(robot_id, default_xy)
        return min(self.nodes, key=lambda n: math.hypot(self.nodes[n][0] - x,
                                                        self.nodes[n][1] - y))

    def recover(self, default_xy: tuple[float, float]) -> None:
        """The mission is over: every robot gets a link to its nearest node (they are
        recovered, or surface), so that each stops with its session to a router in hand."""
        self.frozen.update(self.topo.robot_ids)
        for r in self.topo.robot_ids:
            self.set_links(r, self.up[r] | {self.nearest(r, default_xy)})

    def set_links(self, robot_id: str, want: set[str]) -> None:
        with self._lock:
            have = self.up[robot_id]
            for n in sorted(have - want):
                self._nl[robot_id].set_up(self.topo.port(n), False)
                self.events.append((robot_id, n, False, time.time_ns()))
            for n in sorted(want - have):
                self._nl[robot_id].set_up(self.topo.port(n), True)
                self.link_ups[robot_id] += 1
                self.reconnects[robot_id] += not (have & want)
                self.events.append((robot_id, n, True, time.time_ns()))
            self.up[robot_id] = set(want)

    def backbone(self, node_id: str, up: bool) -> None:
        """Take node ``node_id``'s backbone bridge port down (a partition) or up (heal)."""
        self._backbone.set_up(self.topo.port(node_id), up)

    def access_point(self, node_id: str, up: bool) -> None:
        """Take node ``node_id``'s access point down (every robot's link to it) or up."""
        with self._lock:
            if node_id not in self._ap:
                self._ap[node_id] = Netlink(self.topo.ns(node_id))
            self._ap[node_id].set_up("ap", up)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for nl in (*self._nl.values(), *self._ap.values(), self._backbone):
            nl.close()

