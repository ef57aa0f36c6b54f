"""What robot agents and node servers record to MCAP, one pydantic model per kind of record.

Topics are built by :func:`topic`; every process records under its own prefix
(``/robot/<id>/...`` or ``/node/<id>/...``) so that the files of a whole fleet merge onto one
timeline. ``swarm-review`` reads these models back; a change here is a change of log format.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict


class Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MissionRecord(Record):
    """First message of every file: who wrote it and the mission document it ran."""

    process: Literal["robot", "node"]
    process_id: str
    mission: str
    mission_config: dict[str, Any]
    started_unix_s: float


class FixRecord(Record):
    """A position fix the agent received (and whether it trusted it)."""

    robot_id: str
    x_m: float
    y_m: float
    depth_m: float
    accuracy_m: float
    age_s: float
    source: str
    trusted: bool


class WaypointRecord(Record):
    """A waypoint the agent commanded: a cell centre, with the FSM state and step it served."""

    robot_id: str
    step: int
    state: Literal["search", "visit", "report"]
    cell_i: int
    cell_j: int
    x_m: float
    y_m: float


class DecisionRecord(Record):
    """One law decision: the 3x3 ``P_local`` (and ``P_global`` for f_global) and the choice."""

    robot_id: str
    step: int
    law: str
    cell_i: int
    cell_j: int
    p_local: list[float | None]
    """Row-major 3x3; None stands for +inf (JSON has no infinity)."""
    p_global: list[float | None] | None = None
    chosen: int
    """Index 0..8 into the 3x3 block, offset (chosen // 3 - 1, chosen % 3 - 1)."""


class StateRecord(Record):
    robot_id: str
    step: int
    state_from: str
    state_to: str
    reason: str = ""


class DepositRecord(Record):
    """A deposit (eq. 19-20) at a cell: ground truth for coverage in review."""

    robot_id: str
    step: int
    cell_i: int
    cell_j: int
    k: float


class TBackRecord(Record):
    """A t_back update at a report (eq. 31-33)."""

    robot_id: str
    report: int
    p_back: float
    k: int
    t_back: float


class DetectionRecord(Record):
    robot_id: str
    target_id: str
    x_m: float
    y_m: float
    step: int


class ExchangeRecord(Record):
    """One exchange as it went over the wire, recorded by both sides.

    ``request`` and ``reply`` are the wire messages decoded losslessly (the JSON the two
    processes exchanged); ``outcome`` is ``ok``, ``refused`` (e.g. outside the proximity gate),
    ``error`` (bad input) or ``timeout`` (agent side only, no reply).
    """

    side: Literal["robot", "node"]
    robot_id: str
    node_id: str
    exchange_id: str
    outcome: Literal["ok", "refused", "error", "timeout"]
    reason: str = ""
    request: dict[str, Any]
    reply: dict[str, Any] | None
    bytes_up: int
    bytes_down: int
    latency_s: float | None = None
    map_version: int | None = None


class ReplicationRecord(Record):
    """Deltas sent to or received from another node server."""

    node_id: str
    peer_id: str
    direction: Literal["sent", "received"]
    delta_ids: list[str]
    bytes: int


class MapVersionRecord(Record):
    """The node's network map after a change: version, deltas applied, robots seen."""

    node_id: str
    version: int
    deltas_applied: int
    robots_seen: list[str]
    targets: int


class TargetRecord(Record):
    """A target entering or updating the node's registry."""

    node_id: str
    target_id: str
    x_m: float
    y_m: float
    reported_by: list[str]
    first_detected_step: int | None = None


def topic(process: Literal["robot", "node"], process_id: str, kind: str) -> str:
    """``/robot/r1/exchange``, ``/node/n3/map_version`` ..."""
    return f"/{process}/{process_id}/{kind}"
