"""Replication between the nodes of a mission: what the state stage sends and takes.

A delta a robot delivered is pushed to every peer at once (``put`` on the node's replica
key, congestion control DROP on the egress stage: a slow buoy link cannot stall the
exchange), and anti-entropy repairs what a push lost. Peers' pushes and sync answers go
through the ingress and admission like a robot's exchange (``node_server.admission.replica``).

Anti-entropy rounds (every ``anti_entropy_s``) ask ``anti_entropy_fanout`` peers, not all of
them: pushes already carry every delta to every peer, so a round only repairs, and asking
each of p peers every round is p sync queries (each carrying a version vector) per node and
round through the peers' admission: 240 a second for 16 nodes at 1 s. The rule
(:func:`round_peers`): the mission's nodes, sorted by id, form a ring; with p peers and
fan-out f < p, round r of a node asks the peers at ring distances 1 + (r*f + k) mod p after
it, k = 0..f-1. Hence:

- **every peer within ceil(p/f) rounds**: ceil(p/f) consecutive rounds take ceil(p/f)*f >= p
  consecutive values of r*f + k, every residue mod p. The repair bound: a delta that one peer
  holds reaches this node within ceil(p/f) rounds from then, ceil(p/f) * ``anti_entropy_s``
  seconds plus the answer's round trip, as long as that peer answers within the sync
  timeout; 16 nodes, fan-out 2, 1 s: 8 rounds, 8 s;
- **different nodes ask different peers**: in one round every node asks the same distances
  from its own position, so each node is asked by exactly f others (n*f asks spread evenly,
  where a common order would send them all to the same f nodes). Nodes whose round counts
  differ (started apart, one restarted) keep the bound and lose only that balance;
- f >= p: every peer, every round.

A sync answer carries everything the asker lacks from the answerer's whole map, what it got
from others included, so repair also spreads transitively: a push lost on one link only is
repaired in that node's next round, whichever peers it asks (they all hold the delta).
At most one sync is outstanding per peer (a peer still answering is not asked again, its
answer is on its way); an answer with ``more`` is followed up with that peer at once, outside
the rotation.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterable

import zenoh

from node_server.admission import AdmittedReplica
from node_server.egress import Egress, OnceLog
from node_server.ingress import Ingress
from protocol import keys
from protocol.messages import Replica, SyncRequest, WireDelta, encode
from protocol.records import ReplicationRecord, topic
from runtime.recording import Recorder


def delta_ids(deltas: list[WireDelta]) -> list[str]:
    return [f"{d.robot_id}/{d.seq}" for d in deltas]


def round_peers(nodes: Iterable[str], node_id: str, round_no: int, fanout: int) -> list[str]:
    """The peers node ``node_id`` asks in its anti-entropy round ``round_no`` (0, 1, ...),
    ``nodes`` being every node of the mission, ``node_id`` among them (the module's rule)."""
    ring = sorted(set(nodes))
    me, p = ring.index(node_id), len(ring) - 1
    if fanout >= p:
        return [ring[(me + d) % len(ring)] for d in range(1, p + 1)]
    start = round_no * fanout
    return [ring[(me + 1 + (start + k) % p) % len(ring)] for k in range(fanout)]


class Replication:
    """Anti-entropy rounds and replica pushes of node ``node_id`` (state stage and egress).

    :param session: the node's current Zenoh session (the node reopens it after a stall).
    """

    def __init__(self, mission: str, node_id: str, peers: list[str], anti_entropy_s: float,
                 fanout: int, session: Callable[[], zenoh.Session], ingress: Ingress,
                 egress: Egress, recorder: Recorder, failures: OnceLog) -> None:
        self.mission, self.node_id = mission, node_id
        self.peers = sorted(peers)
        self.anti_entropy_s, self.fanout = anti_entropy_s, fanout
        self._round = 0
        self._session = session
        self._ingress, self._egress = ingress, egress
        self._recorder, self._failures = recorder, failures
        self._topic = topic("node", node_id, "replication")
        self._outstanding: set[str] = set()
        self._follow_up: set[str] = set()
        self._lock = threading.Lock()  # the outstanding syncs end on Zenoh's threads
        self._next_round_s = -float("inf")
        self.sync_queries: collections.Counter[str] = collections.Counter()
        self.sync_answered = 0

    # -- peers' samples (Zenoh's threads) ----------------------------------------------------

    def on_replica(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if keys.id_in(key, "node") != self.node_id:
            self._ingress.offer_sample("replica", key, sample.payload.to_bytes())

    # -- the state stage ---------------------------------------------------------------------

    def tick(self, sync_request: Callable[[], SyncRequest]) -> float:
        """Ask this round's peers if a round is due (or a ``more`` answer is to be followed
        up); the seconds until the next round."""
        now = time.monotonic()
        if now >= self._next_round_s:
            self._ask(round_peers([*self.peers, self.node_id], self.node_id, self._round,
                                  self.fanout), sync_request)
            self._round += 1
            self._next_round_s = now + self.anti_entropy_s
        elif self._follow_up:
            with self._lock:
                follow = sorted(self._follow_up)
            self._ask(follow, sync_request)
        return max(0.0, self._next_round_s - now)

    def _ask(self, peers: list[str], sync_request: Callable[[], SyncRequest]) -> None:
        """Ask each of ``peers`` without a sync outstanding for what this node lacks."""
        with self._lock:
            ask = [p for p in peers if p not in self._outstanding]
            self._outstanding.update(ask)
            self._follow_up.difference_update(ask)
        if not ask:
            return
        payload = encode(sync_request())
        for peer in ask:
            self.sync_queries[peer] += 1
            key = keys.sync(self.mission, peer)

            def on_reply(reply: zenoh.Reply, key: str = key) -> None:
                ok = reply.ok
                if ok is not None:
                    self._ingress.offer_sample("sync_reply", key, ok.payload.to_bytes())

            def on_done(peer: str = peer) -> None:
                with self._lock:
                    self._outstanding.discard(peer)

            try:
                self._session().get(key, zenoh.handlers.Callback(on_reply, on_done),
                                    payload=payload, timeout=max(1.0, self.anti_entropy_s * 4))
            except zenoh.ZError as exc:
                on_done()
                self._failures.failed("asking a peer", exc)

    def answered(self) -> None:
        """This node answered a peer's sync."""
        self.sync_answered += 1

    def push(self, push: Replica) -> None:
        """Send what an exchange added to every peer (on the egress stage)."""
        def job() -> None:
            payload = encode(push)
            self._session().put(keys.replica(self.mission, self.node_id), payload,
                                congestion_control=zenoh.CongestionControl.DROP)
            self._recorder.record(self._topic, ReplicationRecord(
                node_id=self.node_id, peer_id="*", direction="sent",
                delta_ids=delta_ids(push.deltas), bytes=len(payload)))
        self._egress.emit(job)

    def received(self, kind: str, size: int, adm: AdmittedReplica, new: list[WireDelta],
                 anything_new: bool) -> None:
        """A peer's replica was taken: record what was new; follow up a ``more`` answer."""
        if anything_new:
            rec = ReplicationRecord(node_id=self.node_id, peer_id=adm.sender,
                                    direction="received", delta_ids=delta_ids(new), bytes=size)
            self._egress.emit(lambda: self._recorder.record(self._topic, rec))
        if adm.replica.more and kind == "sync_reply":
            with self._lock:
                self._follow_up.add(adm.sender)  # asked again once its answer is complete

    def stats(self) -> dict[str, int]:
        return {"sync_asked": sum(self.sync_queries.values()),
                "sync_answered": self.sync_answered}
