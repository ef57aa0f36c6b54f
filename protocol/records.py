"""What robot agents and node servers record to MCAP, one pydantic model per kind of record.

Topics are built by :func:`topic`; every process records under its own prefix
(``/robot/<id>/...`` or ``/node/<id>/...``) so that the files of a whole fleet merge onto one
timeline. ``swarm-review`` reads these models back; a change here is a change of log format.

What each process records (``kind`` is the last topic segment, as ``topic(process, id, kind)``)
and what ``swarm-review`` needs it for:

========================  ===================  =====================================================
topic                     model                used by review for
========================  ===================  =====================================================
/<proc>/<id>/mission      MissionRecord        FIRST message of every file (the Recorder repeats it
                                               in each rotated file): process, grid, nodes, runs
/robot/<id>/fix           FixRecord            tracks (map, export); the Recorder adds
/robot/<id>/location      foxglove.LocationFix   automatically when the mission is georeferenced
/<proc>/<id>/chart        foxglove.GeoJSON     (georeferenced) the AOI, islands, nodes: Map panel
/node/<id>/location       foxglove.LocationFix (georeferenced) where the node is: Map panel
/node/<id>/target_location foxglove.LocationFix (georeferenced) a registry's target: Map panel
/robot/<id>/waypoint      WaypointRecord       tracks; coverage if a robot records no deposits
/robot/<id>/decision      DecisionRecord       counted only (Foxglove, export of raw messages)
/robot/<id>/state         StateRecord          state changes per robot
/robot/<id>/deposit       DepositRecord        coverage, MSE, idleness over time; every map
/robot/<id>/t_back        TBackRecord          t_back evolution (one per report)
/robot/<id>/detection     DetectionRecord      targets: time of detection
/robot/<id>/alert         AlertRecord          what the agent could not handle (supervision)
/robot/<id>/exchange      ExchangeRecord       per robot exchanges, outcomes, bytes, latency_s; an
                                               ``ok`` one moves the robot's deposits into P_net
/robot/<id>/map           foxglove.Grid        (optional) the robot's map P_i after each report
/node/<id>/exchange       ExchangeRecord       per node exchanges (side="node")
/node/<id>/replication    ReplicationRecord    replication traffic per node
/node/<id>/map_version    MapVersionRecord     map version per node (coverage/mse: Foxglove plots)
/node/<id>/target         TargetRecord         targets: time of entry in a node's registry
/node/<id>/map            foxglove.Grid        ``map --source node``: P_net after a change, at most
                                               every few seconds (use :func:`map_grid`)
========================  ===================  =====================================================

Cells (``cell_i``, ``cell_j``) are indices of the mission grid (``MissionConfig.grid``,
border included), as ``pheromone.grid`` uses them. Log times are the process's clock in
nanoseconds since the Unix epoch (or the simulated clock of a simulated mission).
"""

from __future__ import annotations

import enum
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict

if TYPE_CHECKING:
    pass


class Record(BaseModel):
    # +inf (t_back = inf, a border cell) is written as the string "Infinity" and read back as
    # a float: JSON has no infinity, and pydantic's default (null) would not read back.
    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="strings")


class MissionRecord(Record):
    """First message of every file: who wrote it and the mission document it ran."""

    process: Literal["robot", "node", "station"]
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


class HoldKind(enum.StrEnum):
    """Why the agent holds (does not move the vehicle on), as every consumer reads it: the
    journal, the recording (``StateRecord.hold``), the telemetry and the station."""

    NO_FIX = "no_fix"
    """No position fix yet."""
    STALE_FIX = "stale_fix"
    """The latest fix is older than ``max_fix_age_s``."""
    LINK = "link"
    """The vehicle is not heard (heartbeat lost, its link's reader stopped)."""
    VEHICLE = "vehicle"
    """The vehicle cannot be commanded yet (fence not verified after a reboot, EKF without a
    position, a waypoint it did not take)."""
    DISARMED = "disarmed"
    """The vehicle is disarmed: an operator arms it."""
    OPERATOR = "operator"
    """The vehicle is not in the mode the agent commands in (an operator took it)."""
    FAILSAFE = "failsafe"
    """A failsafe of the vehicle (a fence breach, the GCS failsafe) chose its mode: an
    operator hands it back."""
    SUPERVISION = "supervision"
    """The agent held the vehicle after an alert: an operator hands it back."""

    @property
    def waits_for(self) -> str:
        """The person the agent waits for, "" if it waits for nothing but the vehicle."""
        return _WAITS_FOR.get(self, "")


_WAITS_FOR = {
    HoldKind.DISARMED: "an operator to arm the vehicle",
    HoldKind.OPERATOR: "an operator to select GUIDED",
    HoldKind.FAILSAFE: "an operator to hand the vehicle back after its failsafe",
    HoldKind.SUPERVISION: "an operator to hand the vehicle back",
}


class AlertKind(enum.StrEnum):
    """What an alert is about (``AlertRecord.kind``), for every consumer of alerts."""

    OFF_COURSE = "off_course"
    """Supervision: the vehicle did not get to its waypoint, even commanded again; held."""
    HOLD_FAILED = "hold_failed"
    """Supervision gave up, and holding the vehicle failed too."""
    VEHICLE_FAILSAFE = "vehicle_failsafe"
    """A failsafe of the vehicle (a fence breach, the GCS failsafe) took it over."""


class StateRecord(Record):
    robot_id: str
    step: int
    state_from: str
    state_to: str
    reason: str = ""
    hold: HoldKind | None = None
    """Set on a hold (``reason`` then starts with "holding: "): why, as a kind."""


class DepositRecord(Record):
    """A deposit (eq. 19-20) at a cell: ground truth for coverage in review."""

    robot_id: str
    step: int
    cell_i: int
    cell_j: int
    k: float


class TBackRecord(Record):
    """A t_back update at a report (eq. 31-33; or swarm t_back, ``pheromone.tback.evolve_swarm``,
    where ``p_back`` is the report's gain and the window is in the exchange's reply; or stale
    t_back, ``pheromone.tback.stale_t_back``, where ``p_back`` is the share of the AOI the
    robot's map shows free)."""

    robot_id: str
    report: int
    p_back: float
    k: int
    t_back: float
    scheme: Literal["dynamic", "swarm", "stale"] = "dynamic"
    t_back_used: float | None = None
    """The t_back the robot searched with before this update (swarm: the one it reported)."""


class DetectionRecord(Record):
    robot_id: str
    target_id: str
    x_m: float
    y_m: float
    step: int


class AlertRecord(Record):
    """Something the agent could not handle by itself (an operator must act), and why."""

    robot_id: str
    step: int
    kind: AlertKind
    reason: str


ExchangeEnd = Literal["acked", "refused", "error", "busy", "no_token", "no_probe_answer",
                      "no_reply", "route_died"]
"""Why a robot's exchange ended (``ExchangeRecord.ended``):

- ``acked``: the node applied it (outcome ``ok``);
- ``refused``, ``error``: the node's answer (its ``code`` is in the reply);
- ``busy``: the node answered ``busy`` to every try until the exchange's deadline;
- ``no_token``: the node's liveliness token was not seen within the route wait (no route:
  nothing was sent);
- ``no_probe_answer``: the token was seen but no status probe was answered within the route
  wait (a token held over a dead link, or a node too loaded to answer): nothing was sent;
- ``no_reply``: the exchange was sent and its timeout passed without a reply;
- ``route_died``: the exchange was sent and Zenoh ended it before its timeout without a reply,
  the connection it was pending on having closed (the route died in flight)."""


class ExchangeRecord(Record):
    """One exchange as it went over the wire, recorded by both sides.

    ``request`` and ``reply`` are the wire messages decoded losslessly (the JSON the two
    processes exchanged); ``outcome`` is ``ok``, ``refused`` (e.g. outside the proximity gate),
    ``error`` (bad input) or ``timeout`` (agent side only, no reply).

    The robot side also says how the link behaved (None or 0 in the node's records and in
    logs written before these fields): ``ended`` (:data:`ExchangeEnd`); ``route_wait_s``, the
    time spent waiting for a route to the node over all tries of the exchange, of it
    ``token_wait_s`` until the node's token was first seen (None: never, within the wait)
    and ``probes`` status probes; ``in_flight_s``, how long the last query sent was out
    (None: none sent); ``busy_replies``, the node's ``busy`` answers before the last.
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
    ended: ExchangeEnd | None = None
    route_wait_s: float | None = None
    token_wait_s: float | None = None
    probes: int = 0
    in_flight_s: float | None = None
    busy_replies: int = 0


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
    coverage: float | None = None
    """Optional: ``pheromone.metrics.coverage(P_net > 0, accessible)``, for Foxglove plots."""
    mse: float | None = None
    """Optional: ``pheromone.metrics.density_mse(P_net, accessible)`` (Section 6.2)."""


class TargetRecord(Record):
    """A target entering or updating the node's registry."""

    node_id: str
    target_id: str
    x_m: float
    y_m: float
    reported_by: list[str]
    first_detected_step: int | None = None


def topic(process: Literal["robot", "node", "station"], process_id: str, kind: str) -> str:
    """``/robot/r1/exchange``, ``/node/n3/map_version`` ..."""
    return f"/{process}/{process_id}/{kind}"


class RobotTelemetry(Record):
    """What a robot tells the shore station, at most every ``telemetry_period_s`` (a USV over
    the node radio) or only right after an exchange (an AUV, heard only near a node).
    Built from the robot's own records (``robot_agent.telemetry``)."""

    robot_id: str
    time_unix_s: float
    step: int = 0
    state: str = ""
    holding: str = ""
    """Why the agent holds ("stale fix ...", "vehicle not commandable: ..."), "" if moving."""
    hold: HoldKind | None = None
    """The kind of the hold, None if moving."""
    waiting_for: str = ""
    """Whom the agent waits for (``HoldKind.waits_for``), "" if for no one."""
    x_m: float | None = None
    y_m: float | None = None
    depth_m: float | None = None
    fix_age_s: float | None = None
    fix_trusted: bool = False
    t_back: float | None = None
    exchanges: int = 0
    last_exchange_node: str = ""
    last_exchange_outcome: str = ""
    last_exchange_reason: str = ""
    last_exchange_unix_s: float | None = None
    refusals_in_row: int = 0
    """Exchanges refused (gate, bad input) since the last ``ok``."""
    last_ok_unix_s: float | None = None
    """When the last ``ok`` exchange was (the robot's clock)."""
    last_ok_step: int | None = None
    """The step of the last ``ok`` exchange."""
    deposits: int = 0
    detections: int = 0
    alerts: list[AlertRecord] = []
    """The agent's alerts since the last telemetry, each with its kind."""
    recording_ok: bool = True
    """The robot's MCAP file takes its records (False: disk full or failing)."""
    recording_dropped: int = 0


class RobotSeen(Record):
    """A robot's last exchange at a node: where and when it was seen there."""

    robot_id: str
    x_m: float
    y_m: float
    unix_s: float
    outcome: str


class NodeTelemetry(Record):
    """A node's live health, every ``telemetry_period_s`` (``node_server.telemetry``)."""

    node_id: str
    time_unix_s: float
    map_version: int = 0
    deltas_applied: int = 0
    robots_seen: list[str] = []
    targets: int = 0
    exchanges: int = 0
    refusals: int = 0
    replicas_sent: int = 0
    replicas_received: int = 0
    last_replica_unix_s: float | None = None
    last_seen: list[RobotSeen] = []
    recording_ok: bool = True
    """The node's MCAP file takes its records (False: disk full or failing)."""
    recording_dropped: int = 0
    refused: dict[str, int] = {}
    """Refusals by identity, as in the node's status (``protocol.messages.StatusReply``)."""


class StatusRow(Record):
    """One node or robot in the station's status table (Foxglove's Table panel)."""

    kind: Literal["node", "robot"]
    id: str
    status: Literal["ok", "warn", "down", "unknown"]
    problems: str = ""
    """What is wrong, "; "-separated ("overdue 310 s > 2 x t_back", "node down" ...)."""
    map_version: int | None = None
    lag: int | None = None
    """Nodes: deltas behind the most advanced node that is up."""
    last_exchange_s_ago: float | None = None
    seen: str = ""
    """Robots: "live", or where and how long ago it was last seen at a node."""
    x_m: float | None = None
    y_m: float | None = None


class StationStatus(Record):
    """The station's status table (``/station/status``): every node, then every robot."""

    rows: list[StatusRow]
    nodes_up: int
    robots_ok: int
    coverage: float | None = None
    map_version: int | None = None
