"""The node's network map, version, target registry and store: what an *admitted* request
does (``node_server.admission`` decided it may), without I/O beyond the store.

The network map ``P_net`` is the sum of every applied delta (Algorithm 2 with delta
semantics); its version is the set of their identities (:mod:`protocol.versions`). One
identity, one content: each delta's digest is kept, a resend with the same digest is a
duplicate (acknowledged again, applied once), one with another digest a conflict, refused
(``conflict``), kept in the store and logged at error level: it means a broken or hostile
sender.

Each delta covers a range of its robot's steps (``WireDelta.first_step..last_step``), which
admission bounds alone; here, where the robot's other deltas are, its ranges must follow its
sequence numbers without overlap (the same step deposited twice is physically impossible):
an exchange that breaks that is refused ``implausible``. Deltas of one robot may arrive in
any order (from other nodes, resent), so a delta is checked against its neighbours by seq,
whichever came first.

Swarm t_back (``t_back = "swarm"``, ``pheromone.tback.evolve_swarm``): an exchange that states
the robot's ``t_back`` adds one report to the swarm's history, tied to the newest delta it
applied: that t_back and the gain the node measures itself (``pheromone.tback.swarm_gain``:
cells the exchange's new deltas make new to this node's map, per step they cover), so a robot
cannot claim a gain its deposits did not make. A report whose t_back exceeds those steps (no
robot searches longer than it deposits) is not kept. Reports travel with their deltas to the
other nodes, so each node holds each once, in the order it applied them; the reply carries the
window of the last reports, one per robot of the fleet, as the batch simulator's window.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from node_server.admission import AdmittedExchange, AdmittedReplica, CheckedDelta, Refusal
from node_server.registry import TargetRegistry
from node_server.store import Store, StoredDelta, delta_digest
from pheromone.maps import Delta
from pheromone.tback import swarm_gain
from protocol.config import MissionConfig
from protocol.limits import Limits
from protocol.messages import (
    Code,
    Download,
    ExchangeReply,
    Replica,
    Sighting,
    StatusReply,
    StatusRequest,
    SwarmReport,
    SwarmWindow,
    SyncRequest,
    TargetEntry,
    WireDelta,
    WireError,
)
from protocol.versions import Version, WireVersion

log = logging.getLogger("node_server")

Identity = tuple[str, int]


class ExchangeCounts:
    """Exchanges served, refused and in error: counted by two stages (admission refuses, the
    state serves), so behind their own lock, the one thing of the node both stages touch."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.exchanges = self.refusals = self.errors = 0

    def add(self, outcome: str) -> None:
        with self._lock:
            self.exchanges += 1
            if outcome == "refused":
                self.refusals += 1
            elif outcome != "ok":
                self.errors += 1

    def snapshot(self) -> tuple[int, int, int]:
        """(exchanges, refusals, errors), read at once."""
        with self._lock:
            return self.exchanges, self.refusals, self.errors


def refusal_reply(node_id: str, r: Refusal, map_version: int) -> ExchangeReply:
    """The reply to an exchange that was not served. ``map_version``: the one the state stage
    published last (a refusal on the admission stage never reads the state's version)."""
    return ExchangeReply(node_id=node_id, exchange_id=r.exchange_id, outcome=r.outcome,
                         reason=r.reason, code=r.code.value, map_version=map_version)


@dataclass
class ExchangeOutcome:
    reply: ExchangeReply
    request: dict
    new_deltas: list[WireDelta] = field(default_factory=list)
    new_sightings: list[Sighting] = field(default_factory=list)
    new_reports: list[SwarmReport] = field(default_factory=list)


class NodeState:
    def __init__(self, mission: MissionConfig, node_id: str, fleet: list[str], store: Store,
                 limits: Limits | None = None) -> None:
        self.mission = mission
        self.node_id = node_id
        mission.node(node_id)
        self.fleet = frozenset(fleet)
        self.store = store
        self.limits = limits or mission.limits
        grid = mission.grid
        self.accessible = grid.accessible
        self.map = grid.initial_map()
        self.version = Version()
        self.deltas: dict[Identity, Delta] = {}
        self.steps: dict[Identity, tuple[int, int]] = {}
        """Per delta, the robot's steps it covers (first, last)."""
        self._seqs: dict[str, list[int]] = {}
        """Per robot, the seqs of its deltas held, sorted (their neighbours, by bisection)."""
        self.digests: dict[Identity, bytes] = {}
        self.sightings: dict[str, Sighting] = {}
        self._per_robot: Counter[str] = Counter()
        self._registry = TargetRegistry(self.limits.target_merge_radius_m)
        self._fix_unix_s: dict[str, float] = {}
        """Per robot, when (unix s) the newest fix the node accepted was taken."""
        self.robots_seen: set[str] = set()
        self.counts = ExchangeCounts()
        self.conflicts = 0
        for d in store.deltas():
            self._apply(d.robot_id, d.seq, d.steps, d.delta, d.digest)
        for s in store.sightings():
            self._add_sighting(s)
        self.reports: list[SwarmReport] = []
        """The swarm's t_back history, in the order this node applied it."""
        self._report_of: dict[Identity, SwarmReport] = {}
        for rep in store.reports():
            self._add_report(rep)
        self.window = len(self.fleet)
        """Reports a robot gets back: one per robot, the batch simulator's window."""

    # -- the map ---------------------------------------------------------------------------

    def _apply(self, robot_id: str, seq: int, steps: tuple[int, int], delta: Delta,
               digest: bytes) -> None:
        delta.add_to(self.map)
        self.version.add(robot_id, seq)
        self.deltas[(robot_id, seq)] = delta
        self.steps[(robot_id, seq)] = steps
        self.digests[(robot_id, seq)] = digest
        bisect.insort(self._seqs.setdefault(robot_id, []), seq)

    def _wire(self, ident: Identity) -> WireDelta:
        return WireDelta.of(*ident, self.deltas[ident], *self.steps[ident])

    def _add_sighting(self, s: Sighting) -> None:
        self.sightings[s.key] = s
        self._per_robot[s.robot_id] += 1
        self._registry.add(s)

    def _add_report(self, rep: SwarmReport) -> None:
        self.reports.append(rep)
        self._report_of[(rep.robot_id, rep.seq)] = rep

    def _report(self, robot_id: str, t_back: float, fresh: list[tuple[CheckedDelta, bytes]]
                ) -> SwarmReport | None:
        """The swarm report of an exchange that applies ``fresh``, measured on the map before
        they are added; None if none is new or ``t_back`` is longer than their steps."""
        if not fresh:
            return None
        steps = sum(c.wire.steps for c, _ in fresh)
        newest = max(c.wire.seq for c, _ in fresh)
        if t_back > steps:
            log.warning("node %s: robot %s states t_back %g for deltas covering %d steps: no "
                        "swarm report kept (a robot cannot search longer than it deposits)",
                        self.node_id, robot_id, t_back, steps)
            return None
        cells = np.unique(np.concatenate([c.delta.cells for c, _ in fresh]))
        new = int(np.count_nonzero(self.map.ravel()[cells] == 0))
        return SwarmReport(robot_id=robot_id, seq=newest, t_back=t_back,
                           gain=swarm_gain(new, steps))

    def swarm_window(self, robot_id: str, deltas: list[WireDelta]) -> SwarmWindow:
        """The gain of the report of the robot's newest delta here (None: none held), and the
        last :attr:`window` reports of the swarm's history."""
        mine = self._report_of.get((robot_id, max(d.seq for d in deltas))) if deltas else None
        last = self.reports[-self.window:]
        return SwarmWindow(gain=mine.gain if mine else None, t_backs=[r.t_back for r in last],
                           gains=[r.gain for r in last])

    def _sort(self, deltas: list[CheckedDelta], via: str
              ) -> tuple[list[tuple[CheckedDelta, bytes]], list[Identity]]:
        """The deltas not yet held (with their digests), and the identities offered with a
        content other than the one held (conflicts, each recorded and logged)."""
        fresh: list[tuple[CheckedDelta, bytes]] = []
        seen: dict[Identity, bytes] = {}
        conflicts: list[Identity] = []
        for c in deltas:
            ident = (c.wire.robot_id, c.wire.seq)
            digest = delta_digest(c.delta, c.wire.first_step, c.wire.last_step)
            held = self.digests.get(ident, seen.get(ident))
            if held is None:
                fresh.append((c, digest))
                seen[ident] = digest
            elif held != digest:
                conflicts.append(ident)
                self.conflicts += 1
                self.store.add_conflict(ident[0], ident[1], held, digest, via)
                log.error("node %s: CONFLICT: delta %s/%d offered via %s with content %s, but "
                          "the node holds %s for that identity: a broken or hostile sender "
                          "(kept in the store's conflicts table)", self.node_id, ident[0],
                          ident[1], via, digest.hex(), held.hex())
        return fresh, conflicts

    def _out_of_order(self, fresh: list[tuple[CheckedDelta, bytes]]) -> list[str]:
        """Why fresh deltas' step ranges cannot stand beside their robot's other deltas (held,
        or fresh too): each range must end before the next seq's begins. Only the neighbours
        by seq are compared; a fresh delta's nearest held ones are found by bisection."""
        why: list[str] = []
        by_robot = itertools.groupby(sorted((c.wire.robot_id, c.wire.seq, c.wire.first_step,
                                             c.wire.last_step) for c, _ in fresh),
                                     key=lambda t: t[0])
        for robot, group in by_robot:
            new = {seq: (first, last) for _, seq, first, last in group}
            held = self._seqs.get(robot, [])
            near = set(new)
            for seq in new:
                i = bisect.bisect_left(held, seq)
                near.update(held[max(0, i - 1):i + 1])
            for a, b in itertools.pairwise(sorted(near)):
                if a not in new and b not in new:
                    continue  # two held ones: checked when they came (and maybe not adjacent)
                ra = new.get(a) or self.steps[(robot, a)]
                rb = new.get(b) or self.steps[(robot, b)]
                if ra[1] >= rb[0]:
                    why.append(f"delta {robot}/{b} covers steps {rb[0]}-{rb[1]}, but {robot}/{a}"
                               f" covers {ra[0]}-{ra[1]}: a robot's step ranges may not overlap"
                               f" nor go backwards against its seq order")
        return why

    def _commit(self, fresh: list[tuple[CheckedDelta, bytes]], sightings: list[Sighting],
                via: str, reports: list[SwarmReport]
                ) -> tuple[list[WireDelta], list[Sighting], list[SwarmReport]]:
        """Store all in one transaction, then add the new ones to the map, the registry and
        the swarm's history (``reports``: each of one of ``fresh``)."""
        new_sightings: list[Sighting] = []
        for s in sightings:
            if s.key not in self.sightings and s.key not in {n.key for n in new_sightings}:
                new_sightings.append(s)
        stored = self.store.add([StoredDelta(c.wire.robot_id, c.wire.seq, c.wire.first_step,
                                             c.wire.last_step, c.delta, digest)
                                 for c, digest in fresh], new_sightings, via, reports)
        applied = []
        for (c, digest), new in zip(fresh, stored, strict=True):
            if new:
                self._apply(c.wire.robot_id, c.wire.seq, (c.wire.first_step, c.wire.last_step),
                            c.delta, digest)
                applied.append(c.wire)
        for s in new_sightings:
            self._add_sighting(s)
        new_reports = []
        for rep in reports:
            ident = (rep.robot_id, rep.seq)
            if ident in self.digests and ident not in self._report_of:
                self._add_report(rep)
                new_reports.append(rep)
        return applied, new_sightings, new_reports

    def download(self, have: WireVersion) -> Download:
        """What a holder of ``have`` lacks: the missing deltas, or the whole map where that
        carries fewer cells and ``have`` holds nothing this node lacks."""
        missing = self.version.missing_from(have)
        delta_cells = sum(len(self.deltas[i]) for i in missing)
        cells, values = self._nonzero()
        if cells.size < delta_cells and self.version.covers(have):
            return Download(mode="full", cells=cells.tolist(), values=values.tolist())
        return Download.model_construct(
            mode="deltas", deltas=[self._wire(i) for i in missing],
            cells=[], values=[],
        )

    def _nonzero(self) -> tuple[np.ndarray, np.ndarray]:
        flat = self.map.ravel()
        nz = np.flatnonzero(np.isfinite(flat) & (flat != 0))
        return nz, flat[nz]

    # -- the exchange ----------------------------------------------------------------------

    def exchange(self, adm: AdmittedExchange, now_unix_s: float | None = None) -> ExchangeOutcome:
        """One admitted robot exchange (Section 4.2, Algorithm 2 with delta semantics): what
        only the node's state can refuse (a replayed fix, a sightings cap, a conflict), or
        the deltas made durable, applied and acknowledged, and the download."""
        req = adm.request
        request = req.model_dump(mode="json")
        now = time.time() if now_unix_s is None else now_unix_s
        fix_unix_s = now - adm.fix_age_s
        try:
            newest = self._fix_unix_s.get(req.robot_id)
            slack = self.limits.fix_clock_slack_s
            if newest is not None and fix_unix_s < newest - slack:
                raise WireError(Code.STALE_FIX, (
                    f"fix taken {newest - fix_unix_s:.1f} s before one robot {req.robot_id} "
                    f"already presented here (a replayed fix; slack {slack:g} s)"))
            new_here = {s.key for s in adm.sightings} - set(self.sightings)
            cap = self.limits.max_sightings_per_robot
            if self._per_robot[req.robot_id] + len(new_here) > cap:
                raise WireError(Code.TOO_MANY, (
                    f"robot {req.robot_id} would hold {self._per_robot[req.robot_id] + len(new_here)} "
                    f"target sightings, more than limits.max_sightings_per_robot={cap}"))
            fresh, conflicts = self._sort(adm.deltas, f"robot {req.robot_id}")
            if conflicts:
                r, s = conflicts[0]
                raise WireError(Code.CONFLICT, (
                    f"delta {r}/{s} is already held with other content: one identity, one "
                    f"content; nothing of this exchange was applied ({len(conflicts)} conflicts)"))
            disorder = self._out_of_order(fresh)
            if disorder:
                raise WireError(Code.IMPLAUSIBLE, f"{disorder[0]}; nothing of this exchange was "
                                                  f"applied")
            report = None if req.t_back is None else self._report(req.robot_id, req.t_back, fresh)
            new_deltas, new_sightings, new_reports = self._commit(
                fresh, adm.sightings, self.node_id, [report] if report else [])
        except WireError as exc:
            return ExchangeOutcome(self.refusal(Refusal.of(exc, req.exchange_id)), request)
        self.counts.add("ok")
        self._fix_unix_s[req.robot_id] = max(fix_unix_s, newest or fix_unix_s)
        self.robots_seen.add(req.robot_id)
        reply = ExchangeReply(
            node_id=self.node_id, exchange_id=req.exchange_id, outcome="ok",
            acked=[d.seq for d in req.deltas], version=self.version.to_wire(),
            download=self.download(req.have), map_version=self.version.count(),
            swarm=None if req.t_back is None else self.swarm_window(req.robot_id, req.deltas),
        )
        return ExchangeOutcome(reply, request, new_deltas, new_sightings, new_reports)

    def refusal(self, r: Refusal) -> ExchangeReply:
        """The reply to an exchange the state did not serve (counted as a refusal or an error)."""
        self.counts.add(r.outcome)
        return refusal_reply(self.node_id, r, self.version.count())

    # -- status, registry ------------------------------------------------------------------

    def status(self, req: StatusRequest) -> StatusReply:
        """The node's state; it answers whatever the map holds (non-finite cells, which the
        admission step makes impossible, are counted, not summed)."""
        cells, values = self._nonzero()
        full = Download(mode="full", cells=cells.tolist(), values=values.tolist()) \
            if req.include_map else None
        acc = self.map[self.accessible]
        finite = np.isfinite(acc)
        with np.errstate(over="ignore", invalid="ignore"):
            total = float(acc[finite].sum())
        overflow = not math.isfinite(total)  # finite cells whose sum is not: say so, answer
        exchanges, refusals, errors = self.counts.snapshot()
        return StatusReply(
            node_id=self.node_id, mission=self.mission.mission,
            map_version=self.version.count(), version=self.version.to_wire(),
            robots_seen=sorted(self.robots_seen), targets=self.registry(),
            map_total=0.0 if overflow else total,
            nonfinite_cells=int(acc.size - int(finite.sum())) + int(overflow),
            exchanges=exchanges, refusals=refusals, errors=errors, conflicts=self.conflicts, map=full,
        )

    def status_error(self, r: Refusal) -> StatusReply:
        return StatusReply(node_id=self.node_id, mission=self.mission.mission, outcome="error",
                           reason=r.reason, code=r.code.value)

    def registry(self) -> list[TargetEntry]:
        """Targets with reports merged (:mod:`node_server.registry`)."""
        return self._registry.entries()

    # -- replication -----------------------------------------------------------------------

    def sync_answer(self, req: SyncRequest) -> Replica:
        """Anti-entropy: what the asking peer lacks, at most ``sync_max_cells`` cells of it,
        ``more`` if there is more (the peer then asks this node again, and only this one)."""
        out: list[WireDelta] = []
        budget = self.limits.sync_max_cells
        more = False
        for r, s in self.version.missing_from(req.version):
            d = self.deltas[(r, s)]
            if out and len(d) > budget:
                more = True
                break
            out.append(self._wire((r, s)))
            budget -= len(d)
        known = set(req.sightings)
        sightings = [s for k, s in sorted(self.sightings.items()) if k not in known]
        return Replica(mission=self.mission.mission, node_id=self.node_id, deltas=out,
                       sightings=sightings, more=more, reports=self.reports_of(out))

    def reports_of(self, deltas: list[WireDelta]) -> list[SwarmReport]:
        """The swarm reports held for ``deltas``, to travel with them."""
        found = (self._report_of.get((d.robot_id, d.seq)) for d in deltas)
        return [r for r in found if r is not None]

    def sync_error(self, r: Refusal) -> Replica:
        return Replica(mission=self.mission.mission, node_id=self.node_id, outcome="error",
                       reason=r.reason, code=r.code.value)

    def sync_request(self) -> SyncRequest:
        return SyncRequest(mission=self.mission.mission, node_id=self.node_id,
                           version=self.version.to_wire(), sightings=sorted(self.sightings))

    def take_replica(self, adm: AdmittedReplica
                     ) -> tuple[list[WireDelta], list[Sighting], list[SwarmReport]]:
        """Apply a peer's admitted deltas, sightings and swarm reports, each identity once; a
        conflicting delta is left out (and recorded), the others applied, with the reports
        of those (a report of no delta applied here is dropped: the one it came with is
        held already, or was refused). Step ranges out of order are logged, not refused: the
        peer admitted the delta (the robot raced two nodes), and refusing it here would keep
        the two nodes' maps apart for ever."""
        fresh, _ = self._sort(adm.deltas, f"node {adm.sender}")
        for why in self._out_of_order(fresh):
            log.warning("node %s: from node %s: %s (applied: the peer admitted it)",
                        self.node_id, adm.sender, why)
        cap = self.limits.max_sightings_per_robot
        per = Counter(self._per_robot)
        sightings = []
        for s in adm.replica.sightings:
            if s.key not in self.sightings and per[s.robot_id] < cap:
                per[s.robot_id] += 1
                sightings.append(s)
        idents = {(c.wire.robot_id, c.wire.seq) for c, _ in fresh}
        reports = [r for r in adm.replica.reports if (r.robot_id, r.seq) in idents]
        return self._commit(fresh, sightings, adm.sender, reports)
