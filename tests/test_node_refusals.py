"""node_server.refusals on Zenoh 1.10's own log lines (as a node's router wrote them): who was
refused what on which key, the lines computed for the ACL's cache told apart from the
messages, warnings rate-limited, counts by identity."""

from __future__ import annotations

import logging

from node_server.refusals import AclLogReader, RefusalLog, log_filter
from runtime.fleet import FleetFile, FleetNode

ZID = "992074947f4886c80a322cd447293edb"
T = "2026-12-24T20:38:10.511720Z TRACE  rx-1 ThreadId(10) zenoh::net::routing::interceptor::access_control: "
SUBJECT = f"{ZID} on Interface(lo)+Username(r1)+Transport(Tls)+{ZID}"
KEY = "pheronet/tsec/robot/r2/step"


now = [0.0]


def reader(auth: str = "password") -> tuple[AclLogReader, RefusalLog]:
    acl = FleetFile(mission="tsec", robots=["r1", "r2"], runners=["runner"], nodes=[
        FleetNode(id="n1", listen=["tcp/127.0.0.1:7447", "tls/127.0.0.1:7448"]),
        FleetNode(id="n2", listen=["tcp/127.0.0.1:7449"], connect=["tls/127.0.0.1:7448"])],
    ).acl(auth)  # type: ignore[arg-type]
    log = RefusalLog("n1", warn_every_s=60.0, clock=lambda: now[0])
    return AclLogReader(log, acl), log


def test_a_denied_query_names_the_acl_subject_and_the_key(caplog):
    r, log = reader()
    with caplog.at_level(logging.WARNING, logger="node_server.refusals"):
        r.line(T + f"{SUBJECT} is unauthorized to Query (ingress) on pheronet/tsec/node/n1/exchange/r2")
        r.line(T + f"{SUBJECT} is authorized to Query (ingress) on pheronet/tsec/node/n1/exchange/r1")
        r.line(T + f"{SUBJECT} is unauthorized to Reply (egress) on pheronet/tsec/node/n1/exchange/r2")
    assert log.counts() == {"robot-r1": 1}
    assert caplog.messages == ["node n1 refused robot-r1: query on pheronet/tsec/node/n1/exchange/r2"]


def test_the_lines_computed_for_the_cache_are_not_messages():
    r, log = reader()
    r.line(T + f"ACL (ingress): caching permissions for `{KEY}` ...")
    for action in ("Query", "Put", "Declare/Undeclare Subscriber", "Liveliness Query"):
        r.line(T + f"{SUBJECT} is unauthorized to {action} (ingress) on {KEY}")
    # another thread's message on the same key, meanwhile, is one
    r.line(T.replace("ThreadId(10)", "ThreadId(11)")
           + f"{SUBJECT} is unauthorized to Put (ingress) on {KEY}")
    r.line(T + f"Using cached result: {ZID} is unauthorized to Declare Subscriber (ingress) on {KEY}")
    r.line(T + f"{SUBJECT} is unauthorized to Put (ingress) on {KEY}")  # after the cache: a message
    assert log.counts() == {"robot-r1": 3}


def test_routers_propagated_declarations_are_not_counted_but_their_puts_are():
    r, log = reader("mtls")
    node = f"{ZID} on Interface(lo)+CertCommonName(n2)+Transport(Tls)+{ZID}"
    r.line(T + f"{node} is authorized to Query (ingress) on pheronet/tsec/node/n2/sync")
    r.line(T + f"Using cached result: {ZID} is unauthorized to Liveliness Token (ingress) on "
               f"pheronet/tsec/node/n3/alive")
    r.line(T + f"{node} is unauthorized to Put (ingress) on pheronet/tsec/clock")
    assert log.counts() == {"node-n2": 1}
    # a certificate of the fleet in no policy (rotated out): its declarations count
    old = f"{ZID[::-1]} on Interface(lo)+CertCommonName(r1)+Transport(Tls)+{ZID[::-1]}"
    r.acl["subjects"][0]["cert_common_names"] = ["r1.1"]
    r.line(T + f"{old} is authorized to Query (ingress) on pheronet/tsec/node/n1/status")
    r.line(T + f"Using cached result: {ZID[::-1]} is unauthorized to Declare Subscriber (ingress) "
               f"on pheronet/tsec/clock")
    assert log.counts() == {"node-n2": 1, "certificate r1 (in no ACL policy)": 1}


def test_warnings_are_rate_limited_per_identity_kind_and_key(caplog):
    r, log = reader()
    line = T + f"{SUBJECT} is unauthorized to Put (ingress) on pheronet/tsec/clock"
    now[0] = 100.0
    with caplog.at_level(logging.WARNING, logger="node_server.refusals"):
        for _ in range(5):
            r.line(line)
        r.line(line.replace("clock", "robot/r2/alive"))
        now[0] = 161.0
        r.line(line)
    assert log.counts() == {"robot-r1": 7}
    assert caplog.messages == [
        "node n1 refused robot-r1: put on pheronet/tsec/clock",
        "node n1 refused robot-r1: put on pheronet/tsec/robot/r2/alive",
        "node n1 refused robot-r1: put on pheronet/tsec/clock (4 more since the last warning)"]


def test_refused_tls_handshakes_are_counted_without_zenohs_hint():
    r, log = reader("mtls")
    r.line("2026-12-24T20:39:36.758129Z  WARN acc-0 ThreadId(04) zenoh_link_tls::unicast: peer sent "
           "no certificates. Hint: increase the system open file limit.\n")
    assert log.counts() == {"tls-handshake": 1}


def test_the_log_filter_keeps_the_users_and_adds_the_acl_and_tls_targets():
    assert log_filter(None) == ("off,zenoh::net::routing::interceptor::access_control=trace,"
                                "zenoh_link_tls::unicast=warn")
    assert log_filter("zenoh=info").startswith("zenoh=info,")
