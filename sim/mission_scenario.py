"""A simulated mission's scenario and the documents it needs: the mission (AOI, grid, nodes)
in the batch simulator's geometry (docs/SPEC.md "Simulation semantics" 1-3), robot ids, start
and targets."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from pheromone.grid import lattice_nodes, rectangle_grid
from pheromone.tback import AdaptiveKind
from protocol.config import LawName


class Scenario(BaseModel):
    """What ``swarm-sim mission`` runs. Defaults: a small mission that ends within a minute."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mission: str = Field(default="sim", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    width_cells: int = Field(default=30, ge=3)
    height_cells: int = Field(default=30, ge=3)
    cell_m: float = Field(default=10.0, gt=0)
    nodes: int = Field(default=4, ge=1)
    robots: int = Field(default=6, ge=1)
    steps: int = Field(default=300, ge=1)
    law: LawName = "global"
    """A behaviour law of ``pheromone.laws.LAWS``; the mission's roster is the robot ids in
    order (``sector`` divides the AOI by it, from the common start)."""
    t_back: float | AdaptiveKind = "dynamic"
    t_back0: float = Field(default=50.0, gt=0)
    delta_t: float = Field(default=50.0, gt=0)
    gate_radius_m: float = Field(default=5.0, gt=0)
    seed: int = 0
    clock: Literal["stepped", "realtime"] = "stepped"
    time_scale: float = Field(default=20.0, gt=0)
    """Realtime clock only: simulated seconds per wall second."""
    speed_m_s: float = Field(default=2.0, gt=0)
    targets: int = Field(default=5, ge=0)
    sensor_range_m: float = Field(default=10.0, ge=0)
    record_decisions: bool = True
    durable_writes: bool = False
    """Sync every robot's ledger, node's store and MCAP file to disk as on a vehicle
    (``ProcessSettings.durable_writes``). Off by default: on one machine only the machine can
    lose power, and a killed process keeps what it wrote either way."""
    prefork: bool = True
    """Fork the node and robot processes from a warmed parent (``sim.prefork``); False: each
    is exec'd afresh, as systemd starts it in the field."""
    exchange_timeout_s: float = Field(default=3.0, gt=0)
    vehicle: Literal["sim", "mavlink"] = "sim"
    """``mavlink``: each robot drives a ``sim.mavlink_vehicle`` process through the MAVLink
    adapter (realtime clock; the AOI's corner is tied to ``origin_lat_deg/lon_deg``)."""
    origin_lat_deg: float = 41.934899
    origin_lon_deg: float = 123.653555
    secure: Literal["off", "mtls", "password"] = "off"
    """Run the mission's Zenoh as deployed (docs/DEPLOY.md): ``swarm-fleet`` credentials for
    every process and the fleet ACL, by mutual TLS or passwords; "off": plain tcp/, no login."""

    network: Literal["loopback", "netns"] = "loopback"
    """``netns``: every process in its own network namespace, each robot's link to a node up
    only within ``link_range_m`` of it (sim/netns.py; Linux, root)."""
    link_range_m: float = Field(default=30.0, gt=0)
    """How far a robot's link to a node reaches (``--network netns``): a surfaced robot at a
    buoy's WiFi; an AUV's optical link is the gate itself (``gate_radius_m``)."""

    @model_validator(mode="after")
    def _mavlink_runs_in_real_time(self) -> Scenario:
        if self.vehicle == "mavlink" and self.clock != "realtime":
            raise ValueError("vehicle 'mavlink' needs clock 'realtime'")
        return self

    @model_validator(mode="after")
    def _secured_nodes_need_their_own_links(self) -> Scenario:
        # Under the fleet's ACL a node never relays a robot's exchange (docs/DEPLOY.md): a
        # robot reaches only the node its client is attached to, the one in reach at sea. On
        # the loopback every robot's client sits at one router, so it would reach one node.
        if self.secure != "off" and self.network == "loopback" and self.nodes > 1:
            raise ValueError(f"a secured mission of {self.nodes} nodes needs --network netns "
                             "(each robot linked to the node in reach, as at sea), or one node")
        return self

    @property
    def robot_ids(self) -> list[str]:
        return [f"r{k:02d}" for k in range(1, self.robots + 1)]

    @property
    def node_ids(self) -> list[str]:
        return [f"n{k:02d}" for k in range(1, self.nodes + 1)]

    def grid(self):
        return rectangle_grid(self.width_cells, self.height_cells, self.cell_m)

    def start_xy_m(self, robot_id: str | None = None) -> tuple[float, float]:
        """Centre of the interior's centre cell, where every robot starts."""
        x, y = self.grid().centre_of(*self.start_cell())
        return float(x), float(y)

    def start_cell(self) -> tuple[int, int]:
        """The robots' common start cell (docs/SPEC.md "Simulation semantics" 3)."""
        return self.width_cells // 2 + 1, self.height_cells // 2 + 1

    def write_mission(self, directory: Path) -> Path:
        """The mission file every process of the mission reads, written into ``directory``."""
        path = directory / "mission.json"
        path.write_text(json.dumps(self.mission_document(), indent=1))
        return path

    def mission_document(self) -> dict:
        """The mission: a W x H cell rectangle, nodes at their lattice cells' centres."""
        w, h, c = self.width_cells * self.cell_m, self.height_cells * self.cell_m, self.cell_m
        grid = self.grid()
        cells = lattice_nodes(self.width_cells, self.height_cells, self.nodes)
        nodes = []
        for node_id, (i, j) in zip(self.node_ids, cells, strict=True):
            x, y = grid.centre_of(int(i), int(j))
            nodes.append({"id": node_id, "x_m": float(x), "y_m": float(y)})
        t_back = self.t_back if isinstance(self.t_back, str) or math.isfinite(self.t_back) \
            else "inf"
        doc = {
            "mission": self.mission, "aoi": [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]],
            "cell_m": c, "margin_m": c, "nodes": nodes, "gate_radius_m": self.gate_radius_m,
            "law": self.law, "t_back0": self.t_back0, "delta_t": self.delta_t,
            "link_range_m": self.link_range_m, "robots": self.robot_ids,
            "sector_centre_m": list(self.start_xy_m()),
        }
        doc["t_back"] = float("inf") if t_back == "inf" else t_back
        if self.vehicle == "mavlink":
            doc["origin"] = {"lat_deg": self.origin_lat_deg, "lon_deg": self.origin_lon_deg}
        return doc

    def target_positions(self) -> list[dict]:
        """``targets`` static targets at random interior points (seeded)."""
        rng = np.random.default_rng([self.seed, 7])
        w, h = self.width_cells * self.cell_m, self.height_cells * self.cell_m
        xs, ys = rng.uniform(0, w, self.targets), rng.uniform(0, h, self.targets)
        return [{"id": f"t{k + 1:02d}", "x_m": float(x), "y_m": float(y)}
                for k, (x, y) in enumerate(zip(xs, ys, strict=True))]
