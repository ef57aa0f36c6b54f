"""The secured Zenoh of a deployed fleet: config fragments for mutual TLS or username/password,
the fleet's access-control list, and session helpers that turn Zenoh's silent refusals into
sentences.

Key layout the ACL is written for (``B = pheronet/<mission>``)::

    B/node/<node>/exchange/<robot>   queryable of the node; the robot id is the LAST chunk, so
                                     the ACL binds a robot's authenticated identity to the only
                                     exchange keys it may query, and the node server checks
                                     that the request's robot id equals that chunk
    B/node/<node>/status             queryable of the node, read by robots and operators
    B/node/<node>/sync, /replica     anti-entropy queryable and replication puts between nodes
    B/node/<node>/alive              liveliness token of the node
    B/robot/<robot>/alive, /step     liveliness token and stepped-clock acks of the robot
    B/clock                          stepped clock, put by an operator (the mission runner)

Identities: in ``mtls`` mode every process presents a certificate of the fleet CA whose common
name is its id (``<id>.<n>`` after ``n`` rotations: :func:`common_name`); in ``password`` mode
robots, runners and operators log in with a username (their id) and password over TLS: the
node presents its certificate of the fleet CA, which the client verifies (name included), but
asks none of the client (``enable_mtls=false`` on that endpoint). Nodes link to each other over
mutual TLS in both modes, and only a node's certificate gives node powers: Zenoh makes a router
that links log in too, so a node has a login, but that login is the subject of no policy
(on the robots' port it gets nothing).

The ACL is enforced by each node's embedded router (default deny); :data:`ACCESS` is the one
table of what each kind of identity may do (ingress rules: what it may send; egress: what it
may receive). In short: a robot queries its own exchanges and any status and publishes under
its own keys; a node serves and publishes under its own keys, asks others' sync and status,
forwards its clients' subscriptions and relays robots' telemetry and liveliness, and never
queries an exchange or puts the clock; the mission runner watches everything and puts the
clock; an operator (the shore station) reads telemetry, liveliness and status.
"""

from __future__ import annotations

import base64
import json
import logging
import socket
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from protocol import keys
from protocol.config import ConfigError

log = logging.getLogger(__name__)

AuthMode = Literal["mtls", "password"]
Kind = Literal["robot", "node", "runner", "operator"]
Flow = Literal["ingress", "egress"]

MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
            "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
"""Every message kind Zenoh 1.x access control filters."""


class SecurityError(ConfigError):
    """Root of this module's errors: a secured session that cannot work, said in one sentence."""


class LoginRefused(SecurityError):
    """A Zenoh session could not open: a refused login, a wrong endpoint or a busy port."""


class AccessDenied(SecurityError):
    """The fleet ACL forbids this operation; Zenoh would drop it without a word."""


class IdentityMismatch(SecurityError):
    """A request claims a robot id other than the one its key (and so its login) carries."""


# ---------------------------------------------------------------- keys and identity

def exchange_key(mission: str, node: str, robot: str) -> str:
    """``pheronet/<mission>/node/<node>/exchange/<robot>``: the key layout this ACL is for
    (``protocol.keys.exchange``)."""
    return keys.exchange(mission, node, robot)


def exchange_requester(key: str) -> str:
    """The robot id of an exchange key (its last chunk): under the fleet ACL, the identity
    that sent the query (only that robot may query it); raises :class:`IdentityMismatch` for
    a key that does not end in ``exchange/<robot>``."""
    chunks = str(key).split("/")
    if len(chunks) < 2 or chunks[-2] != "exchange" or not chunks[-1] or "*" in chunks[-1]:
        raise IdentityMismatch(f"{key} is not an exchange key ending in exchange/<robot>")
    return chunks[-1]


def common_name(ident: str, generation: int = 0) -> str:
    """The certificate common name of ``ident`` after ``generation`` rotations: the id itself,
    then ``<id>.<generation>`` (ids hold no dot), so that the ACL of a rotated identity no
    longer matches its older certificates, which stay valid until they expire."""
    return ident if generation == 0 else f"{ident}.{generation}"


# ---------------------------------------------------------------- the access table

SELF = "<self>"
"""In :data:`ACCESS`: the identity's own id (its robot or node chunk)."""
ANY = keys.ANY

KeyRef = tuple[Any, ...]
"""A ``protocol.keys`` function and its arguments after the mission (:data:`SELF`, ``ANY``)."""


@dataclass(frozen=True)
class Grant:
    """One allow rule of :data:`ACCESS`: ``messages`` of ``flow`` on ``keys``, and why."""

    flow: Flow
    messages: tuple[str, ...]
    keys: tuple[KeyRef, ...]
    why: str

    def key_exprs(self, mission: str, ident: str) -> list[str]:
        return [fn(mission, *(ident if a == SELF else a for a in args))
                for fn, *args in self.keys]


def _g(flow: Flow, messages: Iterable[str], refs: Iterable[KeyRef], why: str) -> Grant:
    return Grant(flow, tuple(messages), tuple(refs), why)


_MINE_AS_ROBOT: tuple[KeyRef, ...] = ((keys.exchange, ANY, SELF), (keys.status, ANY))
_ROBOT_OWN: tuple[KeyRef, ...] = ((keys.robot_all, SELF),)
_MISSION: tuple[KeyRef, ...] = ((keys.mission_all,),)
_WATCH = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")

ACCESS: dict[Kind, tuple[Grant, ...]] = {
    "robot": (
        _g("ingress", ["query"], _MINE_AS_ROBOT, "its own exchanges; any node's status"),
        _g("ingress", ["put", "liveliness_token"], _ROBOT_OWN,
           "its step, position, telemetry, liveliness; its TRN and payload processes share "
           "the identity"),
        _g("ingress", ["declare_subscriber"], [(keys.clock,), *_ROBOT_OWN],
           "the stepped clock; its own TRN fixes and detections"),
        _g("ingress", ["declare_liveliness_subscriber", "liveliness_query"],
           [(keys.node_alive, ANY)], "which nodes are in reach"),
        _g("egress", ["reply", "declare_queryable"], _MINE_AS_ROBOT, "the answers it asked for"),
        _g("egress", ["put"], [(keys.clock,), *_ROBOT_OWN], "what it subscribed to"),
        _g("egress", ["liveliness_token"], [(keys.node_alive, ANY)], "nodes' liveliness"),
        _g("egress", ["declare_subscriber"], _ROBOT_OWN, "who listens to its own keys"),
    ),
    "node": (
        _g("ingress", MESSAGES, [(keys.node_all, SELF)],
           "serves, replies and publishes under its own keys (exchange, status, sync, "
           "replica, alive, telemetry)"),
        _g("ingress", ["query"], [(keys.sync, ANY), (keys.status, ANY)],
           "anti-entropy; the status queries of clients attached to it"),
        _g("ingress", _WATCH, _MISSION,
           "its router forwards its clients' subscriptions and liveliness interest"),
        _g("ingress", ["put"], [(keys.robot_telemetry, ANY)],
           "relays robots' telemetry to a shore station attached elsewhere"),
        _g("ingress", ["liveliness_token"], [(keys.robot_alive, ANY)],
           "relays robots' liveliness"),
        _g("egress", MESSAGES, _MISSION, "a router receives what it routes"),
    ),
    "runner": (
        _g("ingress", _WATCH, _MISSION, "watches the whole mission"),
        _g("ingress", ["query"], [(keys.status, ANY)], "nodes' status"),
        _g("ingress", ["put"], [(keys.clock,)], "the stepped clock"),
        _g("egress", MESSAGES, _MISSION, "what it watches"),
    ),
    "operator": (
        _g("ingress", ["declare_subscriber"],
           [(keys.robot_telemetry, ANY), (keys.node_telemetry, ANY)], "live telemetry"),
        _g("ingress", ["declare_liveliness_subscriber", "liveliness_query"],
           [(keys.robot_alive, ANY), (keys.node_alive, ANY)], "who is up"),
        _g("ingress", ["query"], [(keys.status, ANY)], "nodes' status"),
        _g("egress", ["put"], [(keys.robot_telemetry, ANY), (keys.node_telemetry, ANY)],
           "the telemetry it subscribed to"),
        _g("egress", ["liveliness_token"], [(keys.robot_alive, ANY), (keys.node_alive, ANY)],
           "liveliness"),
        _g("egress", ["reply", "declare_queryable"], [(keys.status, ANY)], "status replies"),
    ),
}
"""What each kind of identity may do (default deny: nothing else), the one table from which
:func:`rules_for` builds the fleet ACL. What a node may NOT do is the point: query an
exchange (act as a robot), put the clock, or put anything under another node's keys
(a replica, a sync answer) or a robot's keys other than telemetry; a robot attached to one
node's router therefore exchanges with that node only (at sea, the node in reach)."""


def _rule(rule_id: str, flow: Flow, messages: Iterable[str], keys: Iterable[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}


def rules_for(kind: Kind, mission: str, ident: str) -> list[dict[str, Any]]:
    """The ACL rules of one identity, rendered from :data:`ACCESS` with the keys of
    :mod:`protocol.keys`; pure, so a process can check its own permissions without the
    fleet's ACL file."""
    if kind not in ACCESS:
        raise ValueError(f"unknown identity kind {kind!r}")
    return [_rule(f"{kind}-{ident}-{i}", g.flow, g.messages, g.key_exprs(mission, ident))
            for i, g in enumerate(ACCESS[kind])]


def subject_for(kind: Kind, ident: str, auth: AuthMode, generation: int = 0,
                interfaces: Sequence[str] = ()) -> dict[str, Any]:
    """How a router recognises the identity: its certificate's common name (nodes always:
    a node's powers need its certificate, on the node-link ``interfaces`` when given), or,
    robots, runners and operators in password mode, their username. A node's password
    login (Zenoh makes a router that links log in too) is the subject of no policy."""
    if auth == "password" and kind != "node":
        return {"id": f"{kind}-{ident}", "usernames": [ident]}
    subject: dict[str, Any] = {"id": f"{kind}-{ident}",
                               "cert_common_names": [common_name(ident, generation)]}
    if kind == "node" and interfaces:
        subject["interfaces"] = list(interfaces)
    return subject


def robot_listener(endpoint: str) -> str:
    """A node's endpoint for password logins (``tcp/host:port`` in the fleet file), served as
    TLS with the node's certificate but no client certificate asked (``enable_mtls=false``):
    robots verify the node, the node checks the robot's password."""
    _, _, rest = endpoint.partition("/")
    addr, _, conf = rest.partition("#")
    extra = ";".join(c for c in (conf, "enable_mtls=false") if c)
    return f"tls/{addr}#{extra}"


def robot_connector(endpoint: str) -> str:
    """Where a password client connects for the node endpoint ``endpoint`` (``tls/host:port``)."""
    _, _, rest = endpoint.partition("/")
    return f"tls/{rest.split('#', 1)[0]}"


def tls_client_fragment(ca_pem: bytes) -> dict[str, Any]:
    """Server-authenticated TLS for a client without a certificate (password mode): it
    trusts the fleet CA only and checks the node's name; only tls/ links."""
    return {"transport": {"link": {"protocols": ["tls"], "tls": {
        "root_ca_certificate_base64": _b64(ca_pem), "verify_name_on_connect": True}}}}


def fleet_acl(mission: str, robots: Sequence[str], nodes: Sequence[str], operators: Sequence[str] = (),
              auth: AuthMode = "mtls", runners: Sequence[str] = (), *,
              generations: dict[str, int] | None = None,
              node_interfaces: Sequence[str] = ()) -> dict[str, Any]:
    """The ``access_control`` section every node router of the fleet loads: default deny, one
    policy per identity (:data:`ACCESS`). ``generations``: how often each id was rotated
    (:func:`common_name`); ``node_interfaces``: where node links arrive (empty: anywhere)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    members: list[tuple[Kind, str]] = ([("robot", r) for r in robots] + [("node", n) for n in nodes]
                                       + [("runner", o) for o in runners]
                                       + [("operator", o) for o in operators])
    for kind, ident in members:
        mine = rules_for(kind, mission, ident)
        rules += mine
        subject = subject_for(kind, ident, auth, (generations or {}).get(ident, 0),
                              node_interfaces)
        subjects.append(subject)
        policies.append({"id": f"{kind}-{ident}", "rules": [r["id"] for r in mine],
                         "subjects": [subject["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def acl_allows(rules: Iterable[dict[str, Any]], flow: Flow, message: str, key: str) -> bool:
    """Whether allow ``rules`` (of one subject) admit ``message`` on ``key``: as Zenoh decides,
    a rule admits a key expression its own key expressions include."""
    target = zenoh.KeyExpr(key)
    matching = [r for r in rules if flow in r["flows"] and message in r["messages"]
                and any(zenoh.KeyExpr(k).includes(target) for k in r["key_exprs"])]
    if any(r.get("permission") == "deny" for r in matching):
        return False
    return any(r.get("permission", "allow") == "allow" for r in matching)


@dataclass(frozen=True)
class Permissions:
    """What one identity may do under the fleet ACL; lets a process refuse, with a sentence, an
    operation its router would drop silently."""

    who: str
    rules: tuple[dict[str, Any], ...]

    @classmethod
    def of(cls, kind: Kind, mission: str, ident: str) -> Permissions:
        return cls(f"{kind} {ident}", tuple(rules_for(kind, mission, ident)))

    def allows(self, message: str, key: str, flow: Flow = "ingress") -> bool:
        return acl_allows(self.rules, flow, message, key)

    def allowed_keys(self, message: str, flow: Flow = "ingress") -> list[str]:
        return [k for r in self.rules if flow in r["flows"] and message in r["messages"]
                for k in r["key_exprs"]]

    def check(self, message: str, key: str) -> None:
        """Raise :class:`AccessDenied` unless this identity may send ``message`` on ``key``."""
        if not self.allows(message, key):
            allowed = ", ".join(self.allowed_keys(message)) or "nothing"
            raise AccessDenied(
                f"{self.who} may not {message} on {key}: the fleet ACL lets {self.who} {message} "
                f"only on {allowed}, and the node's router would drop it without a reply")


# ---------------------------------------------------------------- Zenoh config fragments

def _b64(pem: bytes) -> str:
    return base64.b64encode(pem).decode("ascii")


def tls_fragment(ca_pem: bytes, cert_pem: bytes, key_pem: bytes, *, listens: bool,
                 protocols: Sequence[str] = ("tls",)) -> dict[str, Any]:
    """Mutual TLS with the fleet CA, certificate and key inline (base64), so that the config
    file alone is the process's credential. ``listens``: also serve TLS (node routers).
    ``protocols`` whitelists link protocols, so a tcp/ endpoint fails at open, not silently."""
    tls: dict[str, Any] = {
        "root_ca_certificate_base64": _b64(ca_pem),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "connect_certificate_base64": _b64(cert_pem),
        "connect_private_key_base64": _b64(key_pem),
    }
    if listens:
        tls["listen_certificate_base64"] = _b64(cert_pem)
        tls["listen_private_key_base64"] = _b64(key_pem)
    return {"transport": {"link": {"protocols": list(protocols), "tls": tls}}}


def usrpwd_fragment(user: str, password: str, dictionary_file: Path | None = None) -> dict[str, Any]:
    """Username/password login; a router also names its dictionary (``user:password`` lines)."""
    usrpwd: dict[str, Any] = {"user": user, "password": password}
    if dictionary_file is not None:
        usrpwd["dictionary_file"] = str(dictionary_file)
    return {"transport": {"auth": {"usrpwd": usrpwd}}}


def merge(*fragments: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge config fragments (later ones win on leaves; lists are replaced)."""
    out: dict[str, Any] = {}
    for frag in fragments:
        for k, v in frag.items():
            if isinstance(v, dict) and isinstance(out.get(k), dict):
                out[k] = merge(out[k], v)
            else:
                out[k] = v
    return out


def dumps_json5(doc: dict[str, Any], header: str = "") -> str:
    """JSON (valid JSON5) with ``//`` comment lines on top: loadable by ``zenoh.Config.from_file``
    when the file name ends in ``.json5``, as ``runtime.settings.zenoh_config(base_file=...)``
    does."""
    lines = [f"// {line}".rstrip() for line in header.splitlines()]
    return "\n".join([*lines, json.dumps(doc, indent=2, sort_keys=False), ""])


def to_config(doc: dict[str, Any]) -> zenoh.Config:
    """A ``zenoh.Config`` from a dict of fragments (each top-level section inserted as JSON)."""
    conf = zenoh.Config()
    for key, value in doc.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


# ---------------------------------------------------------------- sessions that explain

def open_session_or_explain(conf: zenoh.Config, who: str, *,
                            connect_timeout_s: float | None = None) -> zenoh.Session:
    """``zenoh.open(conf)``, or :class:`LoginRefused` with a sentence naming the likely cause
    (Zenoh only says "Unable to connect"). ``connect_timeout_s`` bounds how long a client keeps
    retrying its routers before giving up (``connect/timeout_ms``)."""
    if connect_timeout_s is not None:
        conf.insert_json5("connect/timeout_ms", str(max(1, int(connect_timeout_s * 1000))))
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise LoginRefused(explain_open_failure(conf, who, str(exc))) from None


def _get(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except (zenoh.ZError, ValueError, TypeError):
        return None


def endpoint_address(endpoint: str) -> tuple[str, str, int] | None:
    """``("tls", "10.0.0.1", 7447)`` from ``tls/10.0.0.1:7447#iface=eth0``; None if not IP-like."""
    proto, _, rest = endpoint.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return proto, host.strip("[]"), int(port)


def _answers(host: str, port: int, timeout_s: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def explain_open_failure(conf: zenoh.Config, who: str, error: str) -> str:
    """One sentence on why ``zenoh.open`` failed, probing the endpoints with plain TCP to tell
    a refused login (something answers) from a router that is away (nothing answers)."""
    mode = _get(conf, "mode") or "peer"
    listen = _get(conf, "listen/endpoints") or []
    connect = _get(conf, "connect/endpoints") or []
    protocols = _get(conf, "transport/link/protocols")
    user = _get(conf, "transport/auth/usrpwd/user")
    short = error.split(" at /")[0].strip()
    banned = [e for e in [*listen, *connect] if protocols and e.partition("/")[0] not in protocols]
    if "Unsupported protocol" in error or banned:
        return (f"{who}: {', '.join(banned) or 'an endpoint'} uses a protocol this config does not "
                f"allow (it allows {', '.join(protocols or [])}): the secured config admits no "
                f"other links ({short})")
    if any(w in error for w in ("listener", "Address already in use", "bind", "Can not create")):
        return (f"{who}: cannot listen on {', '.join(listen)}: the port is in use or the address "
                f"is not this machine's ({short})")
    answered = [e for e in connect if (a := endpoint_address(e)) and _answers(a[1], a[2])]
    if not answered:
        where = ", ".join(connect) or "(no connect endpoints)"
        return (f"{who}: no router answers at {where}: the node server is down, not yet "
                f"listening, or out of reach ({short})")
    e = answered[0]
    proto = e.partition("/")[0]
    if proto == "tls":
        cause = ("the node refused the TLS handshake: this process's certificate is missing, "
                 "not signed by the fleet CA, expired or not yet valid (check the clock), or the "
                 "node's certificate is from another CA or does not name this address")
    elif user:
        cause = (f"the node refused the login of user {user!r}: the password does not match the "
                 f"node's user dictionary, or the user is not in it")
    else:
        cause = ("the node requires a login (username/password or a certificate) and this config "
                 "presents none")
    return f"{who}: the router at {e} answers but refused the Zenoh session ({mode} mode): {cause} ({short})"


def checked_get(session: zenoh.Session, key: str, *, who: str, timeout_s: float,
                payload: bytes | None = None, permissions: Permissions | None = None) -> list[zenoh.Reply]:
    """``session.get`` that does not fail silently: with ``permissions``, a query the fleet ACL
    forbids raises :class:`AccessDenied` before it is sent; an empty answer is logged with the
    causes it can have (node away, or a denial the router did not report)."""
    if permissions is not None:
        permissions.check("query", key)
    t0 = time.monotonic()
    replies = list(session.get(key, payload=payload, timeout=timeout_s))
    if not replies:
        # Zenoh ends a query early when the link to the queryable's router is lost: say when.
        log.warning("%s: no reply on %s after %.1f s (timeout %.1f s): the node is down or out "
                    "of reach, or its router dropped the query because the access-control list "
                    "denies it (Zenoh reports neither)", who, key, time.monotonic() - t0, timeout_s)
    return replies


def checked_put(session: zenoh.Session, key: str, payload: bytes, *, permissions: Permissions | None,
                **kwargs: Any) -> None:
    """``session.put`` that refuses, with a sentence, a put the fleet ACL would drop silently."""
    if permissions is not None:
        permissions.check("put", key)
    session.put(key, payload, **kwargs)
