"""Fuzz one real node-server over Zenoh: requests drawn by hypothesis from the wire models
(valid requests with one part made wild: huge ints, huge and non-finite floats, deep nesting,
truncation, unicode and mismatched ids, extreme version ranges) and hand-made cases, on the
exchange, status and sync keys and as replica puts. Every query gets a reply with a code
from ``protocol.messages.Code`` (or is served: ``ok``), a refused one leaves the node's state
digest unchanged, and the node stays alive.

The default run draws a few hundred cases (~20 s); ``-m slow`` draws 10,000 and prints the
counts per outcome and the node's RSS before and after.
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import keys
from protocol.messages import Code, ExchangeReply, decode
from sim.mission_fleet import Fleet
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-fuzz", width_cells=10, height_cells=10, nodes=1, robots=2)
M = SCENARIO.mission
CELL = 5 * 12 + 5
CODES = {c.value for c in Code}

WILD_INTS = st.sampled_from([-1, 0, 1, 2**31, 2**53, 2**53 + 1, 2**63 - 1, 2**63, 2**64 + 1,
                             10**400, -(2**63) - 1])
WILD_FLOATS = st.sampled_from([1e308, -1e308, 1.7e308, 5e-324, float("nan"), float("inf"),
                               -float("inf"), 0.5, -0.0])
WILD_TEXT = st.one_of(st.text(max_size=80), st.sampled_from(["r01", "r02", "r99", "rø1", "", "*",
                                                             "r01/../r02", "a" * 65, "\x00"]))


def wild_value(depth: int = 2) -> st.SearchStrategy[Any]:
    leaf = st.one_of(WILD_INTS, st.integers(), WILD_FLOATS, st.floats(), WILD_TEXT, st.booleans(),
                     st.none())
    if depth == 0:
        return leaf
    sub = wild_value(depth - 1)
    return st.one_of(leaf, st.lists(sub, max_size=4), st.dictionaries(WILD_TEXT, sub, max_size=3))


def good_request(node: dict, seq: int = 7) -> dict[str, Any]:
    return {"kind": "exchange", "mission": M, "robot_id": "r01", "exchange_id": "f1",
            "fix": {"x_m": node["x_m"], "y_m": node["y_m"], "depth_m": 0.0, "accuracy_m": 0.5,
                    "age_s": 0.1},
            "have": {"r01": [[1, 1]]},
            "timeout_s": 5.0,
            "deltas": [{"robot_id": "r01", "seq": seq, "first_step": seq, "last_step": seq,
                        "cells": [CELL], "values": [1.0]}],
            "targets": [{"target_id": "t1", "x_m": 50.0, "y_m": 50.0, "step": 3}]}


PATHS = ["mission", "robot_id", "exchange_id", "kind", "fix", "fix.x_m", "fix.y_m", "fix.depth_m",
         "fix.accuracy_m", "fix.age_s", "have", "have.r01", "have.r01.0", "have.r01.0.1",
         "timeout_s", "deltas", "deltas.0", "deltas.0.robot_id", "deltas.0.seq",
         "deltas.0.first_step", "deltas.0.last_step", "deltas.0.cells",
         "deltas.0.cells.0", "deltas.0.values", "deltas.0.values.0", "targets", "targets.0.x_m",
         "targets.0.y_m", "targets.0.step", "targets.0.target_id", "extra"]


@st.composite
def exchange_case(draw: st.DrawFn, node: dict) -> tuple[str, bytes]:
    """(robot on the key, payload): a valid request with one part made wild, then encoded,
    perhaps truncated or nested deep."""
    doc = good_request(node, seq=draw(st.integers(2, 10**6)))
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS)).split(".")
        obj: Any = doc
        for p in path[:-1]:
            if isinstance(obj, list):
                obj = obj[int(p)] if p.isdigit() and int(p) < len(obj) else None
            elif isinstance(obj, dict):
                obj = obj.get(p)
        last = path[-1]
        if isinstance(obj, list):
            if obj and last.isdigit():
                obj[min(int(last), len(obj) - 1)] = draw(wild_value())
        elif isinstance(obj, dict):
            if draw(st.booleans()) and last in obj:
                obj.pop(last)
            else:
                obj[last] = draw(wild_value())
    raw = json.dumps(doc, allow_nan=True).encode()
    how = draw(st.sampled_from(["as is", "as is", "truncated", "nested", "unicode key", "bytes"]))
    if how == "truncated":
        raw = raw[:draw(st.integers(0, max(0, len(raw) - 1)))]
    elif how == "nested":
        depth = draw(st.sampled_from([10, 200, 5000]))
        raw = raw.replace(b'"fix":', b'"fix":' + b"[" * depth, 1) + b"]" * depth
    elif how == "bytes":
        raw = draw(st.binary(max_size=200))
    robot = draw(st.sampled_from(["r01", "r01", "r02", "r99", "rø1"])) if how == "unicode key" \
        else draw(st.sampled_from(["r01", "r01", "r01", "r02"]))
    return robot, raw


HAND_MADE: list[tuple[str, str, bytes]] = [
    ("exchange", "r01", b"{" * 100_000),
    ("exchange", "r01", b'{"kind": "exchange", "mission": "t-fuzz", "robot_id": "r01"'),
    ("exchange", "r01", b'"just a string"'),
    ("exchange", "r01", b"\xff\xfe\x00"),
    ("exchange", "r01", b""),
    ("exchange", "r01", b"1" * 5000),
    ("status", "", b"{"),
    ("status", "", b'{"kind": "status", "mission": "t-fuzz", "include_map": 10e400}'),
    ("status", "", b""),
    ("sync", "", b'{"kind": "sync", "mission": "t-fuzz", "node_id": "n01", "version": {}}'),
    ("sync", "", b'{"kind": "sync", "mission": "t-fuzz", "node_id": "n02", "version": '
                 b'{"r01": [[1, 9007199254740991]]}}'),
    ("sync", "", b'{"kind": "sync", "mission": "t-fuzz", "node_id": "n02", "version": '
                 b'{"r01": [[1, 18446744073709551617]]}}'),
    ("replica", "n02", b'{"kind": "replica", "mission": "t-fuzz", "node_id": "n02", "deltas": '
                       b'[{"robot_id": "r01", "seq": 99, "first_step": 99, "last_step": 99, '
                       b'"cells": [65], "values": [1e300]}]}'),
    ("replica", "n02", b'{"kind": "replica", "mission": "t-fuzz", "node_id": "n02", "deltas": '
                       b'[{"robot_id": "r01", "seq": 98, "first_step": 98, "last_step": 98, '
                       b'"cells": [65, 66], "values": [1.0, 1.0]}]}'),
    ("replica", "n01", b"{"),
]


class FuzzNode:
    """One node with one delta applied; asks, checks the answer, keeps the outcome counts."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        fleet.start_node("n01")
        self.swarm = fleet.client()
        self.swarm.wait_alive("node", ["n01"], timeout_s=20, procs=fleet.procs)
        self.node = json.loads(fleet.mission_file.read_text())["nodes"][0]
        self.counts: Counter[str] = Counter()
        self.rss_before_kib = 0
        ok = self.exchange("r01", json.dumps(good_request(self.node, seq=1)).encode())
        assert ok.outcome == "ok", ok
        self.digest = self.state_digest()

    def state_digest(self) -> str:
        st_ = self.swarm.status("n01", include_map=True)
        doc = {"version": st_.version, "map": st_.map.model_dump() if st_.map else None,
               "targets": [t.model_dump() for t in st_.targets]}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def exchange(self, robot: str, raw: bytes) -> ExchangeReply:
        got = self.swarm.query(keys.exchange(M, "n01", robot), raw, timeout_s=5)
        assert got is not None, ("no reply", robot, raw[:120])
        return decode(got, ExchangeReply)

    def check(self, kind: str, who: str, raw: bytes) -> None:
        if kind == "exchange":
            rep = self.exchange(who, raw)
            self.counts[f"exchange {rep.outcome} {rep.code}".rstrip()] += 1
            if rep.outcome == "ok":  # a valid request the mutation left valid: served
                self.digest = self.state_digest()
                return
            assert rep.code in CODES and rep.reason, (rep, raw[:120])
        elif kind in ("status", "sync"):
            key = keys.status(M, "n01") if kind == "status" else keys.sync(M, "n01")
            got = self.swarm.query(key, raw, timeout_s=5)
            assert got is not None, ("no reply", kind, raw[:120])
            doc = json.loads(got)
            self.counts[f"{kind} {doc['outcome']} {doc.get('code', '')}".rstrip()] += 1
            if doc["outcome"] != "ok":
                assert doc["code"] in CODES, doc
            return  # answering changes nothing, whatever the answer
        else:
            self.swarm.session.put(keys.replica(M, who), raw)
            self.counts["replica put"] += 1
        assert self.state_digest() == self.digest, ("state changed", kind, raw[:120])

    def rss_kib(self) -> int:
        pid = self.fleet.procs.children["n01"].popen.pid
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return 0


@pytest.fixture(scope="module")
def fuzz_node(tmp_path_factory):
    fleet = Fleet(SCENARIO, tmp_path_factory.mktemp("fuzz"))
    try:
        yield FuzzNode(fleet)
    finally:
        fleet.close(grace_s=5.0)


def test_hand_made_cases_are_answered_with_a_code(fuzz_node):
    for kind, who, raw in HAND_MADE:
        fuzz_node.check(kind, who, raw)
    fuzz_node.fleet.procs.check_running()


@st.composite
def any_case(draw: st.DrawFn, node: dict) -> tuple[str, str, bytes]:
    kind = draw(st.sampled_from(["exchange"] * 6 + ["status", "sync", "replica"]))
    if kind == "exchange":
        robot, raw = draw(exchange_case(node))
        return kind, robot, raw
    doc: dict[str, Any] = {"kind": kind if kind != "replica" else "replica", "mission": M,
                           "node_id": draw(st.sampled_from(["n01", "n02", "n99"])),
                           "version": draw(st.one_of(wild_value(), st.just({"r01": [[1, 2**63]]}))),
                           "include_map": draw(wild_value(0)),
                           "deltas": draw(st.one_of(wild_value(), st.just(
                               [{"robot_id": "r01", "seq": 5, "first_step": 5, "last_step": 5,
                                 "cells": [CELL], "values": [1e300]}])))}
    for k in draw(st.lists(st.sampled_from(sorted(doc)), max_size=3)):
        doc.pop(k, None)
    raw = json.dumps(doc, allow_nan=True).encode()
    return kind, draw(st.sampled_from(["n01", "n02", "n99"])), raw


NODE_XY = {"x_m": 55.0, "y_m": 55.0}  # the scenario's single node (checked below)


@settings(max_examples=600, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                 HealthCheck.data_too_large])
@given(case=any_case(NODE_XY))
def test_fuzzed_requests_are_answered_and_change_nothing(fuzz_node, case):
    assert {k: fuzz_node.node[k] for k in NODE_XY} == NODE_XY
    fuzz_node.check(*case)


def test_node_alive_after_the_fuzz(fuzz_node):
    fuzz_node.fleet.procs.check_running()
    assert fuzz_node.swarm.status("n01").outcome == "ok"
    print("\nfuzz outcomes:", dict(sorted(fuzz_node.counts.items())))
    served = sum(v for k, v in fuzz_node.counts.items() if k.startswith("exchange ok"))
    deep = sum(v for k, v in fuzz_node.counts.items()
               if k.split()[-1] in ("invalid", "implausible", "identity", "conflict", "too_many"))
    assert deep > 50, "the fuzz rarely gets past the head of the request"
    assert served < sum(fuzz_node.counts.values()) / 2


@pytest.fixture(scope="module")
def long_fuzz_node(tmp_path_factory):
    fleet = Fleet(SCENARIO, tmp_path_factory.mktemp("long-fuzz"))
    try:
        fz = FuzzNode(fleet)
        fz.rss_before_kib = fz.rss_kib()
        yield fz
    finally:
        fleet.close(grace_s=5.0)


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                 HealthCheck.data_too_large])
@given(case=any_case(NODE_XY))
def test_long_fuzz(long_fuzz_node, case):
    long_fuzz_node.check(*case)


@pytest.mark.slow
def test_long_fuzz_report(long_fuzz_node):
    """Runs after test_long_fuzz (file order): the counts per outcome and the RSS."""
    fz = long_fuzz_node
    for kind, who, raw in HAND_MADE:
        fz.check(kind, who, raw)
    fz.fleet.procs.check_running()
    after = fz.rss_kib()
    print(f"\n{sum(fz.counts.values())} cases; outcomes:")
    for k, v in sorted(fz.counts.items()):
        print(f"  {v:6d}  {k}")
    print(f"node RSS before {fz.rss_before_kib / 1024:.1f} MiB, after {after / 1024:.1f} MiB")
