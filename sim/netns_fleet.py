"""The fleet of a netns mission (sim/netns.py): every node server and robot agent in its own
network namespace, reached over the simulated backbone and access points."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from protocol.config import load_mission
from runtime.security import dumps_json5, merge
from sim.mission_fleet import Fleet
from sim.mission_procs import Child, MissionError, SwarmClient
from sim.netns import NETNS_DIR, PREFIX, ip_batch, remove, sweep_stale
from sim.netns_links import LinkDriver
from sim.netns_topology import Topology

ZENOH_PORT = 7447
NODE_LINK_PORT = 7448
"""Secured by passwords: the port of a node's mutual-TLS listener for the other nodes (the
robots and the runner log in on ``ZENOH_PORT``), as docs/DEPLOY.md has it."""
LEASE_MS = 1000
"""Zenoh lease on every link of a netns mission (keep-alive 4 per lease): a link taken down
is noticed within about a second, so a robot's client moves to the node in range in time."""


class NetnsFleet(Fleet):
    """:class:`Fleet` with every process in its own network namespace (see sim/netns.py).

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

