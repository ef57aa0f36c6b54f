"""Least privilege, tried for real: in each mode (mtls, password) a real ``node-server`` n1 with
the ACL ``swarm-fleet init`` generated, and an outside Zenoh client per identity kind (robot
r1, the other robot r2, node n2, the mission runner, the shore operator, no credentials, a
certificate of another CA; password mode: n2's login too) trying every key kind. The expected
answers are the one table :data:`EXPECTED`; it is checked against the generated ACL and
against what the node lets through, and every denial must be named in the node's log (who,
what, which key) and counted by identity in its status."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from helpers_procs import dies_with_us
from test_deploy_security import wait_for

from protocol import keys
from protocol.messages import StatusReply, StatusRequest, decode, encode
from runtime.fleet import FleetFile, FleetNode
from runtime.fleet_init import init_fleet
from runtime.security import LoginRefused, acl_allows, open_session_or_explain, robot_listener
from runtime.settings import zenoh_config
from sim.mission_procs import free_port

ROOT = Path(__file__).resolve().parents[1]
M = "tacl"
DENIED_WAIT_S = 0.5
"""How long a denied query waits for a reply (the router finalizes it at once)."""


@dataclass(frozen=True)
class Probe:
    """One use of one key kind at node n1: a query (a reply means it got through), a put
    (the witness router n2 hears it), or a subscription (it hears the witness's puts)."""

    op: str  # "query" | "put" | "subscribe"
    key: str

    def acl_checks(self) -> list[tuple[str, str]]:
        """(flow, message) pairs the ACL must allow for this probe to get through."""
        if self.op == "query":
            return [("ingress", "query"), ("egress", "reply")]
        if self.op == "put":
            return [("ingress", "put")]
        return [("ingress", "declare_subscriber"), ("egress", "put")]


PROBES = {
    "exchange r1": Probe("query", keys.exchange(M, "n1", "r1")),
    "exchange r2": Probe("query", keys.exchange(M, "n1", "r2")),
    "sync": Probe("query", keys.sync(M, "n1")),
    "status": Probe("query", keys.status(M, "n1")),
    "replica of n1": Probe("put", keys.replica(M, "n1")),
    "replica of n2": Probe("put", keys.replica(M, "n2")),
    "clock": Probe("put", keys.clock(M)),
    "telemetry of r1": Probe("put", keys.robot_telemetry(M, "r1")),
    "read telemetry of r1": Probe("subscribe", keys.robot_telemetry(M, "r1")),
    "read clock": Probe("subscribe", keys.clock(M)),
}

# Identity -> the probes it may do; every other probe must be refused. The security
# requirement itself, written out by hand (not derived from runtime.security.ACCESS).
EXPECTED: dict[str, set[str]] = {
    "robot r1": {"exchange r1", "status", "telemetry of r1", "read telemetry of r1", "read clock"},
    "robot r2": {"exchange r2", "status", "read clock"},
    # a node: anti-entropy, status, its own replica, relaying robots' telemetry, and reading
    # (its router forwards its clients' subscriptions); never an exchange, the clock, or
    # another node's replica
    "node n2": {"sync", "status", "replica of n2", "telemetry of r1", "read telemetry of r1",
                "read clock"},
    "runner": {"status", "clock", "read telemetry of r1", "read clock"},
    "operator shore": {"status", "read telemetry of r1"},
}
KIND_ID = {"robot r1": ("robot", "r1"), "robot r2": ("robot", "r2"), "node n2": ("node", "n2"),
           "runner": ("runner", "runner"), "operator shore": ("operator", "shore")}
CREDS = {"robot r1": "r1", "robot r2": "r2", "node n2": "n2", "runner": "runner",
         "operator shore": "shore"}


def read_json5(path: Path) -> dict:
    return json.loads("\n".join(line for line in path.read_text().splitlines()
                                if not line.lstrip().startswith("//")))


@dataclass
class SecuredNode:
    """Node n1 (a real node-server) and what the probes need around it."""

    auth: str
    creds: Path
    client_endpoint: str
    link_endpoint: str
    proc: subprocess.Popen
    log_path: Path
    witness: zenoh.Session  # a router with n2's certificate, linked to n1
    witness_file: Path
    heard: list[str]

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def client(self, who: str, base: Path | None = None, timeout_s: float = 10) -> zenoh.Session:
        if base is None and who == "node n2":
            base = self.witness_file  # n2's key in a config of one's own (without n2's ACL)
        if base is None:
            ident = CREDS[who]
            base = self.creds / ident / f"zenoh-{ident}.json5"
        # a node's certificate is asked for on the node-link endpoint (the same in mtls)
        endpoint = self.link_endpoint if who == "node n2" else self.client_endpoint
        return open_session_or_explain(zenoh_config("client", [], [endpoint], base), who,
                                       connect_timeout_s=timeout_s)


def start_node(tmp: Path, auth: str) -> Iterator[SecuredNode]:
    port, link_port = free_port(), free_port()
    if auth == "mtls":
        n1_listen = [f"tls/127.0.0.1:{port}"]
        link = client = f"tls/127.0.0.1:{port}"
        n2_listen = [f"tls/127.0.0.1:{free_port()}"]
    else:
        n1_listen = [f"tcp/127.0.0.1:{port}", f"tls/127.0.0.1:{link_port}"]
        link, client = f"tls/127.0.0.1:{link_port}", f"tls/127.0.0.1:{port}"
        n2_listen = [f"tcp/127.0.0.1:{free_port()}"]
    creds = tmp / "creds"
    init_fleet(FleetFile(mission=M, robots=["r1", "r2"], runners=["runner"], operators=["shore"],
                         nodes=[FleetNode(id="n1", listen=n1_listen),
                                FleetNode(id="n2", listen=n2_listen, connect=[link])]),
               creds, auth=auth)  # type: ignore[arg-type]
    (tmp / "mission.toml").write_text(
        f'mission = "{M}"\naoi = [[0, 0], [100, 0], [100, 100], [0, 100]]\ncell_m = 10\n'
        'nodes = [{ id = "n1", x_m = 50, y_m = 50 }, { id = "n2", x_m = 60, y_m = 60 }]\n')
    listen = [robot_listener(e) if e.startswith("tcp/") else e for e in n1_listen]
    (tmp / "node-n1.toml").write_text(
        'node_id = "n1"\nmission_file = "mission.toml"\nfleet = ["r1", "r2"]\n'
        f"listen = {json.dumps(listen)}\nconnect = []\ntelemetry_period_s = 0.2\n"
        f'zenoh_config = "{creds / "n1" / "zenoh-n1.json5"}"\nstate_dir = "state"\n')
    log_path = tmp / "node.log"
    log = open(log_path, "wb")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen([sys.executable, "-m", "node_server", "--config", str(tmp / "node-n1.toml")],
                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)},
                            start_new_session=True, preexec_fn=dies_with_us())
    witness = None
    # The witness: n2's identity without n2's own ACL (which would filter what n1 forwards).
    witness_conf = read_json5(creds / "n2" / "zenoh-n2.json5")
    del witness_conf["access_control"]
    (tmp / "witness.json5").write_text(json.dumps(witness_conf))
    try:
        witness = open_session_or_explain(
            zenoh_config("router", [], [link], tmp / "witness.json5"), "witness n2")
        heard: list[str] = []
        witness.declare_subscriber(keys.mission_all(M), lambda s: heard.append(str(s.key_expr)))
        alive = threading.Event()
        witness.liveliness().declare_subscriber(keys.node_alive(M, "n1"), lambda s: alive.set(),
                                                history=True)
        assert alive.wait(60), f"node n1 never served: {log_path.read_text()[-800:]}"
        yield SecuredNode(auth, creds, client, link, proc, log_path, witness, tmp / "witness.json5",
                          heard)
    finally:
        if witness is not None:
            witness.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        log.close()


@pytest.fixture(scope="module", params=["mtls", "password"])
def node(request, tmp_path_factory):
    yield from start_node(tmp_path_factory.mktemp(f"acl-{request.param}"), request.param)


# ---------------------------------------------------------------- the table vs the ACL

def policy_rules(acl: dict, kind: str, ident: str) -> list[dict]:
    policy = next(p for p in acl["policies"] if p["id"] == f"{kind}-{ident}")
    return [r for r in acl["rules"] if r["id"] in policy["rules"]]


@pytest.mark.parametrize("auth", ["mtls", "password"])
def test_the_generated_acl_grants_exactly_the_expected_table(tmp_path, auth):
    listen = (["tls/127.0.0.1:7447"] if auth == "mtls"
              else ["tcp/127.0.0.1:7447", "tls/127.0.0.1:7448"])
    init_fleet(FleetFile(mission=M, robots=["r1", "r2"], runners=["runner"], operators=["shore"],
                         nodes=[FleetNode(id="n1", listen=listen),
                                FleetNode(id="n2", listen=["tls/127.0.0.1:7449"] if auth == "mtls"
                                          else ["tcp/127.0.0.1:7449"],
                                          connect=[listen[-1]])]),
               tmp_path, auth=auth)  # type: ignore[arg-type]
    acl = read_json5(tmp_path / "acl.json5")
    assert acl == read_json5(tmp_path / "n1" / "zenoh-n1.json5")["access_control"]
    got = {who: {name for name, probe in PROBES.items()
                 if all(acl_allows(policy_rules(acl, *KIND_ID[who]), flow, msg, probe.key)
                        for flow, msg in probe.acl_checks())}
           for who in EXPECTED}
    assert got == EXPECTED
    # Node powers come with a node's certificate only: no subject knows a node by its login.
    nodes = [s for s in acl["subjects"] if s["id"].startswith("node-")]
    assert nodes == [{"id": "node-n1", "cert_common_names": ["n1"]},
                     {"id": "node-n2", "cert_common_names": ["n2"]}]
    logins = [u for s in acl["subjects"] for u in s.get("usernames", [])]
    assert logins == ([] if auth == "mtls" else ["r1", "r2", "runner", "shore"])


# ---------------------------------------------------------------- the table vs a real node

def try_probe(node: SecuredNode, session: zenoh.Session, name: str, subject: str) -> bool:
    """Whether ``name`` got through at n1 (see :class:`Probe`); ``subject``: the ACL subject
    the node's log names the session by."""
    probe = PROBES[name]
    if probe.op == "query":
        payload = encode(StatusRequest(mission=M)) if name == "status" else b"{}"
        replies = list(session.get(probe.key, payload=payload, timeout=DENIED_WAIT_S))
        if not replies:  # allowed queries may need the route a moment after the session opens
            replies = list(session.get(probe.key, payload=payload, timeout=3))
        return bool(replies)
    if probe.op == "put":
        before = node.heard.count(probe.key)
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            session.put(probe.key, b"probe", congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.05)
            if node.heard.count(probe.key) > before:
                return True
            if refused_in_log(node, probe.key, "put", subject):
                return False
        return False
    got = threading.Event()
    sub = session.declare_subscriber(probe.key, lambda s: got.set())
    try:
        # The witness n2 (a node) relays a robot's telemetry; the clock is put by the runner.
        putter = node.witness
        runner = None
        if name == "read clock":
            runner = node.client("runner")
            putter = runner
        try:
            deadline = time.monotonic() + 3
            while not got.is_set() and time.monotonic() < deadline:
                putter.put(probe.key, b"witness")
                got.wait(0.1)
        finally:
            if runner is not None:
                runner.close()
        return got.is_set()
    finally:
        sub.undeclare()


def refused_in_log(node: SecuredNode, key: str, what: str, who: str = "") -> bool:
    return any(f"refused {who}" in line and f"{what} on {key}" in line
               for line in node.log().splitlines())


def node_status(node: SecuredNode) -> StatusReply:
    runner = node.client("runner")
    try:
        replies = list(runner.get(keys.status(M, "n1"), payload=encode(StatusRequest(mission=M)),
                                  timeout=5))
        ok = replies[0].ok
        assert ok is not None, replies[0].err
        return decode(ok.payload.to_bytes(), StatusReply)
    finally:
        runner.close()


@pytest.mark.parametrize("who", list(EXPECTED))
def test_each_identity_gets_through_exactly_where_the_table_says(node, who):
    subject = "-".join(KIND_ID[who])
    session = node.client(who)
    try:
        got = {name for name in PROBES if try_probe(node, session, name, subject)}
    finally:
        session.close()
    assert got == EXPECTED[who]
    # Every denied query and put was seen and named by the node, with its key.
    for name in sorted(set(PROBES) - EXPECTED[who]):
        probe = PROBES[name]
        if probe.op == "subscribe":
            continue  # a subscription's refusal is counted only for clients, checked below
        what = "query" if probe.op == "query" else "put"
        wait_for(lambda probe=probe, what=what: refused_in_log(node, probe.key, what, subject),
                 f"n1's warning that {subject} was refused {what} on {probe.key}", timeout_s=5)
    assert node_status(node).refused.get(subject, 0) >= len(set(PROBES) - EXPECTED[who]) - 2


def test_credentials_outside_the_fleet_get_no_session_and_are_counted(node, tmp_path,
                                                                    tmp_path_factory):
    other = tmp_path_factory.mktemp("other-ca")
    init_fleet(FleetFile(mission=M, robots=["r1"], nodes=[
        FleetNode(id="n9", listen=["tls/127.0.0.1:1"] if node.auth == "mtls"
                  else ["tcp/127.0.0.1:1"])]), other, auth=node.auth)  # type: ignore[arg-type]
    ca = node.creds / "ca" / "ca.pem"
    none = tmp_path / "none.json5"  # trusts the fleet CA, presents nothing
    none.write_text(json.dumps({"transport": {"link": {"protocols": ["tls"], "tls": {
        "root_ca_certificate": str(ca), "verify_name_on_connect": True}}}}))
    for base in (none, other / "r1" / "zenoh-r1.json5"):
        with pytest.raises(LoginRefused, match="refused"):
            node.client("robot r1", base, timeout_s=1)
    if node.auth == "mtls":  # refused in the TLS handshake, which the node counts
        wait_for(lambda: node_status(node).refused.get("tls-handshake", 0) >= 1,
                 "the refused handshakes in n1's status", timeout_s=5)
        assert "refused tls-handshake: session on -: peer sent no certificates" in node.log()


def test_a_node_login_on_the_robots_port_is_nobody(node):
    if node.auth != "password":
        pytest.skip("password mode only: in mtls a node has no login")
    login = read_json5(node.creds / "r1" / "zenoh-r1.json5")
    login["transport"]["auth"]["usrpwd"] = read_json5(
        node.creds / "n2" / "zenoh-n2.json5")["transport"]["auth"]["usrpwd"]
    base = node.creds / "n2-login.json5"
    base.write_text(json.dumps(login))
    session = node.client("n2's login", base)  # Zenoh accepts the login: n2 links with it
    try:
        assert {name for name in PROBES if try_probe(node, session, name, "n2 ")} == set()
    finally:
        session.close()
    # Zenoh denies everything of a session in no policy without a line per message: the node
    # counts the session (a password login's link does not say the login: its Zenoh id).
    no_policy = re.compile(r"refused (session [0-9a-f]+ \(in no ACL policy\)): session on -")
    wait_for(lambda: no_policy.search(node.log()) is not None, "n1's warning about n2's login")
    who = no_policy.search(node.log())[1]  # type: ignore[index]
    assert node_status(node).refused.get(who, 0) >= 1


def test_the_node_telemetry_counts_refusals_by_identity(node):
    seen: list[dict[str, Any]] = []
    shore = node.client("operator shore")
    try:
        list(shore.get(keys.exchange(M, "n1", "r1"), payload=b"{}", timeout=DENIED_WAIT_S))
        shore.declare_subscriber(keys.node_telemetry(M, "n1"),
                                 lambda s: seen.append(json.loads(s.payload.to_bytes())))
        wait_for(lambda: any(t.get("refused", {}).get("operator-shore") for t in seen),
                 "operator-shore's refusals in n1's telemetry")
    finally:
        shore.close()
