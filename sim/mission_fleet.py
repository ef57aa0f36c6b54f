"""The processes of one simulated mission on this machine: where their files go, which
loopback ports their routers listen on, how they link, how they authenticate (optionally:
``Scenario.secure``), and how to start each one."""

from __future__ import annotations

import socket
from dataclasses import dataclass, field
from pathlib import Path

from adapters.mavlink_config import DEFAULT_RATES_HZ
from protocol.errors import ConfigError
from protocol.geo import LocalFrame
from runtime.fleet import FleetFile
from runtime.fleet_init import init_fleet
from runtime.security import robot_connector, robot_listener
from sim.mission_procs import (
    Child,
    ProcessGroup,
    SwarmClient,
    endpoint,
    free_port,
    write_settings,
)
from sim.mission_scenario import Scenario


@dataclass
class Fleet:
    """Node servers on a ring of router links (each to the previous, the last back to the
    first: one lost node partitions nothing) and robot agents, each a client of one node's
    router with all the others as fallbacks.

    Secured (``secure`` "mtls" or "password"): ``swarm-fleet``'s credentials for every robot,
    node and the runner (operator "runner") in ``credentials/``, each process started with its
    base config and the endpoints docs/DEPLOY.md gives (mtls: tls/ everywhere; password: robots
    and the runner log in on tcp/, nodes link over tls/ on a second port). The fleet ACL does
    not let a node relay another node's declarations, so secured nodes link as a full mesh.
    """

    scenario: Scenario
    root: Path
    procs: ProcessGroup = field(init=False)
    ports: dict[str, int] = field(init=False)
    """Each node router's port for clients (robots, the runner)."""
    node_ports: dict[str, int] = field(init=False)
    """Each node router's port for the other nodes' links (password mode: a tls/ one)."""
    link_ports: dict[str, int] = field(init=False)
    """Where the other nodes' routers link to each node: ``node_ports`` unless a test puts a
    proxy in front of it (tests/helpers_proxy.py)."""
    host: str = "127.0.0.1"
    """The loopback address of the routers; the mission runner gives each mission its own
    (``mission_procs.mission_host``), so that missions run at once never share a port."""

    def __post_init__(self) -> None:
        self.root = self.root.resolve()  # the processes' configs name files by absolute path
        earlier = next(self.root.glob("**/*.mcap"), None)
        if earlier is not None:  # the summary reads every recording under the root
            raise ConfigError(f"{self.root}: holds another mission's recordings ({earlier}); "
                              "give a new or empty directory")
        self.root.mkdir(parents=True, exist_ok=True)
        sc = self.scenario
        self.procs = ProcessGroup(self.root / "logs", prefork=sc.prefork)
        self._clients: list[SwarmClient] = []
        self._control: SwarmClient | None = None
        self.ports = {n: free_port(host=self.host) for n in sc.node_ids}
        self.node_ports = ({n: free_port(host=self.host) for n in sc.node_ids}
                           if sc.secure == "password" else dict(self.ports))
        self.link_ports = dict(self.node_ports)
        self.control_port = free_port(host=self.host)
        self.mission_file = sc.write_mission(self.root)
        self.credentials = self.root / "credentials" if sc.secure != "off" else None
        fleet = self.fleet_document()
        write_settings(self.root / "config" / "fleet.toml", fleet)
        if sc.secure != "off" and self.credentials is not None:
            init_fleet(FleetFile.model_validate(fleet), self.credentials, auth=sc.secure)

    def fleet_document(self) -> dict:
        """Who is in this mission, as ``swarm-fleet init`` takes it (deploy/examples/fleet.toml):
        the robots, the nodes with the endpoints their routers listen on (tcp/ and tls/; a
        rehearsal's Unix sockets are no field link) and link to, and the runner when secured."""
        sc = self.scenario
        nodes = [{"id": n, "listen": [e for e in self.listen(n) if e.startswith(("tcp/", "tls/"))],
                  "connect": self.links(n)} for n in sc.node_ids]
        runners = {"runners": ["runner"]} if sc.secure != "off" else {}
        return {"mission": sc.mission, "robots": sc.robot_ids, **runners, "nodes": nodes}

    @property
    def _client_proto(self) -> str:
        return "tls" if self.scenario.secure == "mtls" else "tcp"

    @property
    def endpoints(self) -> list[str]:
        eps = [endpoint(self.ports[n], self._client_proto, self.host) for n in self.scenario.node_ids]
        # password mode: the logins go over TLS, the node's certificate verified (DEPLOY.md)
        return [robot_connector(e) for e in eps] if self.scenario.secure == "password" else eps

    def listen(self, node_id: str) -> list[str]:
        eps = [endpoint(self.ports[node_id], self._client_proto, self.host)]
        if self.node_ports[node_id] != self.ports[node_id]:
            eps.append(endpoint(self.node_ports[node_id], "tls", self.host))
        return eps

    def ring_peers(self, node_id: str) -> list[str]:
        """The nodes ``node_id`` links to: the previous one, and the first for the last."""
        ids = self.scenario.node_ids
        k = ids.index(node_id)
        if self.scenario.secure != "off":
            return ids[:k]
        peers = [] if k == 0 else [ids[k - 1]]
        if k == len(ids) - 1 and len(ids) > 2:
            peers.append(ids[0])
        return peers

    def links(self, node_id: str) -> list[str]:
        proto = "tcp" if self.scenario.secure == "off" else "tls"
        return [endpoint(self.link_ports[p], proto, self.host) for p in self.ring_peers(node_id)]

    def netns_of(self, ident: str) -> Path | None:
        """The network namespace process ``ident`` runs in (None: this one)."""
        return None

    def zenoh_base(self, ident: str) -> Path | None:
        """The base Zenoh config ``swarm-fleet`` generated for process ``ident`` (None: not
        secured)."""
        return None if self.credentials is None else self.credentials / ident / f"zenoh-{ident}.json5"

    def _secured(self, ident: str) -> dict[str, str]:
        base = self.zenoh_base(ident)
        return {"zenoh_config": str(base)} if base is not None else {}

    def _durability(self) -> list[str]:
        return [] if self.scenario.durable_writes else ["--no-durable-writes"]

    def node_state_dir(self, node_id: str) -> Path:
        return self.root / "nodes" / node_id

    def start_node(self, node_id: str, connect: list[str] | None = None, **settings) -> Child:
        """Start (or restart, on the same port and state directory) one node server."""
        config = {
            "node_id": node_id, "mission_file": str(self.mission_file),
            "fleet": self.scenario.robot_ids,
            "listen": [robot_listener(e) if self.scenario.secure == "password" and
                       e.startswith("tcp/") else e for e in self.listen(node_id)],
            "connect": self.links(node_id) if connect is None else connect,
            "state_dir": str(self.node_state_dir(node_id)), **self._secured(node_id), **settings,
        }
        path = write_settings(self.root / "config" / f"node-{node_id}.toml", config)
        return self.procs.start(node_id, "node_server", ["--config", str(path), *self._durability()],
                                self.netns_of(node_id))

    def robot_connect(self, robot_id: str) -> list[str]:
        eps = self.endpoints
        k = self.scenario.robot_ids.index(robot_id) % len(eps)
        return eps[k:] + eps[:k]

    def start_robot(self, robot_id: str, **settings) -> Child:
        """Start one robot agent. Its settings file is the one a vehicle installs (the
        simulated vehicle is its adapter section, ``adapter`` and ``[sim]``); what only a
        simulation takes, the stepped clock, a step budget and unsynced writes, goes on its command
        line."""
        sc = self.scenario
        x, y = sc.start_xy_m(robot_id)
        flags = ["--clock", sc.clock, *self._durability()]
        if (max_steps := settings.pop("max_steps", None)) is not None:
            flags += ["--max-steps", str(max_steps)]
        if sc.vehicle == "mavlink":
            settings = {"adapter": "mavlink", "mavlink": self.start_vehicle(robot_id, x, y),
                        **settings}
        config = {
            "robot_id": robot_id, "mission_file": str(self.mission_file),
            "connect": self.robot_connect(robot_id),
            "state_dir": str(self.root / "robots" / robot_id),
            "seed": sc.seed * 1000 + sc.robot_ids.index(robot_id),
            "record_decisions": sc.record_decisions,
            "exchange_timeout_s": sc.exchange_timeout_s,
            **({"sim_control": self.control_endpoints()} if self.control_endpoints() else {}),
            "adapter": "sim", "sim": {
                "start_x_m": x, "start_y_m": y, "speed_m_s": sc.speed_m_s,
                "time_scale": sc.time_scale, "sensor_range_m": sc.sensor_range_m,
                "targets": sc.target_positions(),
            },
            **self._secured(robot_id), **settings,
        }
        if config["adapter"] != "sim":
            del config["sim"]
        path = write_settings(self.root / "config" / f"robot-{robot_id}.toml", config)
        return self.procs.start(robot_id, "robot_agent", ["--config", str(path), *flags],
                                self.netns_of(robot_id))

    def start_vehicle(self, robot_id: str, x_m: float, y_m: float) -> dict:
        """A ``sim.mavlink_vehicle`` for ``robot_id`` at (x_m, y_m); its adapter settings.
        No readiness wait: the adapter waits for the vehicle's HEARTBEAT, and the agent
        declares its liveliness token only once its adapter started. It runs where its robot
        does (a netns mission: in the robot's namespace, whose loopback carries the MAVLink
        link, the vehicle's own cable, and whose links to the nodes its payload uses)."""
        sc = self.scenario
        lon, lat = LocalFrame(sc.origin_lat_deg, sc.origin_lon_deg).to_wgs84(x_m, y_m)
        port = free_port(kind=socket.SOCK_DGRAM)
        payload = [] if sc.secure != "off" or not sc.targets else [  # its payload: targets
            "--mission", sc.mission, "--robot-id", robot_id, "--mission-origin", f"{x_m},{y_m}",
            "--sensor-range-m", repr(sc.sensor_range_m),
            *(a for ep in self.robot_connect(robot_id) for a in ("--zenoh-connect", ep)),
            *(a for t in sc.target_positions()
              for a in ("--target", f"{t['id']}:{t['x_m']}:{t['y_m']}"))]
        self.procs.start(f"{robot_id}-vehicle", "sim.mavlink_vehicle", [
            "--listen", f"udpin:127.0.0.1:{port}", "--lat", repr(lat), "--lon", repr(lon),
            "--speed-m-s", repr(sc.speed_m_s), "--speedup", repr(sc.time_scale),
            "--no-control", "--log-level", "WARNING", *payload], self.netns_of(robot_id))
        # The agent's clock, supervision and fix ages in the vehicle's seconds, as against a
        # sped-up SITL. The simulator streams in wall seconds, so a position at least once a
        # vehicle second keeps fixes fresh by max_fix_age_s (vehicle seconds).
        position_hz = max(DEFAULT_RATES_HZ["GLOBAL_POSITION_INT"], sc.time_scale)
        return {"connection": f"udpout:127.0.0.1:{port}", "allow_arming": True,
                "vehicle_speedup": sc.time_scale,
                "rates_hz": DEFAULT_RATES_HZ | {"GLOBAL_POSITION_INT": position_hz}}

    def open(self) -> None:
        """Set up what the processes need before they start (the loopback needs nothing)."""

    def control_endpoints(self) -> list[str]:
        """Where the robots' control sessions reach the runner (``AgentConfig.sim_control``):
        its own router, unsecured missions only (a secured one goes through the nodes'
        routers, under the fleet ACL)."""
        if self.scenario.secure != "off":
            return []
        return [endpoint(self.control_port, "tcp", self.host)]

    def control(self) -> SwarmClient:
        """The runner's session for the stepped clock, the robots' step reports and their
        readiness: a router of its own that every robot's control session connects to
        (unsecured), else its client of the node routers."""
        if not self.control_endpoints():
            return self._clients[0] if self._clients else self.client()
        if self._control is None:
            self._control = SwarmClient(self.scenario.mission, [], mode="router",
                                        listen=self.control_endpoints())
            self._clients.append(self._control)
        return self._control

    def link_summary(self) -> dict:
        """What the network did, for the summary (the loopback: nothing to say)."""
        return {}

    def runner_mode(self) -> str:
        """How the runner's sessions reach the nodes: as a client of one router; secured, as a
        router linked to every node (the fleet ACL lets no node relay the clock or a robot's
        steps, docs/DEPLOY.md)."""
        return "client" if self.scenario.secure == "off" else "router"

    def client(self, connect: list[str] | None = None) -> SwarmClient:
        """A Zenoh session of the runner with the node routers (``runner_mode``; opening it
        waits until one accepts it)."""
        swarm = SwarmClient(self.scenario.mission, connect or self.endpoints,
                            self.zenoh_base("runner"), mode=self.runner_mode())
        self._clients.append(swarm)
        return swarm

    def close(self, grace_s: float = 30.0) -> dict[str, int]:
        """Stop every process (SIGTERM, then SIGKILL after ``grace_s``): the robots first,
        while their routers still run, then the nodes; and close the clients."""
        robots = [n for n in self.procs.children if n in self.scenario.robot_ids]
        codes = self.procs.stop(robots, grace_s=grace_s)
        codes.update(self.procs.stop(grace_s=grace_s))
        for c in self._clients:
            c.close()
        self._clients.clear()
        return codes

    def recordings(self) -> list[Path]:
        return sorted(self.root.glob("**/*.mcap"))
