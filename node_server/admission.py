"""The node's admission step: ``(key, request bytes, limits) -> a typed decision``, pure.

Everything a node can check without its state happens here, cheapest first, so a refused
request costs little and is never fully decoded: size (on the raw bytes), identity (the
robot id from the key, which the fleet ACL binds to the robot's login), the JSON, the head
(mission, robot id, the proximity gate of Section 4.2), the lengths of the lists, and only
then the deltas (Algorithm 1's grid, the deposit law eq. 19-20) and the targets (inside the
AOI plus a margin). The result is an ``Admitted*`` value for :class:`NodeState`, which sees
nothing else, or a :class:`Refusal` with a :class:`~protocol.messages.Code`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pydantic_core
from pydantic import ValidationError
from shapely.geometry import Point
from shapely.prepared import prep

from pheromone.errors import InvalidDelta
from pheromone.maps import Delta
from protocol import keys
from protocol.config import MissionConfig
from protocol.limits import Limits
from protocol.messages import (
    Code,
    ExchangeHead,
    ExchangeRequest,
    Fix,
    Replica,
    Sighting,
    StatusRequest,
    SyncRequest,
    WireDelta,
    WireError,
    validation_error,
)
from protocol.versions import WireVersion, ranges_problem
from runtime.security import IdentityMismatch, exchange_requester

HEAD_PREFIX_BYTES = 4096
"""How much of a large request is read first, for its head (the wire models put mission,
robot id, exchange id and fix first: a few hundred bytes)."""
HEAD_FIELDS = ("mission", "robot_id", "exchange_id", "fix")

REFUSED_CODES = frozenset({Code.OUTSIDE_GATE, Code.GATE, Code.STALE_FIX, Code.BUSY,
                           Code.SUPERSEDED})
"""Codes of a well-formed request the node will not serve now (outcome ``refused``); every
other code is an ``error``: the request itself is wrong."""


@dataclass(frozen=True)
class Refusal:
    """A request not admitted: its code, the sentence, and what the record shows of it."""

    code: Code
    reason: str
    exchange_id: str = ""
    request: dict[str, Any] = field(default_factory=dict)

    @property
    def outcome(self) -> Literal["refused", "error"]:
        return "refused" if self.code in REFUSED_CODES else "error"

    @staticmethod
    def of(exc: WireError, exchange_id: str = "", request: dict[str, Any] | None = None) -> Refusal:
        return Refusal(exc.code, exc.reason, exchange_id, request or {})


@dataclass(frozen=True)
class CheckedDelta:
    """A wire delta that passed every check, with its array form."""

    wire: WireDelta
    delta: Delta


@dataclass(frozen=True)
class AdmittedExchange:
    request: ExchangeRequest
    deltas: list[CheckedDelta]
    sightings: list[Sighting]
    fix_age_s: float
    """The fix's age as the node sees it: the reported age plus the time queued here."""


@dataclass(frozen=True)
class AdmittedReplica:
    sender: str
    """The peer node, from the key it published on (never from the message)."""
    replica: Replica
    deltas: list[CheckedDelta]


class Admission:
    """The checks of one node: the mission, its fleet and nodes, the node's own position and
    the limits, all fixed at start, so every method is a pure function of its arguments."""

    def __init__(self, mission: MissionConfig, node_id: str, fleet: Iterable[str],
                 limits: Limits | None = None) -> None:
        self.mission = mission
        self.node_id = node_id
        self.limits = limits or mission.limits
        spec = mission.node(node_id)
        self.x_m, self.y_m = spec.x_m, spec.y_m
        self.fleet = frozenset(fleet)
        self.peers = frozenset(n.id for n in mission.nodes) - {node_id}
        grid = mission.grid
        self.map_size = int(np.prod(grid.shape))
        self.accessible = grid.accessible
        self._aoi = prep(mission.aoi_polygon.buffer(self.limits.target_margin_m))

    # -- the robot's exchange ----------------------------------------------------------------

    def exchange(self, key: str, raw: bytes, waited_s: float, now_unix_s: float
                 ) -> AdmittedExchange | Refusal:
        """Admit one exchange queried on ``key``, which waited ``waited_s`` at the node, at
        ``now_unix_s`` (the node's clock)."""
        lim = self.limits
        if len(raw) > lim.max_message_bytes:
            return Refusal(Code.OVERSIZED, f"{len(raw)} bytes, more than {lim.max_message_bytes}",
                           request=_raw_dict(raw))
        try:
            robot = exchange_requester(key)
        except IdentityMismatch as exc:
            return Refusal(Code.IDENTITY, str(exc), request=_raw_dict(raw))
        if robot not in self.fleet:
            return Refusal(Code.UNKNOWN_ROBOT, f"robot {robot!r} is not in this mission's fleet",
                           request=_raw_dict(raw))
        if len(raw) > HEAD_PREFIX_BYTES:
            early = self._refuse_by_head(key, robot, raw, waited_s)
            if early is not None:
                return early
        try:
            doc = _object(raw)
        except WireError as exc:
            return Refusal.of(exc, "", _raw_dict(raw))
        try:
            head = _validate(ExchangeHead, doc)
        except WireError as exc:
            xid = doc.get("exchange_id")
            return Refusal.of(exc, xid if isinstance(xid, str) and len(xid) <= 128 else "",
                              _raw_dict(raw))
        xid = head.exchange_id
        try:
            self._check_head(key, robot, head, waited_s)
            _count(doc, "deltas", lim.max_deltas_per_exchange)
            _count(doc, "targets", lim.max_targets_per_exchange)
            _count_ranges(doc.get("have"), "have", lim.max_version_ranges)
            req = _validate(ExchangeRequest, doc)
            self._check_version(req.have, "have")
            deltas = self.check_deltas(req.deltas, now_unix_s)
            for d in req.deltas:
                if d.robot_id != robot:
                    raise WireError(Code.IDENTITY, f"delta {d.robot_id}/{d.seq} is not robot "
                                                   f"{robot}'s")
            sightings = [Sighting(robot_id=robot, **t.model_dump()) for t in req.targets]
            self._check_sightings(sightings)
        except WireError as exc:
            return Refusal.of(exc, xid, _head_dict(head, raw))
        return AdmittedExchange(req, deltas, sightings, head.fix.age_s + waited_s)

    def _refuse_by_head(self, key: str, robot: str, raw: bytes, waited_s: float
                        ) -> Refusal | None:
        """A large request refused on its head alone, read from its first bytes: the head
        fields must all be complete there (another key follows each of them), else None and
        the whole request is read. Only ever refuses, never admits; a crafted request whose
        prefix differs from its whole (a duplicate key) is refused, which costs nobody."""
        try:
            doc = pydantic_core.from_json(raw[:HEAD_PREFIX_BYTES], allow_partial=True)
        except (ValueError, RecursionError):
            return None
        if not isinstance(doc, dict):
            return None
        order = list(doc)
        if any(k not in doc or order.index(k) == len(order) - 1 for k in HEAD_FIELDS):
            return None
        try:
            head = ExchangeHead.model_validate({k: doc[k] for k in HEAD_FIELDS})
            self._check_head(key, robot, head, waited_s)
        except ValidationError:
            return None
        except WireError as exc:
            return Refusal.of(exc, head.exchange_id, _head_dict(head, raw))
        return None

    def _check_head(self, key: str, robot: str, head: ExchangeHead, waited_s: float) -> None:
        self._check_mission(head.mission)
        if head.robot_id != robot:
            raise WireError(Code.IDENTITY, (
                f"an exchange on {key} claims to come from robot {head.robot_id!r}, but the "
                f"fleet ACL admits only robot {robot!r} on that key: refusing to act as "
                f"{head.robot_id!r}"))
        self._gate(head.fix, waited_s)

    def _gate(self, fix: Fix, waited_s: float) -> None:
        lim, radius = self.limits, self.mission.gate_radius_m
        dist = math.hypot(fix.x_m - self.x_m, fix.y_m - self.y_m)
        if dist > radius:
            raise WireError(Code.OUTSIDE_GATE, f"fix is {dist:.1f} m from node {self.node_id}, "
                                               f"gate radius {radius:g} m")
        if fix.accuracy_m > radius:
            raise WireError(Code.GATE, f"fix accuracy {fix.accuracy_m:.3g} m is worse than the "
                                       f"gate radius {radius:g} m: it cannot place the robot "
                                       f"within reach of node {self.node_id}")
        if fix.depth_m > lim.max_depth_m:
            raise WireError(Code.GATE, f"depth {fix.depth_m:.3g} m is beyond the mission's "
                                       f"bound limits.max_depth_m={lim.max_depth_m:g} m")
        age = fix.age_s + waited_s
        if age > lim.max_fix_age_s:
            raise WireError(Code.STALE_FIX, f"fix is {age:.1f} s old ({fix.age_s:.1f} s as "
                                            f"reported, {waited_s:.1f} s queued at the node), "
                                            f"limit {lim.max_fix_age_s:g} s")

    # -- checks shared by exchanges and replicas ----------------------------------------------

    def _check_mission(self, mission: str) -> None:
        if mission != self.mission.mission:
            raise WireError(Code.MISSION, f"mission {mission!r} is not this node's "
                                          f"{self.mission.mission!r}")

    def _check_version(self, version: WireVersion, where: str) -> None:
        for r, ranges in version.items():
            why = ranges_problem(ranges)
            if why:
                raise WireError(Code.INVALID, f"{where}.{r}: {why}")

    def check_deltas(self, deltas: list[WireDelta], now_unix_s: float) -> list[CheckedDelta]:
        """Each delta on the grid (Algorithm 1) and possible under the deposit law (eq. 19-20)
        in the steps it covers: every value a whole number of deposits of ``deposit_k``, and
        neither one cell nor the total more than ``deposit_k`` per step of its range; the range
        within the mission's steps (:meth:`steps_allowed`). Raises :class:`WireError` naming
        the bound. Whether ranges overlap needs the robot's other deltas: ``NodeState``."""
        out = []
        k = self.mission.deposit_k
        lim = self.limits
        top_step, why_top = self.steps_allowed(now_unix_s)
        for wd in deltas:
            if wd.robot_id not in self.fleet:
                raise WireError(Code.UNKNOWN_ROBOT, f"delta of robot {wd.robot_id!r}, not in "
                                                    f"this mission's fleet")
            name = f"delta {wd.robot_id}/{wd.seq}"
            if wd.last_step > top_step:
                raise WireError(Code.IMPLAUSIBLE, f"{name}: last_step {wd.last_step} is beyond "
                                                  f"{why_top}")
            delta = wd.to_delta()
            try:
                delta.validate(self.map_size, self.accessible)
            except InvalidDelta as exc:
                raise WireError(Code.INVALID, f"{name}: {exc}") from None
            v = delta.values
            if v.size:
                units = v / k
                off = np.abs(units - np.rint(units)) > lim.deposit_rel_tol * np.maximum(units, 1.0)
                bad = np.flatnonzero(off | (np.rint(units) < 1))
                if bad.size:
                    i = int(bad[0])
                    raise WireError(Code.IMPLAUSIBLE, (
                        f"{name}: value {v[i]:.6g} at cell {int(delta.cells[i])} is not a whole "
                        f"positive number of deposits of deposit_k={k:g} (eq. 19-20)"))
                cap = k * wd.steps
                span = f"steps {wd.first_step}-{wd.last_step}"
                top = int(np.argmax(v))
                if v[top] > cap * (1 + lim.deposit_rel_tol):
                    raise WireError(Code.IMPLAUSIBLE, (
                        f"{name}: {v[top]:.6g} at cell {int(delta.cells[top])} is more than "
                        f"deposit_k={k:g} per step in its {wd.steps} {span} ({cap:g})"))
                total = float(v.sum())
                if total > cap * (1 + lim.deposit_rel_tol):
                    raise WireError(Code.IMPLAUSIBLE, (
                        f"{name}: total {total:.6g} is more than deposit_k={k:g} per step in its "
                        f"{wd.steps} {span} ({cap:g})"))
            out.append(CheckedDelta(wd, delta))
        return out

    def steps_allowed(self, now_unix_s: float) -> tuple[int, str]:
        """The highest step a robot can have reached at ``now_unix_s``, and the bound's name:
        ``limits.max_step``, or, where the mission states its clock (``step_min_s`` and
        ``mission_start_unix_s``), the steps its elapsed time allows plus ``step_slack``."""
        lim = self.limits
        if lim.step_min_s is None or lim.mission_start_unix_s is None:
            return lim.max_step, f"limits.max_step={lim.max_step}"
        elapsed_s = max(0.0, now_unix_s - lim.mission_start_unix_s)
        clock = int(elapsed_s / lim.step_min_s) + lim.step_slack
        if clock >= lim.max_step:
            return lim.max_step, f"limits.max_step={lim.max_step}"
        return clock, (f"the {clock} steps the mission clock allows ({elapsed_s:.0f} s since "
                       f"limits.mission_start_unix_s at limits.step_min_s={lim.step_min_s:g} s "
                       f"per step, plus limits.step_slack={lim.step_slack})")

    def _check_sightings(self, sightings: list[Sighting]) -> None:
        for s in sightings:
            if s.robot_id not in self.fleet:
                raise WireError(Code.UNKNOWN_ROBOT, f"sighting by robot {s.robot_id!r}, not in "
                                                    f"this mission's fleet")
            if not self._aoi.contains(Point(s.x_m, s.y_m)):
                raise WireError(Code.IMPLAUSIBLE, (
                    f"target {s.target_id} at ({s.x_m:.6g}, {s.y_m:.6g}) m is more than "
                    f"limits.target_margin_m={self.limits.target_margin_m:g} m outside the AOI"))

    # -- status, sync, replicas -------------------------------------------------------------

    def status(self, raw: bytes) -> StatusRequest | Refusal:
        try:
            self._size(raw)
            req = _validate(StatusRequest, _object(raw))
            self._check_mission(req.mission)
        except WireError as exc:
            return Refusal.of(exc)
        return req

    def sync(self, raw: bytes) -> SyncRequest | Refusal:
        """A peer's anti-entropy request: what it holds; it must be a node of the mission."""
        try:
            self._size(raw)
            doc = _object(raw)
            _count_ranges(doc.get("version"), "version", self.limits.max_version_ranges)
            req = _validate(SyncRequest, doc)
            self._check_mission(req.mission)
            if req.node_id not in self.peers:
                raise WireError(Code.UNKNOWN_NODE, f"node {req.node_id!r} is not another node of "
                                                   f"mission {self.mission.mission}")
            self._check_version(req.version, "version")
        except WireError as exc:
            return Refusal.of(exc)
        return req

    def replica(self, key: str, raw: bytes, now_unix_s: float) -> AdmittedReplica | Refusal:
        """Deltas and sightings from the peer named by ``key`` (its replica put, or its sync
        reply): checked like a robot's."""
        try:
            sender = keys.id_in(key, "node")
        except (ValueError, IndexError):
            return Refusal(Code.IDENTITY, f"{key} names no node")
        try:
            if sender not in self.peers:
                raise WireError(Code.UNKNOWN_NODE, f"replica on {key}: {sender!r} is not another "
                                                   f"node of mission {self.mission.mission}")
            self._size(raw)
            rep = _validate(Replica, _object(raw))
            self._check_mission(rep.mission)
            if rep.node_id != sender:
                raise WireError(Code.IDENTITY, f"replica on {key} claims to come from node "
                                               f"{rep.node_id!r}")
            if rep.outcome != "ok":
                raise WireError(Code(rep.code) if rep.code in Code._value2member_map_ else
                                Code.INVALID, f"peer {sender} answered: {rep.reason}")
            deltas = self.check_deltas(rep.deltas, now_unix_s)
            self._check_sightings(rep.sightings)
        except WireError as exc:
            return Refusal.of(exc)
        return AdmittedReplica(sender, rep, deltas)

    def _size(self, raw: bytes) -> None:
        if len(raw) > self.limits.max_message_bytes:
            raise WireError(Code.OVERSIZED, f"{len(raw)} bytes, more than "
                                            f"{self.limits.max_message_bytes}")


def _object(raw: bytes) -> dict[str, Any]:
    """The JSON object of a message (tokenised in Rust, not yet validated)."""
    try:
        doc = pydantic_core.from_json(raw)
    except (ValueError, RecursionError) as exc:
        raise WireError(Code.MALFORMED, f"not JSON: {exc}"[:200]) from None
    if not isinstance(doc, dict):
        raise WireError(Code.INVALID, f"message: a JSON object is required, got "
                                      f"{type(doc).__name__}")
    return doc


def _validate(model: Any, doc: Mapping[str, Any]) -> Any:
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise validation_error(exc) from None


def _count(doc: Mapping[str, Any], name: str, most: int) -> None:
    value = doc.get(name)
    if isinstance(value, list) and len(value) > most:
        raise WireError(Code.OVERSIZED, f"{name}: {len(value)} items, more than the limit {most}")


def _count_ranges(version: Any, where: str, most: int) -> None:
    if isinstance(version, dict):
        n = sum(len(v) for v in version.values() if isinstance(v, list))
        if n > most:
            raise WireError(Code.OVERSIZED, f"{where}: {n} ranges, more than "
                                            f"limits.max_version_ranges={most}")


def _raw_dict(raw: bytes) -> dict[str, Any]:
    return {"raw": raw[:200].decode("utf-8", errors="replace"), "bytes": len(raw)}


def _head_dict(head: ExchangeHead, raw: bytes) -> dict[str, Any]:
    return {**head.model_dump(mode="json"), "bytes": len(raw)}
