"""The wire messages between robot agents, node servers and the mission runner.

Every message is one JSON object (UTF-8) validated by a frozen pydantic model that forbids
unknown keys and non-finite numbers; :func:`decode` also bounds its size. A pheromone delta
travels sparse, as flat cell indices (``i * n + j`` on the mission's grid, Algorithm 1) and
the values added there (eq. 19-20), so bytes follow new information, not the map size.

The exchange (docs/SPEC.md, "The exchange"): the robot sends an :class:`ExchangeRequest` with
its fix, the version it holds (:mod:`protocol.versions`), every delta not yet acknowledged
and the targets it detected since its last exchange; the node answers with an
:class:`ExchangeReply`: the sequence numbers it made durable, and the download, i.e. the
deltas the robot lacks or, where smaller, the whole map.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, ClassVar, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pheromone.maps import Delta
from protocol.limits import DEFAULT_LIMITS, MAX_CALLER_TIMEOUT_S, MAX_CELL, MAX_LIST, MAX_SEQ
from protocol.versions import WireVersion

MAX_MESSAGE_BYTES = DEFAULT_LIMITS.max_message_bytes
"""The default size bound (``protocol.limits.Limits.max_message_bytes``)."""

Identifier = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Cell = Annotated[int, Field(ge=0, le=MAX_CELL)]
Seq = Annotated[int, Field(ge=1, le=MAX_SEQ)]
Step = Annotated[int, Field(ge=0, le=MAX_SEQ)]
RobotStep = Annotated[int, Field(ge=1, le=MAX_SEQ)]
"""A step of one robot as its ledger counts them: its n-th deposit is step n (one deposit per
step, docs/SPEC.md simulation semantics 4)."""


class Code(StrEnum):
    """Every error code a node server answers with, on every key (exchange, status, sync,
    replica). The reply's ``reason`` says, in a sentence, what exactly was wrong."""

    MALFORMED = "malformed"
    """Not a JSON object (truncated, too deeply nested, not UTF-8)."""
    OVERSIZED = "oversized"
    """More bytes than ``limits.max_message_bytes``, or longer lists than the limits allow."""
    INVALID = "invalid"
    """Wrong shape or values: a missing or unknown field, NaN, a cell off the grid."""
    MISSION = "mission"
    """Another mission's message."""
    UNKNOWN_ROBOT = "unknown_robot"
    """A robot id not in the node's fleet."""
    UNKNOWN_NODE = "unknown_node"
    """A replica or sync from a node that is not one of the mission's (or the node itself)."""
    IDENTITY = "identity"
    """The id inside the message is not the one its key (and so its login) carries."""
    OUTSIDE_GATE = "outside_gate"
    """The fix is farther from the node than the gate radius."""
    GATE = "gate"
    """The fix cannot be trusted for the gate: accuracy worse than the gate radius, or depth
    outside the mission's bound."""
    STALE_FIX = "stale_fix"
    """The fix is older than ``limits.max_fix_age_s`` (or older than one already seen)."""
    IMPLAUSIBLE = "implausible"
    """Physically impossible content: a deposit no robot can have made, a target outside the
    AOI; the reason names the bound."""
    TOO_MANY = "too_many"
    """A per-robot cap is reached (target sightings)."""
    CONFLICT = "conflict"
    """A delta identity (robot, seq) already held with different content."""
    BUSY = "busy"
    """The node's ingress is full, or this robot already has an exchange in flight."""
    SUPERSEDED = "superseded"
    """A newer exchange of the same robot arrived before this one was served (a robot sends
    one at a time: it gave up on this one); the newer one is served."""
    INTERNAL = "internal"
    """A bug in the node; it logged it once and keeps serving."""


class WireError(ValueError):
    """A message that cannot be used: a :class:`Code` and a sentence."""

    def __init__(self, code: Code | str, reason: str) -> None:
        self.code = Code(code)
        self.reason = reason
        super().__init__(f"{self.code.value}: {reason}")


WIRE = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)
"""Every wire model's config: unknown keys and non-finite numbers refused, and strict types
(pydantic's strict mode: ``"yes"`` is no bool, ``"3"`` no int; an int is a float), so a
sender of the wrong type is answered ``invalid``, never taken at a guess."""


class Message(BaseModel):
    model_config = WIRE

    LATER_FIELDS: ClassVar[frozenset[str]] = frozenset()
    """Fields added after the message's first version, left off the wire (:func:`encode`)
    while they hold their default: a peer of an earlier version, whose model forbids
    unknown keys, reads the message as long as the sender has nothing new to say."""

    def wire_exclude(self) -> set[str]:
        return {f for f in self.LATER_FIELDS if getattr(self, f) in (None, [], {})}


class WireDelta(Message):
    """One robot delta with its identity: ``values`` added at flat ``cells``, deposited in the
    robot's steps ``first_step`` to ``last_step`` (inclusive: the steps since its previous
    delta), by which a node bounds what the delta may carry (eq. 19-20: ``deposit_k`` per
    step). The range is part of the delta's content (its digest)."""

    robot_id: Identifier
    seq: Seq
    first_step: RobotStep
    last_step: RobotStep
    cells: Annotated[list[Cell], Field(max_length=MAX_LIST)]
    values: Annotated[list[NonNegative], Field(max_length=MAX_LIST)]

    @model_validator(mode="after")
    def _consistent(self) -> WireDelta:
        if len(self.cells) != len(self.values):
            raise ValueError(f"{len(self.cells)} cells but {len(self.values)} values")
        if self.first_step > self.last_step:
            raise ValueError(f"steps {self.first_step} to {self.last_step}: the range goes "
                             f"backwards")
        return self

    @property
    def steps(self) -> int:
        """Steps the delta covers."""
        return self.last_step - self.first_step + 1

    def to_delta(self) -> Delta:
        cells = np.asarray(self.cells, dtype=np.int64)
        return Delta(cells, np.asarray(self.values, dtype=np.float64))

    @staticmethod
    def of(robot_id: str, seq: int, delta: Delta, first_step: int, last_step: int) -> WireDelta:
        return WireDelta.model_construct(
            robot_id=robot_id, seq=seq, first_step=first_step, last_step=last_step,
            cells=delta.cells.tolist(), values=delta.values.tolist()
        )


class Fix(Message):
    """The robot's position when it asks, local metres, and how old that fix is."""

    x_m: Finite
    y_m: Finite
    depth_m: NonNegative = 0.0
    accuracy_m: NonNegative = 0.0
    age_s: NonNegative


class TargetReport(Message):
    """A static target a robot detected (its estimate of the position)."""

    target_id: Identifier
    x_m: Finite
    y_m: Finite
    step: Step


class Sighting(TargetReport):
    """A target report with the robot that made it, as nodes store and replicate it."""

    robot_id: Identifier

    @property
    def key(self) -> str:
        return f"{self.robot_id}/{self.target_id}"


class ExchangeHead(Message):
    """The part of an exchange request a node checks (mission, identity, the proximity gate)
    before it decodes a single delta: the rest of the object is ignored here."""

    model_config = WIRE | ConfigDict(extra="ignore")

    kind: Literal["exchange"] = "exchange"
    mission: Identifier
    robot_id: Identifier
    exchange_id: Annotated[str, Field(min_length=1, max_length=128)]
    fix: Fix
    timeout_s: Annotated[float, Field(gt=0, le=MAX_CALLER_TIMEOUT_S)] | None = None
    """How long the robot waits for the reply, counted by the node from the query's receipt
    (no clocks compared): a query still queued after that is dropped, never executed late.
    Optional (a robot of an earlier version sends none: the node's ``ingress_deadline_s``)."""


class ExchangeRequest(ExchangeHead):
    model_config = WIRE
    LATER_FIELDS = frozenset({"t_back"})

    have: WireVersion = {}
    deltas: Annotated[list[WireDelta], Field(max_length=MAX_LIST)] = []
    targets: Annotated[list[TargetReport], Field(max_length=MAX_LIST)] = []
    t_back: Annotated[float, Field(gt=0, le=MAX_SEQ, allow_inf_nan=False)] | None = None
    """Swarm t_back missions only (``t_back = "swarm"``): the t_back the robot searched with
    in the cycle its deltas close, for the swarm's history (``pheromone.tback.evolve_swarm``).
    The node bounds it by the steps of the deltas it applies and measures the gain itself
    (:class:`SwarmReport`); a robot of an earlier version sends none."""

    @model_validator(mode="after")
    def _own_deltas(self) -> ExchangeRequest:
        for d in self.deltas:
            if d.robot_id != self.robot_id:
                raise ValueError(f"delta {d.robot_id}/{d.seq} is not robot {self.robot_id}'s")
        return self


class Download(Message):
    """What the robot lacks: the missing deltas, or the whole map (finite non-zero cells)."""

    mode: Literal["deltas", "full"]
    deltas: list[WireDelta] = []
    cells: list[Cell] = []
    values: list[NonNegative] = []

    def size(self) -> int:
        """Cells carried, the cost that decides between the two modes."""
        return sum(len(d.cells) for d in self.deltas) + len(self.cells)


class SwarmReport(Message):
    """One entry of the swarm's t_back history (swarm t_back, ``pheromone.tback.evolve_swarm``):
    the t_back robot ``robot_id`` searched with, and the gain the node that applied its delta
    ``seq`` (the newest of its exchange) measured: cells made new to that node's map per
    step the exchange's deltas cover (``pheromone.tback.swarm_gain``). Replicated with its
    delta, so each node holds it once."""

    robot_id: Identifier
    seq: Seq
    t_back: Annotated[float, Field(gt=0, le=MAX_SEQ, allow_inf_nan=False)]
    gain: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


class SwarmWindow(Message):
    """What a robot needs for swarm t_back at its exchange: the gain of its own report (None
    where the node holds none for its newest delta), and the node's last reports of the
    whole swarm, oldest first, its own last (``t_backs[i]`` with ``gains[i]``)."""

    gain: Annotated[float, Field(ge=0, le=1)] | None = None
    t_backs: list[float] = []
    gains: list[float] = []


class ExchangeReply(Message):
    LATER_FIELDS = frozenset({"swarm"})

    kind: Literal["exchange_reply"] = "exchange_reply"
    node_id: str
    exchange_id: str = ""
    outcome: Literal["ok", "refused", "error"]
    reason: str = ""
    code: str = ""
    acked: list[int] = []
    version: WireVersion = {}
    download: Download | None = None
    map_version: int = 0
    swarm: SwarmWindow | None = None
    """Only to a request that stated its ``t_back`` (an earlier robot's model refuses it)."""


class StatusRequest(Message):
    kind: Literal["status"] = "status"
    mission: Identifier
    include_map: bool = False


class TargetEntry(Message):
    """One target of a node's registry: reports of it merged across robots."""

    target_id: str
    x_m: float
    y_m: float
    reported_by: list[str]
    first_step: int


class StatusReply(Message):
    LATER_FIELDS = frozenset({"refused"})

    kind: Literal["status_reply"] = "status_reply"
    node_id: str
    mission: str
    outcome: Literal["ok", "error"] = "ok"
    reason: str = ""
    code: str = ""
    map_version: int = 0
    """Distinct deltas applied: equal versions mean equal maps on every node."""
    version: WireVersion = {}
    robots_seen: list[str] = []
    targets: list[TargetEntry] = []
    map_total: float = 0.0
    """Sum of the finite accessible cells (0 if that sum overflows: see ``nonfinite_cells``)."""
    nonfinite_cells: int = 0
    """Cells that are not finite, plus one if the sum overflowed (0, unless a bug or a
    corrupted store put such values there: admission bounds every deposit)."""
    exchanges: int = 0
    refusals: int = 0
    errors: int = 0
    conflicts: int = 0
    """Delta identities offered with a content other than the one held (broken senders)."""
    oversized: int = 0
    """Queries answered ``oversized`` by the ingress, unread (not in ``errors``)."""
    busy: int = 0
    """Queries answered ``busy`` by the ingress (queue full, or an exchange in flight)."""
    dropped: int = 0
    """Queries dropped unanswered because their caller had given up, and peers' samples
    dropped because the ingress was full."""
    superseded: int = 0
    """Exchanges answered ``superseded`` because a newer one of the same robot arrived while
    they still waited (a robot sends one at a time: it had given up on the older one)."""
    sync_asked: int = 0
    """Anti-entropy queries this node sent (one per peer per round or ``more`` follow-up)."""
    sync_answered: int = 0
    """Anti-entropy queries this node answered."""
    refused: dict[str, int] = {}
    """Refusals by identity (``node_server.refusals``): what its router's access-control list
    denied (an ACL subject id such as ``robot-r1``, or the credentials of a session in no
    policy, or ``tls-handshake``) and the node's own identity checks."""
    map: Download | None = None


class SyncRequest(Message):
    """Anti-entropy: a node says what it holds; each peer answers with what it lacks."""

    kind: Literal["sync"] = "sync"
    mission: Identifier
    node_id: Identifier
    version: WireVersion
    sightings: Annotated[list[Annotated[str, Field(max_length=130)]], Field(max_length=MAX_LIST)] = []
    """Keys (``robot/target``) of the sightings the node holds."""


class Replica(Message):
    """Deltas and sightings from another node: a push after an exchange, or a sync answer."""

    LATER_FIELDS = frozenset({"reports"})

    kind: Literal["replica"] = "replica"
    mission: Identifier
    node_id: Identifier
    deltas: list[WireDelta] = []
    sightings: list[Sighting] = []
    reports: Annotated[list[SwarmReport], Field(max_length=MAX_LIST)] = []
    """The swarm t_back reports of these deltas (each names one of ``deltas``); only a
    swarm-t_back mission has any, so a node of an earlier version still reads the others."""
    more: bool = False
    outcome: Literal["ok", "error"] = "ok"
    reason: str = ""
    code: str = ""


class Tick(Message):
    """The stepped clock: robots may take step ``step`` (one waypoint, one cell)."""

    kind: Literal["tick"] = "tick"
    step: Step


class StepDone(Message):
    """A robot finished tick ``step`` and waits for the next one the runner grants."""

    kind: Literal["step_done"] = "step_done"
    robot_id: Identifier
    step: Step
    no_exchange_before: Step | None = None
    """The robot will not exchange before this tick (a lower bound from its FSM,
    ``robot_agent.fsm.Brain.steps_to_report``; ``protocol.limits.MAX_SEQ``: never again), so the runner
    may grant the ticks up to it at once (docs/SPEC.md, simulation semantics). None: no bound,
    it may exchange at the next tick."""


class PayloadDetection(Message):
    """A target the vehicle's payload process detected, on ``keys.robot_detections``: its
    estimated position in the mission's local frame and when it saw it (UNIX time)."""

    kind: Literal["detection"] = "detection"
    target_id: Identifier
    x_m: Finite
    y_m: Finite
    time_unix_s: Annotated[float, Field(gt=0, allow_inf_nan=False)]


M = TypeVar("M", bound=Message)


def decode(raw: bytes, model: type[M], max_bytes: int = MAX_MESSAGE_BYTES) -> M:
    """Parse and validate one message; raise :class:`WireError` saying what is wrong."""
    if len(raw) > max_bytes:
        raise WireError(Code.OVERSIZED, f"{len(raw)} bytes, more than {max_bytes}")
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise validation_error(exc) from None
    except (ValueError, RecursionError) as exc:  # not UTF-8, nested too deep
        raise WireError(Code.MALFORMED, f"not JSON: {exc}"[:200]) from None


def validation_error(exc: ValidationError) -> WireError:
    """The :class:`WireError` of pydantic's first complaint, naming where it is."""
    err = exc.errors()[0]
    if err["type"] in ("json_invalid", "json_type"):
        return WireError(Code.MALFORMED, f"not JSON: {err['msg']}")
    where = ".".join(str(p) for p in err["loc"]) or "message"
    msg = err["msg"]
    if err["type"] == "too_long":
        return WireError(Code.OVERSIZED, f"{where}: {msg}")
    return WireError(Code.INVALID, f"{where}: {msg}"[:300])


def encode(message: Message) -> bytes:
    return message.model_dump_json(exclude=message.wire_exclude()).encode()
