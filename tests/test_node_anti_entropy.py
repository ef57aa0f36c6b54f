"""Which peers an anti-entropy round asks (``node_server.replication.round_peers``), without
processes: every peer within ceil(peers / fanout) rounds, different nodes asking different
peers in the same round, all of them each round once the fan-out reaches the peers; and the
node's rounds ask exactly those (a stand-in session records the sync queries)."""

from __future__ import annotations

import collections
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
from pydantic import ValidationError

from node_server import replication
from node_server.config import NodeConfig
from node_server.egress import OnceLog
from protocol import keys
from protocol.messages import SyncRequest


def ids(n: int) -> list[str]:
    return [f"n{i:02d}" for i in range(1, n + 1)]


SIZES = [(n, f) for n in (2, 3, 4, 5, 7, 16) for f in range(1, n + 1)]


@pytest.mark.parametrize(("n", "fanout"), SIZES)
def test_every_peer_is_asked_within_the_bound_from_any_round(n, fanout):
    nodes = ids(n)
    bound = math.ceil((n - 1) / fanout)
    for me in nodes:
        peers = set(nodes) - {me}
        for first in range(3 * bound + 2):  # any window of consecutive rounds, wrap-arounds too
            rounds = [replication.round_peers(nodes, me, r, fanout)
                      for r in range(first, first + bound)]
            for asked in rounds:
                assert len(asked) == len(set(asked)) == min(fanout, n - 1)
                assert me not in asked
            assert set().union(*rounds) == peers, (me, first, rounds)


@pytest.mark.parametrize(("n", "fanout"), [(n, f) for n, f in SIZES if f < n - 1])
def test_nodes_in_the_same_round_ask_different_peers(n, fanout):
    """The nodes' asks of one round spread evenly: each node is asked by exactly ``fanout``
    others (without the per-node offset all would ask the same ``fanout`` peers)."""
    nodes = ids(n)
    for r in range(n):
        asked = {me: replication.round_peers(nodes, me, r, fanout) for me in nodes}
        by = collections.Counter(peer for a in asked.values() for peer in a)
        assert by == dict.fromkeys(nodes, fanout), (r, asked)


@pytest.mark.parametrize("n", [2, 3, 16])
def test_a_fanout_at_or_above_the_peers_asks_every_peer_every_round(n):
    nodes = ids(n)
    for fanout in (n - 1, n, 100):
        for me in nodes:
            for r in range(3):
                assert sorted(replication.round_peers(nodes, me, r, fanout)) == sorted(
                    set(nodes) - {me})


def test_the_order_of_the_nodes_given_does_not_matter():
    nodes = ids(16)
    for r in range(8):
        assert replication.round_peers(nodes[::-1], "n05", r, 2) == replication.round_peers(
            nodes, "n05", r, 2)


class RecordingSession:
    """Records each sync query's key and ends it at once (as a peer's answer would)."""

    def __init__(self) -> None:
        self.asked: list[str] = []

    def get(self, key, handler, payload, timeout) -> None:
        self.asked.append(key)
        handler.drop()


def test_the_nodes_rounds_ask_the_rotation(monkeypatch):
    nodes = ids(16)
    clock = SimpleNamespace(monotonic=lambda: now_s)
    monkeypatch.setattr(replication, "time", clock)
    session = RecordingSession()
    rep = replication.Replication(
        "m", "n03", [n for n in nodes if n != "n03"], anti_entropy_s=1.0, fanout=2,
        session=lambda: session, ingress=None, egress=None,  # type: ignore[arg-type]
        recorder=None, failures=OnceLog())  # type: ignore[arg-type]
    sync = lambda: SyncRequest(mission="m", node_id="n03", version={})  # noqa: E731
    per_round = []
    for r in range(8):
        now_s = float(r)
        assert rep.tick(sync) == pytest.approx(1.0)
        now_s = r + 0.5  # between rounds: no follow-up due, nothing asked
        rep.tick(sync)
        per_round.append(session.asked)
        session.asked = []
    expected = [[keys.sync("m", p) for p in replication.round_peers(nodes, "n03", r, 2)]
                for r in range(8)]
    assert per_round == expected
    assert {k for ks in per_round for k in ks} == {keys.sync("m", p) for p in nodes if p != "n03"}
    assert rep.stats()["sync_asked"] == 16


def test_the_fanout_setting_is_validated():
    base = {"node_id": "n01", "fleet": ["r01"], "mission_file": Path("mission.toml")}
    assert NodeConfig(**base).anti_entropy_fanout == 2
    assert NodeConfig(**base, anti_entropy_fanout=15).anti_entropy_fanout == 15
    for bad in (0, -1, 1.5, "two"):
        with pytest.raises(ValidationError):
            NodeConfig(**base, anti_entropy_fanout=bad)
