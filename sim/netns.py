"""``swarm-sim mission --network netns``: links as at sea, a robot reachable only near a node.

Every node server and robot agent runs in its own Linux network namespace, with addresses
in 198.18.0.0/15 (reserved for network testing, RFC 2544):

- backbone: the nodes' cable or radio between buoys, one bridge ``bb`` in the namespace
  ``<prefix>bb``; node k's port ``n<k>`` on it, its address 198.18.0.k/24. A partition is a
  bridge port taken down.
- access points: node k's bridge ``ap`` (198.19.k.1/24) in its namespace; robot r has one
  veth to each node's access point (robot end ``n<k>``, 198.19.k.(10 + r)/24), up only while
  its vehicle is within the mission's ``link_range_m`` of node k. The robot end is taken
  down (admin), which removes its route: a connect into a dead link fails at once.
- the runner's own plumbing, outside the simulated radio: Unix sockets (no network
  namespace) to every node router (status, convergence) and its control router for the
  robots (the stepped clock, step reports, positions). Secured (``--secure``), the nodes
  listen only as in the field (TLS on their two addresses, the fleet ACL) and the runner
  reaches them through a relay router of its own in a namespace ``<prefix>rn`` on the
  backbone bridge (198.18.0.254), which logs in with the runner's fleet identity.
- ``--vehicle mavlink``: each robot's vehicle simulator runs in the robot's namespace, whose
  loopback stands for the cable between the robot's computer and its autopilot; its payload
  reaches the nodes over the robot's links, as the agent does.

At paper scale (50 robots x 16 nodes) that is 16 + 800 veth pairs, created with one
``ip -batch`` for the root namespace and one per namespace (67 ``ip`` runs); the links then
change by netlink messages on a socket held open in each robot's namespace (no process per
change).

Nothing outlives the mission: namespaces are named ``pheronet-<runner pid>-...``; the runner
deletes them at its end, a reaper process deletes them when the runner's pipe closes (the
runner killed, even by SIGKILL), and each start sweeps those of runners no longer alive.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import math
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import zenoh

from protocol import keys
from protocol.config import load_mission
from protocol.messages import Fix, WireError, decode
from runtime.security import dumps_json5, merge
from runtime.settings import open_session, zenoh_config
from sim.mission_fleet import Fleet
from sim.mission_procs import CLONE_NEWNET, Child, MissionError, SwarmClient

PREFIX = "pheronet-"
NETNS_DIR = Path("/run/netns")
ZENOH_PORT = 7447
NODE_LINK_PORT = 7448
"""Secured by passwords: the port of a node's mutual-TLS listener for the other nodes (the
robots and the runner log in on ``ZENOH_PORT``), as docs/DEPLOY.md has it."""
RELAY_ADDRESS = "198.18.0.254"
LEASE_MS = 1000
"""Zenoh lease on every link of a netns mission (keep-alive 4 per lease): a link taken down
is noticed within about a second, so a robot's client moves to the node in range in time."""

_LIBC = ctypes.CDLL(None, use_errno=True)


def available() -> str | None:
    """None if this process can create network namespaces; else why not."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    name = f"{PREFIX}{os.getpid()}-probe"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot create a network namespace: {r.stderr.strip() or r.returncode}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


def ip_batch(lines: list[str], netns: str | None = None) -> None:
    """Run ``ip`` commands in one process (in namespace ``netns``); raise on a failure."""
    if not lines:
        return
    argv = ["ip", *(["-n", netns] if netns else []), "-batch", "-"]
    r = subprocess.run(argv, input="\n".join(lines) + "\n", capture_output=True, text=True)
    if r.returncode != 0:
        raise MissionError(f"ip {'-n ' + netns if netns else ''} -batch failed: "
                           f"{r.stderr.strip()[:300]}")


def namespaces(prefix: str = PREFIX) -> list[str]:
    """Names of the network namespaces starting with ``prefix``."""
    try:
        return sorted(p.name for p in NETNS_DIR.iterdir() if p.name.startswith(prefix))
    except OSError:
        return []


def remove(prefix: str, grace_s: float = 10.0) -> None:
    """Stop what still runs in the namespaces named ``prefix*`` (SIGTERM, then SIGKILL after
    ``grace_s``) and delete them; their veths and bridges go with them."""
    names = namespaces(prefix)
    deadline = time.monotonic() + grace_s
    for sig in (15, 9):
        pids = _pids_in(names)
        for pid in pids:
            with contextlib.suppress(OSError):
                os.kill(pid, sig)
        while pids and time.monotonic() < deadline:
            time.sleep(0.1)  # polling for the processes to exit after the signal
            pids = _pids_in(names)
        if not pids:
            break
        deadline = time.monotonic() + 2.0
    for n in names:
        subprocess.run(["ip", "netns", "del", n], capture_output=True)


def _pids_in(names: list[str]) -> list[int]:
    pids: list[int] = []
    for n in names:
        r = subprocess.run(["ip", "netns", "pids", n], capture_output=True, text=True)
        pids += [int(p) for p in r.stdout.split()]
    return pids


def sweep_stale() -> list[str]:
    """Delete the namespaces of mission runners that are no longer alive (a runner killed
    while its reaper was killed too); returns their prefixes."""
    stale = set()
    for n in namespaces():
        m = re.match(rf"{PREFIX}(\d+)-", n)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            stale.add(f"{PREFIX}{m.group(1)}-")
    for prefix in sorted(stale):
        remove(prefix, grace_s=2.0)
    return sorted(stale)


# -- the topology (pure) ------------------------------------------------------------------

@dataclass(frozen=True)
class Topology:
    """Names and addresses of one netns mission."""

    prefix: str
    node_ids: tuple[str, ...]
    robot_ids: tuple[str, ...]
    relay: bool = False
    """A namespace ``<prefix>rn`` on the backbone (``RELAY_ADDRESS``) for the runner's relay
    router (a secured mission: see :class:`NetnsFleet`)."""

    def __post_init__(self) -> None:
        if len(self.node_ids) > 250 or len(self.robot_ids) > 240:
            raise MissionError("--network netns: at most 250 nodes and 240 robots")

    @property
    def backbone_ns(self) -> str:
        return f"{self.prefix}bb"

    @property
    def relay_ns(self) -> str:
        return f"{self.prefix}rn"

    def ns(self, ident: str) -> str:
        return f"{self.prefix}{ident}"

    def node_k(self, node_id: str) -> int:
        return self.node_ids.index(node_id) + 1

    def backbone_address(self, node_id: str) -> str:
        return f"198.18.0.{self.node_k(node_id)}"

    def access_point(self, node_id: str) -> str:
        return f"198.19.{self.node_k(node_id)}.1"

    def robot_address(self, robot_id: str, node_id: str) -> str:
        return f"198.19.{self.node_k(node_id)}.{10 + self.robot_ids.index(robot_id) + 1}"

    def port(self, node_id: str) -> str:
        """Node ``node_id``'s port on the backbone bridge; also the robot end of its link
        to that node's access point."""
        return f"n{self.node_k(node_id)}"

    def robot_port(self, robot_id: str) -> str:
        """Robot ``robot_id``'s port on a node's access-point bridge."""
        return f"r{self.robot_ids.index(robot_id) + 1}"

    def setup(self) -> dict[str | None, list[str]]:
        """The ``ip -batch`` lines of the whole topology, by namespace (None: the root
        namespace, which only creates the namespaces and the veths placed into them)."""
        bb = self.backbone_ns
        root = [f"netns add {self.ns(i)}" for i in (*self.node_ids, *self.robot_ids)]
        root.insert(0, f"netns add {bb}")
        per: dict[str | None, list[str]] = {None: root}
        per[bb] = ["link set dev lo up", "link add name bb type bridge", "link set dev bb up"]
        for n in self.node_ids:
            root.append(f"link add name bb netns {self.ns(n)} type veth peer name "
                        f"{self.port(n)} netns {bb}")
            per[bb] += [f"link set dev {self.port(n)} master bb", f"link set dev {self.port(n)} up"]
            per[self.ns(n)] = [
                "link set dev lo up", f"addr add {self.backbone_address(n)}/24 dev bb",
                "link set dev bb up", "link add name ap type bridge",
                f"addr add {self.access_point(n)}/24 dev ap", "link set dev ap up"]
        if self.relay:
            root.insert(1, f"netns add {self.relay_ns}")
            root.append(f"link add name bb netns {self.relay_ns} type veth peer name rn "
                        f"netns {bb}")
            per[bb] += ["link set dev rn master bb", "link set dev rn up"]
            per[self.relay_ns] = ["link set dev lo up", f"addr add {RELAY_ADDRESS}/24 dev bb",
                                  "link set dev bb up"]
        for r in self.robot_ids:
            per[self.ns(r)] = ["link set dev lo up"]
            for n in self.node_ids:
                root.append(f"link add name {self.port(n)} netns {self.ns(r)} type veth peer "
                            f"name {self.robot_port(r)} netns {self.ns(n)}")
                per[self.ns(n)] += [f"link set dev {self.robot_port(r)} master ap",
                                    f"link set dev {self.robot_port(r)} up"]
                per[self.ns(r)].append(
                    f"addr add {self.robot_address(r, n)}/24 dev {self.port(n)}")
        return per


def in_range(x_m: float, y_m: float, nodes: dict[str, tuple[float, float]], range_m: float
             ) -> set[str]:
    """The nodes within ``range_m`` of (x_m, y_m): those a robot there has a link to."""
    return {n for n, (nx, ny) in nodes.items() if math.hypot(x_m - nx, y_m - ny) <= range_m}


# -- links by netlink ---------------------------------------------------------------------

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


# -- the fleet in namespaces ----------------------------------------------------------------

class NetnsFleet(Fleet):
    """:class:`Fleet` with every process in its own network namespace (see the module).

    Secured (``secure`` "mtls" or "password"), the nodes' routers listen as in the field, on
    their backbone and access-point addresses only, TLS (robots' logins in password mode),
    the fleet ACL enforced; a Unix socket would bypass both. The runner then reaches them
    through a relay router of its own (``python -m sim.netns relay``) in a namespace on the
    backbone bridge, linked to every node with the runner's fleet identity, as a shore
    station on the buoys' cable would be; the runner's own client talks to the relay over a
    Unix socket (its own machine)."""

    def __post_init__(self) -> None:
        sc = self.scenario
        self.prefix = f"{PREFIX}{os.getpid()}-{next(_missions)}-"
        self.topo = Topology(self.prefix, tuple(sc.node_ids), tuple(sc.robot_ids),
                             relay=sc.secure != "off")
        # Unix socket paths are short (108 bytes): a directory of their own in /tmp.
        self.sock_dir = Path(tempfile.mkdtemp(prefix=self.prefix, dir="/tmp"))
        super().__post_init__()  # the fleet's credentials name the endpoints: topo first
        self.zenoh_file = self.root / "zenoh-netns.json5"
        self.zenoh_file.write_text(json.dumps(NETNS_LEASE))
        mission = load_mission(sc.mission_document())
        self.node_xy = {n.id: (n.x_m, n.y_m) for n in mission.nodes}
        self.driver: LinkDriver | None = None
        self._reaper: subprocess.Popen | None = None
        self._control: SwarmClient | None = None
        self._relay_login: Path | None = None
        """The runner client's login at its relay (password mode; None: none needed)."""

    # endpoints
    def _unix(self, name: str) -> str:
        return f"unixsock-stream/{self.sock_dir / name}.sock"

    @property
    def endpoints(self) -> list[str]:
        """The runner's way to the node routers (Unix sockets, outside the radio; secured:
        to its relay)."""
        if self.scenario.secure != "off":
            return [self._unix("relay")]
        return [self._unix(n) for n in self.scenario.node_ids]

    def _tcp_or_tls(self) -> str:
        return {"off": "tcp", "mtls": "tls", "password": "tcp"}[self.scenario.secure]

    def listen(self, node_id: str) -> list[str]:
        t, proto = self.topo, self._tcp_or_tls()
        eps = [f"{proto}/{t.backbone_address(node_id)}:{ZENOH_PORT}",
               f"{proto}/{t.access_point(node_id)}:{ZENOH_PORT}"]
        if self.scenario.secure == "off":
            return [*eps, self._unix(node_id)]
        if self.scenario.secure == "password":
            eps.append(f"tls/{t.backbone_address(node_id)}:{NODE_LINK_PORT}")
        return eps

    def links(self, node_id: str) -> list[str]:
        """The same ring as on loopback (secured: the full mesh), over the backbone bridge."""
        proto = "tcp" if self.scenario.secure == "off" else "tls"
        port = NODE_LINK_PORT if self.scenario.secure == "password" else ZENOH_PORT
        return [f"{proto}/{self.topo.backbone_address(p)}:{port}"
                for p in self.ring_peers(node_id)]

    def _client_endpoint(self, address: str) -> str:
        """Where a robot or the relay reaches a node's router at ``address`` (password
        logins go over TLS, the node's certificate verified)."""
        return f"{'tcp' if self.scenario.secure == 'off' else 'tls'}/{address}:{ZENOH_PORT}"

    def robot_connect(self, robot_id: str) -> list[str]:
        """Every node's access point, the one it is launched at first: a Zenoh client opens
        on its first endpoint only (zenoh 1.10); once open it reconnects to whichever node
        has its link up."""
        x, y = self.scenario.start_xy_m(robot_id)
        order = sorted(self.scenario.node_ids, key=lambda n: math.hypot(
            self.node_xy[n][0] - x, self.node_xy[n][1] - y))
        return [self._client_endpoint(self.topo.access_point(n)) for n in order]

    def zenoh_base(self, ident: str) -> Path | None:
        """Every process's base config: the fleet's (secured), with the netns lease; the
        runner's client has none (it talks to its relay over a Unix socket)."""
        if ident == "runner":
            return self._relay_login
        fleet_base = super().zenoh_base(ident)
        if fleet_base is None:
            return self.zenoh_file
        mine = self.root / "config" / f"zenoh-{ident}-netns.json5"
        if not mine.exists():
            mine.parent.mkdir(parents=True, exist_ok=True)
            _write_secret(mine, dumps_json5(merge(_read_json5(fleet_base), NETNS_LEASE)))
        return mine

    # life cycle
    def open(self) -> None:
        sweep_stale()
        r_fd, w_fd = os.pipe()
        self._reaper = subprocess.Popen(
            [sys.executable, "-m", "sim.netns", "reap", self.prefix, str(self.sock_dir)],
            stdin=r_fd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True)
        os.close(r_fd)
        self._reaper_pipe = w_fd  # closed by close(), or by the kernel when the runner dies
        try:
            per = self.topo.setup()
            ip_batch(per.pop(None))
            for ns, lines in per.items():
                ip_batch(lines, ns)
            self.driver = LinkDriver(self.topo, self.node_xy, self.scenario.link_range_m)
            if self.topo.relay:
                self._start_relay()
        except BaseException:
            self._remove()
            raise

    def _start_relay(self) -> None:
        """The runner's relay router (see the class), with the runner's fleet identity."""
        base = super().zenoh_base("runner")
        assert base is not None, "a secured fleet has the runner's credentials"
        conf = merge(_read_json5(base), NETNS_LEASE,
                     {"transport": {"link": {"protocols": ["tls", "unixsock-stream"]}}})
        path = self.root / "config" / "zenoh-relay-netns.json5"
        path.parent.mkdir(parents=True, exist_ok=True)
        login = conf.get("transport", {}).get("auth", {}).get("usrpwd")
        if login is not None:
            # A router that logs in also asks those who connect to it for a login (zenoh
            # 1.10): the runner's client logs in with the runner's own.
            users = path.with_suffix(".users")
            _write_secret(users, f"{login['user']}:{login['password']}\n")
            conf = merge(conf, {"transport": {"auth": {"usrpwd": {
                "dictionary_file": str(users)}}}})
            self._relay_login = self.root / "config" / "zenoh-runner-netns.json5"
            _write_secret(self._relay_login, dumps_json5(
                {"transport": {"auth": {"usrpwd": {k: login[k] for k in ("user", "password")}}}}))
        _write_secret(path, dumps_json5(conf))
        nodes = [self._client_endpoint(self.topo.backbone_address(n))
                 for n in self.scenario.node_ids]
        self.procs.start("relay", "sim.netns", ["relay", str(path), self._unix("relay"),
                                                *nodes], NETNS_DIR / self.topo.relay_ns)

    def start_node(self, node_id: str, connect: list[str] | None = None, **settings) -> Child:
        return super().start_node(node_id, connect, zenoh_config=str(self.zenoh_base(node_id)),
                                  **settings)

    def start_robot(self, robot_id: str, **settings) -> Child:
        """Start a robot with a link to the node nearest its start (it is launched within
        reach of one: a Zenoh client opens only once a router accepts it); from its first
        fix on, the driver sets its links by its position."""
        assert self.driver is not None, "open() first"
        self.driver.set_links(robot_id, {self.driver.nearest(
            robot_id, self.scenario.start_xy_m(robot_id))})
        return super().start_robot(robot_id, sim_control=[self._unix("control")],
                                   zenoh_config=str(self.zenoh_base(robot_id)), **settings)

    def netns_of(self, ident: str) -> Path | None:
        return NETNS_DIR / self.topo.ns(ident)

    def runner_mode(self) -> str:
        return "client"  # of its relay, which links to every node (see the class)

    def control(self) -> SwarmClient:
        """The runner's control router (Unix socket) for the robots' second session."""
        if self._control is None:
            self._control = SwarmClient(self.scenario.mission, [], mode="router",
                                        listen=[self._unix("control")])
            self._clients.append(self._control)
            assert self.driver is not None
            self.driver.follow(self._control.session, self.scenario.mission)
        return self._control

    def close(self, grace_s: float = 30.0) -> dict[str, int]:
        try:
            if self.driver is not None:
                self._recover()
                self.driver.close()
            return super().close(grace_s)
        finally:
            self._remove()

    def _recover(self) -> None:
        """Links to the nearest node for every robot still running, and wait (bounded) until
        its client is back with a router: a Zenoh client closed while it reconnects waits
        10 s and fails (zenoh 1.10)."""
        assert self.driver is not None
        self.driver.recover(self.scenario.start_xy_m())
        running = [r for r in self.scenario.robot_ids if r in self.procs.children]
        if self._clients and running:
            with contextlib.suppress(MissionError):
                self._clients[0].wait_alive("robot", running, timeout_s=10.0)

    def _remove(self) -> None:
        remove(self.prefix, grace_s=5.0)
        shutil.rmtree(self.sock_dir, ignore_errors=True)
        if self._reaper is not None:
            os.close(self._reaper_pipe)
            self._reaper.wait()
            self._reaper = None

    def link_summary(self) -> dict:
        d = self.driver
        if d is None:
            return {}
        return {"network": {"link_ups": dict(d.link_ups), "reconnects": dict(d.reconnects),
                            "link_events": [list(e) for e in d.events]}}


_missions = iter(range(1 << 30))

NETNS_LEASE = {"transport": {"link": {"tx": {"lease": LEASE_MS, "keep_alive": 4}}}}


def _write_secret(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch(mode=0o600)
    path.write_text(text)


def _read_json5(path: Path) -> dict:
    """A base config ``swarm-fleet`` wrote (``runtime.security.dumps_json5``: JSON under
    ``//`` comment lines)."""
    return json.loads("\n".join(line for line in path.read_text().splitlines()
                                if not line.lstrip().startswith("//")))


def _relay(config_file: str, listen: str, nodes: list[str]) -> int:
    """The runner's relay router: listen on ``listen`` (the runner's Unix socket), link to
    every node's router at ``nodes``, until SIGTERM."""
    import signal

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = zenoh_config("router", [listen], nodes, Path(config_file))
    with open_session(conf, "the mission runner's relay", links=len(nodes)):
        stop.wait()
    return 0


def _reap(prefix: str, sock_dir: str) -> int:
    """The reaper: block until the runner's end of the pipe closes (its normal end, or its
    death), then remove what is left of its namespaces."""
    if not prefix.startswith(PREFIX):
        print(f"sim.netns reap: {prefix!r} is not a pheronet prefix", file=sys.stderr)
        return 2
    while sys.stdin.buffer.read(4096):
        pass
    remove(prefix)
    shutil.rmtree(sock_dir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 5 and sys.argv[1] == "relay":
        sys.exit(_relay(sys.argv[2], sys.argv[3], sys.argv[4:]))
    if len(sys.argv) == 4 and sys.argv[1] == "reap":
        import signal
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(s, signal.SIG_IGN)  # it must outlive the runner's stop
        sys.exit(_reap(sys.argv[2], sys.argv[3]))
    print("usage: python -m sim.netns reap PREFIX SOCK_DIR | relay CONFIG LISTEN NODE...",
          file=sys.stderr)
    sys.exit(2)
