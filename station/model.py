"""The station's picture of a mission: pure state and health rules, no I/O.

Every input (a liveliness change, a telemetry message, a node's status reply or map, the
passing of time) goes in through one method, which returns what to show as ``(topic,
message)`` pairs; the shell (``station.server``) records them to the station's MCAP file and
serves them over the Foxglove WebSocket. Times are passed in: ``now_s`` is the station's wall
clock (Unix seconds), which telemetry times are compared with.

Topics: those of the recordings wherever they exist (``/node/<id>/map_version``,
``/node/<id>/target``, ``/robot/<id>/location``), so one Foxglove layout serves live and
post-trial; the station's own under ``/station/`` (``map``, ``map_version``, ``scene``,
``log``, ``status``, and a georeferenced mission's ``chart``).

A georeferenced mission (an origin, or an AOI in WGS84) is also shown on Foxglove's Map panel
as its recordings show it (``protocol.foxglove_records.map_panel_records``): robots, nodes and targets
as ``foxglove.LocationFix``, the AOI, its islands and the nodes as ``foxglove.GeoJSON``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel

from pheromone.metrics import coverage, density_mse
from protocol.config import MissionConfig
from protocol.foxglove_records import (
    FoxgloveGeoJSON,
    FoxgloveGrid,
    FoxgloveLocationFix,
    FoxgloveLog,
    FoxgloveSceneUpdate,
    FoxgloveTime,
    map_grid,
    map_panel_records,
    mission_chart,
    position_fix,
)
from protocol.messages import StatusReply, TargetEntry
from protocol.records import (
    FixRecord,
    HoldKind,
    MapVersionRecord,
    NodeTelemetry,
    RobotSeen,
    RobotTelemetry,
    StationStatus,
    StatusRow,
    TargetRecord,
    topic,
)

Out = list[tuple[str, BaseModel]]

MAP_TOPIC = "/station/map"
MAP_VERSION_TOPIC = "/station/map_version"
SCENE_TOPIC = "/station/scene"
LOG_TOPIC = "/station/log"
STATUS_TOPIC = "/station/status"
CHART_TOPIC = "/station/chart"
CHART_PERIOD_S = 2.0
"""The chart and the nodes' positions never change, but a client that connects later sees
only what is sent from then on (Foxglove's WebSocket protocol has no latched topics)."""


def fixed_channels(mission: MissionConfig) -> list[tuple[str, type[BaseModel]]]:
    """The topics known before anything happens: advertised at start, so that a client that
    is connected sees their first message too (a channel advertised with its first message
    loses that message to every client, which subscribes only once it is advertised)."""
    out: list[tuple[str, type[BaseModel]]] = [
        (MAP_TOPIC, FoxgloveGrid), (MAP_VERSION_TOPIC, MapVersionRecord),
        (SCENE_TOPIC, FoxgloveSceneUpdate), (LOG_TOPIC, FoxgloveLog),
        (STATUS_TOPIC, StationStatus)]
    for n in mission.nodes:
        out += [(topic("node", n.id, "map_version"), MapVersionRecord),
                (topic("node", n.id, "target"), TargetRecord)]
    if mission.frame is not None:
        out.append((CHART_TOPIC, FoxgloveGeoJSON))
        for n in mission.nodes:
            out += [(topic("node", n.id, "location"), FoxgloveLocationFix),
                    (topic("node", n.id, "target_location"), FoxgloveLocationFix)]
    return out


def robot_channels(mission: MissionConfig, robot_id: str) -> list[tuple[str, type[BaseModel]]]:
    """A robot's position topics, advertised once its token appears, before its telemetry can
    (for the reason of :func:`fixed_channels`: its first positions are often all a short
    stepped mission shows of it)."""
    out: list[tuple[str, type[BaseModel]]] = [(topic("robot", robot_id, "fix"), FixRecord)]
    if mission.frame is not None:
        out.append((topic("robot", robot_id, "location"), FoxgloveLocationFix))
    return out


@dataclass(frozen=True)
class HealthRules:
    """When the station calls a node or robot unwell (all in seconds unless named)."""

    node_silent_s: float = 5.0
    """A node whose token is held but that said nothing (telemetry, status) for this long."""
    lag_grace_s: float = 10.0
    """A node behind the most advanced one for longer than this is lagging."""
    overdue_factor: float = 2.0
    """A robot is overdue when its last ``ok`` exchange is older than this x its t_back."""
    refusals: int = 3
    """This many refused exchanges in a row is an alert (gate, bad input)."""
    stale_fix_s: float = 5.0
    """A fix older than this is stale (the agent's ``max_fix_age_s`` default)."""
    default_step_s: float = 1.0
    """Seconds per step until a robot's own telemetry shows its pace."""
    live_s: float = 5.0
    """A robot heard within this long is live (a USV over the radio); else last-seen."""


@dataclass
class NodeView:
    node_id: str
    x_m: float
    y_m: float
    alive: bool = False
    heard_s: float | None = None
    map_version: int = 0
    behind_since_s: float | None = None
    lag: int = 0
    telemetry: NodeTelemetry | None = None
    problems: list[str] = field(default_factory=list)


@dataclass
class RobotView:
    robot_id: str
    alive: bool = False
    telemetry: RobotTelemetry | None = None
    heard_s: float | None = None
    seen: RobotSeen | None = None
    seen_at: str = ""
    step_s: float | None = None
    """Seconds per step, from the robot's own telemetry (the pace of its clock)."""
    first_heard_s: float | None = None
    problems: list[str] = field(default_factory=list)

    def position(self) -> tuple[float, float, bool] | None:
        """(x, y, live): the robot's live fix, or where it was last seen at a node."""
        t, s = self.telemetry, self.seen
        live = (t.x_m, t.y_m, t.time_unix_s) if t and t.x_m is not None and t.y_m is not None else None
        if live is not None and (s is None or live[2] >= s.unix_s):
            return live[0], live[1], True
        if s is not None:
            return s.x_m, s.y_m, False
        return None


class Picture:
    """What the station knows of one mission, and what it shows of it."""

    def __init__(self, mission: MissionConfig, rules: HealthRules | None = None) -> None:
        self.mission = mission
        self.rules = rules or HealthRules()
        self.grid = mission.grid
        self.frame = mission.frame
        self.nodes = {n.id: NodeView(n.id, n.x_m, n.y_m) for n in mission.nodes}
        self.robots: dict[str, RobotView] = {}
        self.targets: dict[str, TargetEntry] = {}
        self.map_version = -1
        self.coverage: float | None = None
        self._node_versions: dict[str, int] = {}
        self._chart = mission_chart(mission) if self.frame is not None else None
        self._chart_due_s = -math.inf

    # -- inputs ----------------------------------------------------------------------------

    def node_alive(self, node_id: str, alive: bool, now_s: float) -> Out:
        node = self.nodes.get(node_id)
        if node is None:
            node = self.nodes[node_id] = NodeView(node_id, math.nan, math.nan)
        node.alive = alive
        if alive:
            node.heard_s = now_s
        return self._node_health(node, now_s)

    def robot_alive(self, robot_id: str, alive: bool, now_s: float) -> Out:
        self._robot(robot_id).alive = alive
        return []

    def node_telemetry(self, msg: NodeTelemetry, now_s: float) -> Out:
        node = self.nodes.get(msg.node_id)
        if node is None:
            return []
        node.telemetry, node.heard_s = msg, now_s
        out = self._node_version(node, msg.map_version, msg.deltas_applied, msg.robots_seen,
                                 msg.targets, now_s)
        for seen in msg.last_seen:
            robot = self._robot(seen.robot_id)
            if robot.seen is None or seen.unix_s > robot.seen.unix_s:
                robot.seen, robot.seen_at = seen, msg.node_id
                live = robot.telemetry is not None and robot.telemetry.x_m is not None
                if not live or (robot.telemetry and robot.telemetry.time_unix_s < seen.unix_s):
                    out += self._location(robot.robot_id, seen.x_m, seen.y_m, seen.unix_s,
                                          source=f"seen at {msg.node_id}")
        return out

    def robot_telemetry(self, msg: RobotTelemetry, now_s: float) -> Out:
        robot = self._robot(msg.robot_id)
        before = robot.telemetry
        if before is not None and msg.time_unix_s <= before.time_unix_s:
            return []  # late or repeated: the newest one already told us more
        if before is not None and msg.step > before.step:
            pace = (msg.time_unix_s - before.time_unix_s) / (msg.step - before.step)
            robot.step_s = pace if robot.step_s is None else 0.8 * robot.step_s + 0.2 * pace
        robot.telemetry, robot.heard_s = msg, now_s
        if robot.first_heard_s is None:
            robot.first_heard_s = now_s
        out: Out = []
        for alert in msg.alerts:
            out.append(self._log(now_s, FoxgloveLog.WARNING,
                                 f"robot {msg.robot_id}: ALERT ({alert.kind}): {alert.reason}"))
        if msg.x_m is not None and msg.y_m is not None:
            out += self._location(msg.robot_id, msg.x_m, msg.y_m, msg.time_unix_s,
                                  depth_m=msg.depth_m or 0.0)
        return out

    def node_status(self, reply: StatusReply, now_s: float) -> Out:
        node = self.nodes.get(reply.node_id)
        if node is None or reply.outcome != "ok":
            return []
        node.heard_s = now_s
        out = self._node_version(node, reply.map_version, reply.map_version,
                                 reply.robots_seen, len(reply.targets), now_s)
        for t in reply.targets:
            known = self.targets.get(t.target_id)
            new_reporters = set(t.reported_by) - set(known.reported_by if known else [])
            if not new_reporters:
                continue  # nodes' registries converge at their own pace: news only
            if known is not None:
                t = t.model_copy(update={"reported_by": sorted({*known.reported_by,
                                                                *t.reported_by})})
            self.targets[t.target_id] = t
            record = TargetRecord(
                node_id=reply.node_id, target_id=t.target_id, x_m=t.x_m, y_m=t.y_m,
                reported_by=t.reported_by, first_detected_step=t.first_step)
            where = topic("node", reply.node_id, "target")
            out += [(where, record),
                    *map_panel_records(where, record, self.mission, int(now_s * 1e9))]
            if known is None:
                text = (f"target {t.target_id} found at ({t.x_m:.0f}, {t.y_m:.0f}) m by "
                        f"{', '.join(t.reported_by)} (first at step {t.first_step}), in "
                        f"{reply.node_id}'s registry")
            else:
                text = f"target {t.target_id} also reported by {', '.join(sorted(new_reporters))}"
            out.append(self._log(now_s, FoxgloveLog.INFO, text))
        return out

    def node_map(self, node_id: str, version: int, values: np.ndarray, now_s: float) -> Out:
        """The network map as node ``node_id`` holds it at ``version`` (deltas applied)."""
        if version <= self.map_version:
            return []
        self.map_version = version
        acc = self.grid.accessible
        self.coverage = coverage(values > 0, acc)
        mse = density_mse(values, acc)
        t_ns = int(now_s * 1e9)
        node = self.nodes.get(node_id)
        return [
            (MAP_TOPIC, map_grid(values, self.grid, t_ns)),
            (MAP_VERSION_TOPIC, MapVersionRecord(
                node_id=node_id, version=version, deltas_applied=version,
                robots_seen=node.telemetry.robots_seen if node and node.telemetry else [],
                targets=len(self.targets), coverage=self.coverage,
                mse=None if math.isnan(mse) else mse)),
        ]

    def tick(self, now_s: float) -> Out:
        """Health of every node and robot (log lines where it changed), the scene and the
        status table."""
        out: Out = []
        for node in self.nodes.values():
            out += self._node_health(node, now_s)
        for robot in self.robots.values():
            out += self._robot_health(robot, now_s)
        out.append((SCENE_TOPIC, self._scene(now_s)))
        out.append((STATUS_TOPIC, self._status(now_s)))
        if self._chart is not None and now_s >= self._chart_due_s:
            out += self._chart_and_nodes(now_s)
            self._chart_due_s = now_s + CHART_PERIOD_S
        return out

    def _chart_and_nodes(self, now_s: float) -> Out:
        """The mission's chart and where its nodes are, for the Map panel."""
        assert self._chart is not None and self.frame is not None
        t_ns = int(now_s * 1e9)
        return [(CHART_TOPIC, self._chart), *(
            (topic("node", n.id, "location"),
             position_fix(self.frame, "node", n.id, n.x_m, n.y_m, t_ns))
            for n in self.mission.nodes)]

    # -- health ----------------------------------------------------------------------------

    def _node_version(self, node: NodeView, version: int, deltas: int, robots: list[str],
                      targets: int, now_s: float) -> Out:
        node.map_version = max(node.map_version, version) if node.alive else version
        if self._node_versions.get(node.node_id) == version:
            return []
        self._node_versions[node.node_id] = version
        return [(topic("node", node.node_id, "map_version"), MapVersionRecord(
            node_id=node.node_id, version=version, deltas_applied=deltas, robots_seen=robots,
            targets=targets))]

    def _node_health(self, node: NodeView, now_s: float) -> Out:
        r = self.rules
        problems: list[str] = []
        up = [n.map_version for n in self.nodes.values() if n.alive]
        node.lag = max(up) - node.map_version if up and node.alive else 0
        if not node.alive:
            if node.heard_s is not None:  # never seen: unknown, not down (status table)
                problems.append("down")
        elif node.heard_s is None or now_s - node.heard_s > r.node_silent_s:
            problems.append(f"silent for {now_s - (node.heard_s or now_s):.0f} s")
        if node.alive and node.telemetry is not None and not node.telemetry.recording_ok:
            problems.append(f"recording failing ({node.telemetry.recording_dropped} records "
                            "dropped)")
        if node.lag > 0:
            node.behind_since_s = node.behind_since_s or now_s
            if now_s - node.behind_since_s > r.lag_grace_s:
                problems.append(f"lagging {node.lag} deltas for "
                                f"{now_s - node.behind_since_s:.0f} s")
        else:
            node.behind_since_s = None
        return self._changed(f"node {node.node_id}", node.problems, problems, now_s,
                             lambda: f"up, map version {node.map_version}")

    def _robot_health(self, robot: RobotView, now_s: float) -> Out:
        r, t = self.rules, robot.telemetry
        problems: list[str] = []
        if t is not None:
            t_back = t.t_back if t.t_back is not None else self._initial_t_back()
            limit = r.overdue_factor * t_back
            live = robot.heard_s is not None and now_s - robot.heard_s <= r.live_s
            if live:  # steps: a robot that holds (mission over, no fix) is not overdue
                steps = t.step - (t.last_ok_step or 0)
                if steps > limit:
                    problems.append(f"overdue: {steps} steps since its last exchange "
                                    f"(> {r.overdue_factor:g} x t_back = {limit:.0f})")
            else:  # heard only at nodes (an AUV): its own pace in seconds per step
                since = t.last_ok_unix_s or robot.first_heard_s or now_s
                limit_s = limit * (robot.step_s or r.default_step_s)
                if math.isfinite(limit_s) and now_s - since > limit_s:
                    problems.append(f"overdue: no exchange for {now_s - since:.0f} s "
                                    f"(> {r.overdue_factor:g} x t_back = {limit_s:.0f} s)")
            if t.refusals_in_row >= r.refusals:
                problems.append(f"{t.refusals_in_row} exchanges refused in a row "
                                f"({t.last_exchange_reason or t.last_exchange_outcome})")
            if (t.fix_age_s is not None and t.fix_age_s > r.stale_fix_s) or \
                    t.hold is HoldKind.STALE_FIX:
                problems.append(f"stale fix ({t.holding or f'{t.fix_age_s:.0f} s old'})")
            elif t.hold is not None and t.hold is not HoldKind.NO_FIX:
                problems.append(f"{t.hold} hold: {t.holding}"
                                + (f"; waiting for {t.waiting_for}" if t.waiting_for else ""))
            if not t.recording_ok:
                problems.append(f"recording failing ({t.recording_dropped} records dropped)")
        return self._changed(f"robot {robot.robot_id}", robot.problems, problems, now_s,
                             lambda: "ok again")

    def _changed(self, who: str, old: list[str], new: list[str], now_s: float,
                 ok_text) -> Out:
        def key(p: str) -> str:  # the kind of problem, not its growing numbers
            return p.split(":")[0].split(" ")[0]

        if [key(p) for p in old] == [key(p) for p in new]:
            old[:] = new
            return []
        out: Out = []
        for p in new:
            if key(p) not in {key(o) for o in old}:
                level = FoxgloveLog.ERROR if p == "down" else FoxgloveLog.WARNING
                out.append(self._log(now_s, level, f"{who}: {p}"))
        if not new and old:
            out.append(self._log(now_s, FoxgloveLog.INFO, f"{who}: {ok_text()}"))
        old[:] = new
        return out

    def _initial_t_back(self) -> float:
        t = self.mission.t_back
        return float(t) if not isinstance(t, str) else float(self.mission.t_back0)

    # -- outputs ---------------------------------------------------------------------------

    def _robot(self, robot_id: str) -> RobotView:
        if robot_id not in self.robots:
            self.robots[robot_id] = RobotView(robot_id)
        return self.robots[robot_id]

    def _location(self, robot_id: str, x_m: float, y_m: float, unix_s: float,
                  depth_m: float = 0.0, source: str = "live") -> Out:
        """The robot's position as the recordings have it: a FixRecord (``source`` "live",
        or "seen at <node>") and, in a georeferenced mission, a foxglove.LocationFix."""
        fix = FixRecord(robot_id=robot_id, x_m=x_m, y_m=y_m, depth_m=depth_m, accuracy_m=0.0,
                        age_s=0.0, source=source, trusted=True)
        where = topic("robot", robot_id, "fix")
        return [(where, fix), *map_panel_records(where, fix, self.mission, int(unix_s * 1e9))]

    def _log(self, now_s: float, level: int, message: str) -> tuple[str, BaseModel]:
        return LOG_TOPIC, FoxgloveLog(timestamp=FoxgloveTime.from_ns(int(now_s * 1e9)),
                                      level=level, message=message, name="swarm-station")

    def _scene(self, now_s: float) -> FoxgloveSceneUpdate:
        stamp = FoxgloveTime.from_ns(int(now_s * 1e9)).model_dump()
        size = max(self.grid.cell_m, 1.0)
        entities = []
        for n in self.nodes.values():
            if math.isnan(n.x_m):
                continue
            colour = _GREEN if n.alive and not n.problems else _AMBER if n.alive else _RED
            entities.append(_entity(stamp, f"node/{n.node_id}", n.x_m, n.y_m, "cubes", size,
                                    colour, n.node_id))
        for r in self.robots.values():
            pos = r.position()
            if pos is None:
                continue
            colour = (_BLUE if pos[2] else _GREY) if not r.problems else _AMBER
            label = r.robot_id if pos[2] else f"{r.robot_id} (at {r.seen_at})"
            entities.append(_entity(stamp, f"robot/{r.robot_id}", pos[0], pos[1], "spheres",
                                    size * 0.8, colour, label))
        for t in self.targets.values():
            entities.append(_entity(stamp, f"target/{t.target_id}", t.x_m, t.y_m, "cylinders",
                                    size * 0.6, _ORANGE,
                                    f"{t.target_id} by {','.join(t.reported_by)}"))
        return FoxgloveSceneUpdate(entities=entities)

    def _status(self, now_s: float) -> StationStatus:
        rows = []
        for n in self.nodes.values():
            rows.append(StatusRow(
                kind="node", id=n.node_id,
                status=("unknown" if n.heard_s is None else "down" if not n.alive
                    else "warn" if n.problems else "ok"),
                problems="; ".join(n.problems), map_version=n.map_version, lag=n.lag,
                x_m=None if math.isnan(n.x_m) else n.x_m, y_m=None if math.isnan(n.y_m) else n.y_m))
        for r in sorted(self.robots.values(), key=lambda r: r.robot_id):
            t, pos = r.telemetry, r.position()
            last = t.last_exchange_unix_s if t else (r.seen.unix_s if r.seen else None)
            seen = ("live" if pos and pos[2] else
                    f"at {r.seen_at} {now_s - r.seen.unix_s:.0f} s ago" if r.seen else "")
            rows.append(StatusRow(
                kind="robot", id=r.robot_id,
                status="warn" if r.problems else "ok" if t or r.seen else "unknown",
                problems="; ".join(r.problems),
                last_exchange_s_ago=None if last is None else round(now_s - last, 1), seen=seen,
                x_m=pos[0] if pos else None, y_m=pos[1] if pos else None))
        return StationStatus(
            rows=rows, nodes_up=sum(n.alive for n in self.nodes.values()),
            robots_ok=sum(not r.problems for r in self.robots.values()),
            coverage=self.coverage, map_version=self.map_version if self.map_version >= 0 else None)


_GREEN = {"r": 0.1, "g": 0.7, "b": 0.2, "a": 1.0}
_RED = {"r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0}
_AMBER = {"r": 1.0, "g": 0.6, "b": 0.0, "a": 1.0}
_BLUE = {"r": 0.1, "g": 0.4, "b": 0.9, "a": 1.0}
_GREY = {"r": 0.5, "g": 0.5, "b": 0.5, "a": 0.8}
_ORANGE = {"r": 1.0, "g": 0.4, "b": 0.0, "a": 1.0}


def _entity(stamp: dict, entity_id: str, x_m: float, y_m: float, shape: str, size_m: float,
            colour: dict, label: str) -> dict:
    """A ``foxglove.SceneEntity`` in the grid's frame ("map"): a shape and its label."""
    pose = {"position": {"x": x_m, "y": y_m, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    above = {"position": {"x": x_m, "y": y_m, "z": size_m * 1.5},
             "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    dims = {"x": size_m, "y": size_m, "z": size_m}
    shape_msg: dict = {"pose": pose, "size": dims, "color": colour}
    if shape == "cylinders":
        shape_msg.update(bottom_scale=1.0, top_scale=1.0)
    return {
        "timestamp": stamp, "frame_id": "map", "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
        "metadata": [{"key": "id", "value": entity_id}],
        shape: [shape_msg],
        "texts": [{"pose": above, "billboard": True, "font_size": 14.0,
                   "scale_invariant": True, "color": colour, "text": label}],
    }
