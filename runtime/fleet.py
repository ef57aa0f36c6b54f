"""A fleet file (mission id, robots, nodes with their endpoints): who is in a deployed fleet,
validated as a whole before any credential is generated from it (``runtime.fleet_init``).

Example fleet file::

    mission = "bay"
    robots = ["r1", "r2"]
    runners = ["runner"]              # optional: the mission runner (stepped clock, watches all)
    operators = ["shore"]             # optional: the shore station (telemetry, status; read-only)
    node_interfaces = ["eth1"]        # optional: node powers only on links arriving there
    [[nodes]]
    id = "n1"
    listen = ["tls/10.42.0.11:7447"]
    [[nodes]]
    id = "n2"
    listen = ["tls/10.42.0.12:7447"]
    connect = ["tls/10.42.0.11:7447"]   # cable or radio link to n1
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol.config import ConfigError, describe_validation_error, load_document
from runtime.security import AuthMode, Kind, endpoint_address, fleet_acl

Identifier = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


class FleetError(ConfigError):
    """A fleet file or credentials directory that cannot be used; one line, naming the file."""


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FleetNode(_Frozen):
    """A node server: the endpoints its router listens on and the other nodes it links to."""

    id: Identifier
    listen: list[str] = Field(min_length=1)
    connect: list[str] = []
    hosts: list[str] = []
    """Extra DNS names or addresses others reach this node by (put in its certificate)."""

    def cert_names(self) -> list[str]:
        """Names the node's certificate carries: its listen addresses (not 0.0.0.0) and ``hosts``."""
        names: list[str] = []
        for e in self.listen:
            a = endpoint_address(e)
            if a and a[1] not in ("0.0.0.0", "::", "") and a[1] not in names:
                names.append(a[1])
        return names + [h for h in self.hosts if h not in names]


class FleetFile(_Frozen):
    """Who is in a deployed fleet; ``swarm-fleet init`` turns it into credentials and an ACL."""

    mission: Identifier
    robots: list[Identifier] = Field(min_length=1)
    nodes: list[FleetNode] = Field(min_length=1)
    runners: list[Identifier] = []
    """Clients that watch the whole mission and put the stepped clock (the mission runner)."""
    operators: list[Identifier] = []
    """Read-only clients (the shore station): robot and node telemetry, liveliness, node status;
    they may not query an exchange or put anything."""
    node_interfaces: list[Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:-]{1,15}$")]] = []
    """Network interfaces the links between nodes arrive on (the buoys' cable, e.g. ``eth1``);
    when given, a node's certificate gives node powers only there (the ACL's subject
    interfaces). Empty: on any interface."""
    cert_days: int = Field(default=825, ge=1, le=3650)
    ca_days: int = Field(default=3650, ge=1, le=36500)

    @model_validator(mode="after")
    def _consistent(self) -> FleetFile:
        seen: set[str] = set()
        for ident in [*self.robots, *(n.id for n in self.nodes), *self.runners, *self.operators]:
            if ident in seen:
                raise ValueError(f"id {ident!r} appears twice: robot, node, runner and operator "
                                 f"ids must all differ (each is a certificate common name)")
            seen.add(ident)
        for n in self.nodes:
            for e in [*n.listen, *n.connect]:
                a = endpoint_address(e)
                if a is None or a[0] not in ("tls", "tcp"):
                    raise ValueError(f"node {n.id}: endpoint {e!r} is not tls/<host>:<port> "
                                     f"or tcp/<host>:<port>")
            if not n.cert_names():
                raise ValueError(f"node {n.id} listens on no specific address: list the "
                                 f"names or addresses others reach it by in hosts")
        for n in self.nodes:
            for e in n.connect:
                proto, host, port = endpoint_address(e)  # type: ignore[misc]
                if not any(m.id != n.id and host in m.cert_names() and any(
                        (a := endpoint_address(x)) and a[0] == proto and a[2] == port for x in m.listen)
                        for m in self.nodes):
                    raise ValueError(f"node {n.id} connects to {e}, where no other node of the "
                                     f"fleet listens (add the host to that node's hosts)")
        return self

    def members(self) -> list[tuple[Kind, str]]:
        return ([("robot", r) for r in self.robots] + [("node", n.id) for n in self.nodes]
                + [("runner", u) for u in self.runners] + [("operator", o) for o in self.operators])

    def acl(self, auth: AuthMode, generations: dict[str, int] | None = None) -> dict[str, Any]:
        """The fleet's access-control list (``runtime.security.fleet_acl``); ``generations``:
        how often each id was rotated (``swarm-fleet rotate``)."""
        return fleet_acl(self.mission, self.robots, [n.id for n in self.nodes], self.operators,
                         auth, runners=self.runners, generations=generations,
                         node_interfaces=self.node_interfaces)

    def linked_from(self, node_id: str) -> list[str]:
        """The nodes that connect to node ``node_id`` (and so log in at its router)."""
        me = next(n for n in self.nodes if n.id == node_id)
        ports = {(a[0], a[2]) for e in me.listen if (a := endpoint_address(e))}
        out = []
        for m in self.nodes:
            for e in m.connect:
                a = endpoint_address(e)
                if m.id != node_id and a and a[1] in me.cert_names() and (a[0], a[2]) in ports:
                    out.append(m.id)
                    break
        return out

    def check_auth(self, auth: AuthMode) -> None:
        """Endpoints must fit the mode: all tls/ for mtls; for password, the nodes' tcp/
        endpoints are where robots log in (served as TLS with the node's certificate, see
        runtime.security.robot_listener) and nodes link over tls/ (mutual TLS)."""
        for n in self.nodes:
            protos = {endpoint_address(e)[0] for e in n.listen}  # type: ignore[index]
            if auth == "mtls" and protos != {"tls"}:
                raise FleetError(f"node {n.id} listens on {', '.join(n.listen)}: --auth mtls needs "
                                 f"tls/ endpoints only (a tcp/ listener would take anyone)")
            if auth == "password" and "tcp" not in protos:
                raise FleetError(f"node {n.id} listens on {', '.join(n.listen)}: --auth password "
                                 f"needs a tcp/ endpoint for the robots' logins (served as TLS "
                                 f"with the node's certificate)")
            for e in n.connect:
                if not e.startswith("tls/"):
                    raise FleetError(f"node {n.id} connects to {e}: links between nodes use "
                                     f"mutual TLS in both modes, give a tls/ endpoint")


def load_fleet(path: Path) -> FleetFile:
    """Read and validate a fleet file (TOML or JSON); :class:`FleetError` in one line."""
    try:
        doc = load_document(path)
        return FleetFile.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        if not err["loc"]:  # a check across fields: its message names them
            raise FleetError(f"{path}: {err['msg'].removeprefix('Value error, ')}") from None
        raise FleetError(f"{path}: {describe_validation_error(exc)}") from None
    except FleetError:
        raise
    except ConfigError as exc:
        raise FleetError(str(exc)) from None
