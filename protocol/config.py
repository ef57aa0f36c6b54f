"""The mission every process of a swarm shares: AOI, grid, nodes, law and t_back.

A frozen pydantic model that forbids unknown keys; loaded from TOML or JSON. The AOI is a
polygon in local metres (east, north), or GeoJSON in WGS84 projected into the local frame
about ``origin`` (default: the AOI's centroid).
"""

from __future__ import annotations

import json
import math
import tomllib
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import shapely
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from shapely.errors import GEOSException
from shapely.geometry import Point, Polygon, shape
from shapely.geometry.base import BaseGeometry

from pheromone.errors import InvalidGrid
from pheromone.grid import Grid, grid_from_polygon
from pheromone.laws import LAWS, VIEW_SECTOR
from pheromone.readings import reading
from pheromone.tback import AdaptiveKind, TBackParams
from pheromone.waterpaths import WaterPaths, water_paths
from protocol.errors import ConfigError as ConfigError  # raised here; re-exported
from protocol.geo import LocalFrame
from protocol.limits import Limits

Identifier = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]


def _known_law(v: str) -> str:
    if v not in LAWS:
        raise ValueError(f"must be one of {', '.join(LAWS)}")
    return v


LawName = Annotated[str, AfterValidator(_known_law)]
"""A behaviour law of ``pheromone.laws.LAWS``, by name."""


class Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Origin(Frozen):
    lat_deg: float = Field(ge=-89.9, le=89.9)
    lon_deg: float = Field(ge=-180.0, le=180.0)


class NodeSpec(Frozen):
    """A communication node (buoy or seafloor node) at a fixed position, local metres."""

    id: Identifier
    x_m: float
    y_m: float
    fixed: bool = False
    """In place and not to be moved (a cabled seafloor node): ``swarm-sim plan`` keeps it."""


class TargetSpec(Frozen):
    """A static target at a known position, local metres: the mission's ``[[targets]]``, what a
    rehearsal's simulated vehicles' sensors find (``swarm-sim mission --mission``) and
    ``robot-payload --rehearse`` detects; a deployment's agents and nodes never read them."""

    id: Identifier
    x_m: float = Field(allow_inf_nan=False)
    y_m: float = Field(allow_inf_nan=False)


class MissionConfig(Frozen):
    """What every robot agent and node server of one mission agrees on."""

    mission: Identifier = "default"
    origin: Origin | None = None
    aoi: list[tuple[float, float]] | None = None
    """AOI outer ring in local metres (east, north)."""
    aoi_holes: list[list[tuple[float, float]]] = []
    """Inaccessible islands inside the AOI, local metres."""
    aoi_geojson: dict[str, Any] | None = None
    """AOI as a GeoJSON Polygon (or Feature of one) in WGS84 lon/lat; replaces ``aoi``."""
    cell_m: float = Field(gt=0)
    margin_m: float | None = None
    nodes: list[NodeSpec] = Field(min_length=1)
    gate_radius_m: float = Field(default=5.0, gt=0)
    link_range_m: float = Field(default=30.0, gt=0)
    """How far from a node a robot's link to it reaches: a surfaced robot at a buoy's WiFi
    (default); an AUV's optical or acoustic modem link is the gate itself (``gate_radius_m``)."""
    deposit_k: float = Field(default=1.0, gt=0)
    law: LawName = "global"
    """A behaviour law of ``pheromone.laws.LAWS`` (local, global, random, global-finite,
    frontier, steer, sector)."""
    robots: list[Identifier] = []
    """The fleet's roster, robot ids in a fixed order: law ``sector`` gives robot ``robots[r]``
    sector r of ``len(robots)`` (required by it; other laws ignore it)."""
    sector_centre_m: tuple[float, float] | None = None
    """Where ``sector``'s bearings are measured from (local metres), the robots' common
    start; default the AOI cell nearest the AOI cells' centroid."""
    reading: str = "normative"
    """A named reading of the paper (``pheromone.readings``): normative, matlab, ..."""
    t_back: float | AdaptiveKind = "dynamic"
    """Re-visit time in steps (one step = one waypoint reached); ``inf`` never visits;
    ``dynamic`` eq. 31-33 per robot; ``swarm`` eq. 33 on the swarm's history that the nodes
    keep (``pheromone.tback.evolve_swarm``; docs/SPEC.md, "The exchange"); ``stale``
    the search until the robot's map is stale (``pheromone.tback.stale_t_back``)."""
    t_back0: float = Field(default=50.0, gt=0)
    delta_t: float = Field(default=50.0, gt=0)
    limits: Limits = Limits()
    """What node servers enforce (``[limits]``; see protocol/limits.py)."""
    start_m: tuple[float, float] | None = None
    """Where a rehearsal's simulated robots start, local metres (``swarm-sim mission
    --mission``, ``swarm-sim run --mission``; default the first node). A deployed vehicle
    starts where it is."""
    robot_starts_m: dict[Identifier, tuple[float, float]] = {}
    """A robot's own start in a rehearsal, over ``start_m``."""
    targets: list[TargetSpec] = []
    """A rehearsal's targets (``[[targets]]``: id, x_m, y_m), for the simulated vehicles'
    sensors; unique ids."""
    no_node_areas: list[list[tuple[float, float]]] = []
    """Polygons (local metres) where no node may be moored, a shipping lane say: no node of
    the file lies in one, and ``swarm-sim plan`` places none there."""

    @field_validator("t_back")
    @classmethod
    def _positive_t_back(cls, v: float | str) -> float | str:
        if isinstance(v, float) and not (v > 0):
            raise ValueError("must be a positive number of steps, inf, 'dynamic', 'swarm' or "
                             "'stale'")
        return v

    @field_validator("reading")
    @classmethod
    def _field_reading(cls, v: str) -> str:
        try:
            rd = reading(v)
        except InvalidGrid as exc:
            raise ValueError(exc.reason) from None
        if rd.printed:
            raise ValueError("Algorithm 2 as printed runs in the batch simulator only; the "
                             "field exchange carries deltas")
        return v

    @model_validator(mode="after")
    def _one_aoi(self) -> MissionConfig:
        if (self.aoi is None) == (self.aoi_geojson is None):
            raise ValueError("give exactly one of aoi (local metres) and aoi_geojson (WGS84)")
        if self.aoi_geojson is not None and self.aoi_holes:
            raise ValueError("aoi_holes goes with aoi; put the holes of aoi_geojson in its polygon")
        ids = [n.id for n in self.nodes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"node ids must be unique, got {ids}")
        if len(set(self.robots)) != len(self.robots):
            raise ValueError(f"robots: the roster's ids must be unique, got {self.robots}")
        if self.robots and (stray := sorted(set(self.robot_starts_m) - set(self.robots))):
            raise ValueError(f"robot_starts_m: {stray} not in the roster {self.robots}")
        targets = [t.id for t in self.targets]
        if len(set(targets)) != len(targets):
            raise ValueError(f"targets: ids must be unique, got {targets}")
        if self.uses_sectors and not self.robots:
            raise ValueError(f"law {self.law!r} needs the fleet's roster: robots = [ids in order]")
        return self

    @cached_property
    def frame(self) -> LocalFrame | None:
        """The local frame, where the mission is tied to WGS84."""
        if self.origin is not None:
            return LocalFrame(self.origin.lat_deg, self.origin.lon_deg)
        if self.aoi_geojson is not None:
            c = _geojson_polygon(self.aoi_geojson).centroid
            return LocalFrame(c.y, c.x)
        return None

    @cached_property
    def aoi_polygon(self) -> BaseGeometry:
        """The AOI in local metres."""
        if self.aoi is not None:
            try:
                return Polygon(self.aoi, self.aoi_holes)
            except (ValueError, GEOSException) as exc:
                raise InvalidGrid("aoi", self.aoi[:4], f"not a polygon: {exc}") from None
        assert self.aoi_geojson is not None  # the model validator requires aoi or aoi_geojson
        geo = _geojson_polygon(self.aoi_geojson)
        frame = self.frame
        assert frame is not None

        def project(ring):
            xs, ys = frame.to_local(*np.asarray(ring.coords).T[:2])
            return list(zip(xs, ys, strict=True))

        return Polygon(project(geo.exterior), [project(r) for r in geo.interiors])

    @cached_property
    def grid(self) -> Grid:
        """Algorithm 1 on the AOI; raises :class:`InvalidGrid` naming the bad field."""
        return grid_from_polygon(self.aoi_polygon, self.cell_m, self.margin_m)

    def node(self, node_id: str) -> NodeSpec:
        """The node ``node_id`` of the mission; ValueError naming the mission's nodes."""
        spec = next((n for n in self.nodes if n.id == node_id), None)
        if spec is None:
            raise ValueError(f"node_id={node_id!r}: not among the mission's nodes "
                             f"{[n.id for n in self.nodes]}")
        return spec

    @cached_property
    def node_cells(self) -> np.ndarray:
        """``(K, 2)`` grid cells of the nodes; raises if a node lies outside the AOI or in
        one of its holes."""
        return np.array([self._place(f"nodes[{n.id}]", n.x_m, n.y_m) for n in self.nodes],
                        dtype=np.int64)

    @cached_property
    def water(self) -> WaterPaths:
        """The nodes' water field (``pheromone.waterpaths``): VISIT's paths around land."""
        return water_paths(self.grid.accessible, self.node_cells)

    def start_cell(self, name: str, x_m: float, y_m: float) -> tuple[int, int]:
        """The cell of a robot's start position; raises :class:`InvalidGrid` naming ``name``
        if it is not on water of the AOI or no node can be reached from it by water."""
        i, j = self._place(name, x_m, y_m)
        if not self.water.reachable(i, j, self.grid.accessible):
            raise InvalidGrid(name, (x_m, y_m), "no node can be reached from it by water")
        return i, j

    def _place(self, name: str, x_m: float, y_m: float) -> tuple[int, int]:
        """The AOI cell of a named position, or :class:`InvalidGrid` saying where it is."""
        poly = self.aoi_polygon
        if poly.geom_type == "Polygon" and Polygon(poly.exterior).contains(Point(x_m, y_m)):
            for h, ring in enumerate(poly.interiors):
                if Polygon(ring).covers(Point(x_m, y_m)):
                    raise InvalidGrid(name, (x_m, y_m), f"inside hole {h} of the area of "
                                      "interest (an island): no robot reaches it by water")
        return self.grid.require_accessible(name, x_m, y_m)

    def _check_water(self) -> None:
        """Every node is joined to the first by water (a robot reaches any of them)."""
        bodies = self.water.node_bodies(self.node_cells)
        for node, body in zip(self.nodes, bodies, strict=True):
            if body != 0:
                raise InvalidGrid(f"nodes[{node.id}]", (node.x_m, node.y_m),
                                  f"no water path joins it to nodes[{self.nodes[0].id}]: "
                                  "land cuts it off")

    @property
    def uses_sectors(self) -> bool:
        """True if the law divides the AOI by the roster (``sector``)."""
        return LAWS[self.law].view == VIEW_SECTOR

    @cached_property
    def sector_centre_cell(self) -> tuple[int, int]:
        """The cell ``sector``'s bearings are measured from (``sector_centre_m``, or the AOI
        cell nearest the AOI cells' centroid); raises if the given one is outside the AOI."""
        grid = self.grid
        if self.sector_centre_m is not None:
            return grid.require_accessible("sector_centre_m", *self.sector_centre_m)
        cells = np.argwhere(grid.accessible)
        near = np.argmin(((cells - cells.mean(axis=0)) ** 2).sum(axis=1))
        return int(cells[near, 0]), int(cells[near, 1])

    def roster_place(self, robot_id: str) -> tuple[int, int]:
        """``(r, N)``: the robot's index in the roster and the fleet's size, ``(0, 1)`` for a
        law without sectors and no roster; raises :class:`ConfigError` if the law needs the
        roster and the robot is not in it."""
        if robot_id in self.robots:
            return self.robots.index(robot_id), len(self.robots)
        if self.uses_sectors:
            raise ConfigError(f"robots={self.robots}: robot {robot_id!r} is not in the roster "
                              f"that law {self.law!r} divides the AOI by")
        return 0, max(len(self.robots), 1)

    def rehearsal_start_m(self, robot_id: str | None = None) -> tuple[float, float]:
        """Where a rehearsal's simulated robot starts: its own start (``robot_starts_m``), the
        mission's (``start_m``), else the first node."""
        if robot_id is not None and robot_id in self.robot_starts_m:
            return self.robot_starts_m[robot_id]
        if self.start_m is not None:
            return self.start_m
        return self.nodes[0].x_m, self.nodes[0].y_m

    @property
    def t_back_params(self) -> TBackParams:
        return TBackParams(t_back0=self.t_back0, delta_t=self.delta_t)

    @cached_property
    def no_node_polygons(self) -> list[BaseGeometry]:
        """:attr:`no_node_areas` as polygons; raises naming the one that is not a polygon."""
        out = []
        for a, ring in enumerate(self.no_node_areas):
            try:
                poly = Polygon(ring)
            except (ValueError, GEOSException) as exc:
                raise InvalidGrid(f"no_node_areas[{a}]", ring[:4], f"not a polygon: {exc}") from None
            if not poly.is_valid or poly.area <= 0:
                raise InvalidGrid(f"no_node_areas[{a}]", ring[:4], "not a simple polygon with an area")
            out.append(poly)
        return out

    def no_node_mask(self) -> np.ndarray:
        """``(m, n)`` bool: the grid cells whose centre lies in a no-node area."""
        grid = self.grid
        m, n = grid.shape
        mask = np.zeros((m, n), dtype=bool)
        if not self.no_node_polygons:
            return mask
        xs, ys = grid.centre_of(*np.meshgrid(np.arange(m), np.arange(n), indexing="ij"))
        for poly in self.no_node_polygons:
            mask |= shapely.contains_xy(poly, xs, ys)
        return mask

    def check(self) -> MissionConfig:
        """Build the grid, place the nodes and join them by water, and place a rehearsal's
        starts and targets, now, so that errors surface at load time."""
        self._check_water()
        if self.start_m is not None:
            self.start_cell("start_m", *self.start_m)
        for robot_id, (x, y) in self.robot_starts_m.items():
            self.start_cell(f"robot_starts_m[{robot_id}]", x, y)
        for t in self.targets:
            self._place(f"targets[{t.id}]", t.x_m, t.y_m)
        for node in self.nodes:
            for a, poly in enumerate(self.no_node_polygons):
                if poly.covers(Point(node.x_m, node.y_m)):
                    raise InvalidGrid(f"nodes[{node.id}]", (node.x_m, node.y_m),
                                      f"inside no_node_areas[{a}]")
        if self.uses_sectors or self.sector_centre_m is not None:
            _ = self.sector_centre_cell
        return self


def _geojson_polygon(doc: dict[str, Any]) -> BaseGeometry:
    geom = doc.get("geometry", doc) if doc.get("type") == "Feature" else doc
    try:
        poly = shape(geom)
    except Exception as exc:  # shapely raises several types for malformed GeoJSON
        raise InvalidGrid("aoi_geojson", str(doc)[:60], f"not GeoJSON geometry: {exc}") from None
    if poly.geom_type != "Polygon":
        raise InvalidGrid("aoi_geojson", poly.geom_type, "must be a Polygon")
    lon_min, lat_min, lon_max, lat_max = poly.bounds
    if not (lon_min >= -180 and lon_max <= 180 and lat_min > -90 and lat_max < 90):
        raise InvalidGrid("aoi_geojson", poly.bounds, "coordinates are not WGS84 longitude/latitude")
    return poly


def describe_validation_error(exc: ValidationError) -> str:
    """One line naming the first bad field and value, for CLIs."""
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "config"
    value = err.get("input")
    shown = repr(value) if not isinstance(value, dict) else "{...}"
    msg = err["msg"].removeprefix("Value error, ")  # pydantic's wrapping of our ValueErrors
    return f"{where}={shown[:80]}: {msg}"


def load_document(path: Path) -> dict[str, Any]:
    """A TOML or JSON file as a dict; raises :class:`ConfigError` with the path on failure."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    try:
        if path.suffix == ".json":
            return json.loads(text)
        return tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: not valid {path.suffix.lstrip('.') or 'TOML'}: {exc}") from None


def load_mission(doc: dict[str, Any]) -> MissionConfig:
    """Validate a mission document, build its grid and place its nodes, or raise ConfigError."""
    try:
        return MissionConfig.model_validate(doc).check()
    except ValidationError as exc:
        raise ConfigError(describe_validation_error(exc)) from None
    except ValueError as exc:  # InvalidGrid, or a LocalFrame origin outside WGS84
        raise ConfigError(str(exc)) from None


INF = math.inf
