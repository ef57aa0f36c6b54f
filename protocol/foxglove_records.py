"""Foxglove's well-known messages as records (JSON encoding), so a recording opens in Foxglove
with a map, and the records a georeferenced mission adds for its Map panel
(:func:`map_panel_records`). The pheronet records themselves are in :mod:`protocol.records`."""

from __future__ import annotations

import base64
import json
import math
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import BaseModel

from protocol import foxglove_schemas
from protocol.records import FixRecord, MissionRecord, Record, TargetRecord

if TYPE_CHECKING:
    from pheromone.grid import Grid
    from protocol.config import MissionConfig
    from protocol.geo import LocalFrame


# -- Foxglove well-known schemas (JSON encoding), so a file opens in Foxglove with a map -------
#
# Topics (who records what):
#   /node/<id>/map      foxglove.Grid of the network map P_net: the node server, after a change,
#                       at most every few seconds (and at close); swarm-review map --source node
#   /robot/<id>/map     foxglove.Grid of the robot's map P_i: the agent, after each report
#   /robot/<id>/location foxglove.LocationFix: written by the Recorder itself beside every
#                       FixRecord when the mission is georeferenced (origin or aoi_geojson)
#   /<proc>/<id>/chart  foxglove.GeoJSON, /node/<id>/location and /node/<id>/target_location
#                       foxglove.LocationFix: the Recorder's too (map_panel_records)
# The station (``swarm-station``) serves and records the same topics live, and its own:
#   /station/log        foxglove.Log: node and robot health lines
#   /station/scene      foxglove.SceneUpdate: nodes, vehicles and targets with their ids
#   /station/status     StationStatus (station.model): the status table
#   /station/chart      foxglove.GeoJSON: the mission's chart, every few seconds (georeferenced)
# The JSON Schemas of foxglove.* are derived from the ones foxglove-sdk ships
# (protocol.foxglove_schemas), never copied.


class FoxgloveRecord(Record):
    """A Foxglove well-known message: recorded under its schema name, with the JSON Schema
    derived from foxglove-sdk's."""

    mcap_schema_name: ClassVar[str]

    @classmethod
    def mcap_json_schema(cls) -> dict[str, Any]:
        return foxglove_schemas.json_schema(cls.mcap_schema_name)


class FoxgloveTime(Record):
    sec: int
    nsec: int

    @classmethod
    def from_ns(cls, t_ns: int) -> FoxgloveTime:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return cls(sec=sec, nsec=nsec)


class FoxgloveGrid(FoxgloveRecord):
    """``foxglove.Grid``: a pheromone map, ``FLOAT32`` cells, +inf written as NaN (transparent
    in Foxglove, and so the colour range fits the finite values)."""

    mcap_schema_name: ClassVar[str] = "foxglove.Grid"

    timestamp: FoxgloveTime
    frame_id: str
    pose: dict[str, dict[str, float]]
    column_count: int
    cell_size: dict[str, float]
    row_stride: int
    cell_stride: int
    fields: list[dict[str, Any]]
    data: str
    """Base64 of the cells, row-major along y (row j holds cells i = 0..m-1)."""


class FoxgloveLocationFix(FoxgloveRecord):
    """``foxglove.LocationFix``: a position in WGS84 for Foxglove's Map panel."""

    mcap_schema_name: ClassVar[str] = "foxglove.LocationFix"

    timestamp: FoxgloveTime
    frame_id: str
    latitude: float
    longitude: float
    altitude: float
    position_covariance: list[float]
    position_covariance_type: int
    metadata: list[dict[str, str]] = []
    """Key-value pairs the Map panel shows in the point's tooltip (what the point is)."""


class FoxgloveGeoJSON(FoxgloveRecord):
    """``foxglove.GeoJSON``: shapes for Foxglove's Map panel (a GeoJSON text in WGS84)."""

    mcap_schema_name: ClassVar[str] = "foxglove.GeoJSON"

    geojson: str


def map_grid(values: np.ndarray, grid: Grid, log_time_ns: int, frame_id: str = "map") -> FoxgloveGrid:
    """A pheromone map ``values[i, j]`` on ``grid`` as a ``foxglove.Grid`` message."""
    m, n = grid.shape
    cells = np.asarray(values, dtype=np.float32).reshape(m, n)
    cells = np.where(np.isfinite(cells), cells, np.float32(np.nan)).astype("<f4")
    return FoxgloveGrid(
        timestamp=FoxgloveTime.from_ns(log_time_ns),
        frame_id=frame_id,
        pose={
            "position": {"x": grid.origin_x_m, "y": grid.origin_y_m, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        },
        column_count=m,
        cell_size={"x": grid.cell_m, "y": grid.cell_m},
        row_stride=4 * m,
        cell_stride=4,
        fields=[{"name": "pheromone", "offset": 0, "type": 7}],  # 7 = FLOAT32
        data=base64.b64encode(np.ascontiguousarray(cells.T).tobytes()).decode("ascii"),
    )


def grid_values(message: FoxgloveGrid) -> np.ndarray:
    """The ``(m, n)`` float64 map of a :func:`map_grid` message; NaN cells come back as +inf."""
    raw = np.frombuffer(base64.b64decode(message.data), dtype="<f4")
    m = message.column_count
    cells = raw.reshape(-1, m).T.astype(np.float64)
    return np.where(np.isnan(cells), np.inf, cells)


def location_fix(frame: LocalFrame, fix: FixRecord, log_time_ns: int) -> FoxgloveLocationFix:
    """A :class:`FixRecord` (local metres) as a ``foxglove.LocationFix`` (WGS84)."""
    return position_fix(frame, "robot", fix.robot_id, fix.x_m, fix.y_m, log_time_ns,
                        depth_m=fix.depth_m, accuracy_m=fix.accuracy_m)


def position_fix(frame: LocalFrame, kind: str, ident: str, x_m: float, y_m: float,
                 log_time_ns: int, *, depth_m: float = 0.0, accuracy_m: float = 0.0
                 ) -> FoxgloveLocationFix:
    """Where robot, node or target ``ident`` (``kind``) is, local metres, as a
    ``foxglove.LocationFix`` in WGS84 (``frame_id`` and the tooltip name it)."""
    lon, lat = frame.to_wgs84(x_m, y_m)
    var = accuracy_m**2 if math.isfinite(accuracy_m) else 0.0
    return FoxgloveLocationFix(
        timestamp=FoxgloveTime.from_ns(log_time_ns),
        frame_id=ident,
        latitude=float(lat),
        longitude=float(lon),
        altitude=-depth_m,
        position_covariance=[var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var],
        position_covariance_type=2 if var > 0 else 0,  # DIAGONAL_KNOWN / UNKNOWN
        metadata=[{"key": kind, "value": ident}],
    )


def mission_chart(mission: MissionConfig) -> FoxgloveGeoJSON:
    """The mission's chart for the Map panel: the AOI (its islands as holes), each island,
    and the nodes, as a GeoJSON FeatureCollection in WGS84. ``mission`` is georeferenced."""
    frame = mission.frame
    assert frame is not None, "a chart needs a georeferenced mission"
    aoi = mission.aoi_polygon

    def ring(coords) -> list[list[float]]:
        xs, ys = np.asarray(coords, dtype=float).T[:2]
        lon, lat = frame.to_wgs84(xs, ys)
        return [[float(a), float(b)] for a, b in zip(lon, lat, strict=True)]

    def polygon(rings: list, name: str, style: dict) -> dict:
        return {"type": "Feature", "properties": {"name": name, "style": style},
                "geometry": {"type": "Polygon", "coordinates": rings}}

    holes = [ring(r.coords) for r in aoi.interiors]
    features = [polygon([ring(aoi.exterior.coords), *holes], f"AOI of mission {mission.mission}",
                        {"color": "#1f77b4", "weight": 2, "fillOpacity": 0.05})]
    features += [polygon([h], f"island {k + 1}", {"color": "#8c564b", "weight": 1,
                                                  "fillOpacity": 0.5})
                 for k, h in enumerate(holes)]
    for n in mission.nodes:
        (lon, lat), = ring([(n.x_m, n.y_m)])
        features.append({"type": "Feature", "properties": {"name": f"node {n.id}"},
                         "geometry": {"type": "Point", "coordinates": [lon, lat]}})
    return FoxgloveGeoJSON(geojson=json.dumps({"type": "FeatureCollection",
                                               "features": features}))


def map_panel_records(topic: str, message: BaseModel, mission: MissionConfig,
                      log_time_ns: int) -> list[tuple[str, BaseModel]]:
    """What Foxglove's Map panel shows beside a record of a georeferenced ``mission``, on
    the record's process's topics: a fix's position (``.../location``), a target's
    (``.../target_location``), and beside a process's :class:`MissionRecord` the mission's
    chart (``.../chart``) and, for a node, where it is (``.../location``)."""
    frame = mission.frame
    if frame is None:
        return []
    if isinstance(message, FixRecord):
        return [(_sibling(topic, "location"), location_fix(frame, message, log_time_ns))]
    if isinstance(message, TargetRecord):
        return [(_sibling(topic, "target_location"), position_fix(
            frame, "target", message.target_id, message.x_m, message.y_m, log_time_ns))]
    if isinstance(message, MissionRecord):
        out: list[tuple[str, BaseModel]] = [(_sibling(topic, "chart"), mission_chart(mission))]
        if message.process == "node":
            out += [(_sibling(topic, "location"), position_fix(
                frame, "node", n.id, n.x_m, n.y_m, log_time_ns))
                for n in mission.nodes if n.id == message.process_id]
        return out
    return []


def _sibling(topic: str, kind: str) -> str:
    """``/robot/r1/fix`` -> ``/robot/r1/<kind>``."""
    head, _, _ = topic.rpartition("/")
    return f"{head}/{kind}"


class FoxgloveLog(FoxgloveRecord):
    """``foxglove.Log``: one line of the station's health log (Foxglove's Log panel)."""

    mcap_schema_name: ClassVar[str] = "foxglove.Log"
    DEBUG: ClassVar[int] = 1
    INFO: ClassVar[int] = 2
    WARNING: ClassVar[int] = 3
    ERROR: ClassVar[int] = 4

    timestamp: FoxgloveTime
    level: int
    message: str
    name: str
    file: str = ""
    line: int = 0


class FoxgloveSceneUpdate(FoxgloveRecord):
    """``foxglove.SceneUpdate``: entities (``foxglove.SceneEntity`` as dicts) for the 3D panel."""

    mcap_schema_name: ClassVar[str] = "foxglove.SceneUpdate"

    deletions: list[dict[str, Any]] = []
    entities: list[dict[str, Any]]


# -- Live telemetry (keys.robot_telemetry / keys.node_telemetry, best effort) ---------------
