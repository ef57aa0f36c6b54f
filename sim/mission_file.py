"""``swarm-sim mission --mission FILE``: a field team's mission file rehearsed as it is.

The file (TOML or JSON, ``protocol.config.MissionConfig``) is copied unchanged to the run's
directory and every node server, robot agent and the station read that copy: its AOI with
its holes, cell size, nodes at their positions, gate radius, law, t_back, limits, origin and
roster. What a rehearsal adds is the simulated vehicles: where they start (``--start X,Y``,
else a robot's own ``robot_starts_m``, else the file's ``start_m``, else the first node) and
the targets their sensors find (the file's ``[[targets]]``, else ``--targets N`` at random
accessible cells, seeded).
"""

from __future__ import annotations

import shutil
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from pheromone.errors import InvalidGrid
from pheromone.grid import Grid
from protocol.config import ConfigError, MissionConfig, load_document, load_mission
from sim.mission_scenario import Scenario

FILE_FIELDS = {
    "width_cells": "aoi", "height_cells": "aoi", "cell_m": "cell_m", "nodes": "nodes",
    "gate_radius_m": "gate_radius_m", "law": "law", "t_back": "t_back",
    "link_range_m": "link_range_m",
}
"""Scenario fields a mission file sets, and the file's field that sets each: a flag for one
of them with ``--mission`` would change the mission, so it is refused."""


class FileScenario(Scenario):
    """A :class:`Scenario` whose mission is a file: the scenario's mission fields are the
    file's (for the summary), its methods answer from the file."""

    mission_path: str
    document: dict[str, Any]
    start_override_m: tuple[float, float] | None = None
    """``--start X,Y``: every robot starts there."""

    @cached_property
    def config(self) -> MissionConfig:
        return load_mission(self.document)

    @property
    def robot_ids(self) -> list[str]:
        return list(self.config.robots) or super().robot_ids

    @property
    def node_ids(self) -> list[str]:
        return [n.id for n in self.config.nodes]

    def grid(self) -> Grid:
        return self.config.grid

    def start_xy_m(self, robot_id: str | None = None) -> tuple[float, float]:
        if self.start_override_m is not None:
            return self.start_override_m
        x, y = self.config.rehearsal_start_m(robot_id)
        return float(x), float(y)

    def start_cell(self) -> tuple[int, int]:
        return self.config.start_cell("start", *self.start_xy_m())

    def mission_document(self) -> dict:
        return self.document

    def write_mission(self, directory: Path) -> Path:
        """The file itself, byte for byte (its comments too)."""
        path = directory / f"mission{Path(self.mission_path).suffix or '.toml'}"
        shutil.copyfile(self.mission_path, path)
        return path

    def target_positions(self) -> list[dict]:
        """The file's targets, else ``targets`` at the centres of random accessible cells
        (seeded; a cell's centre is in the AOI, so every target is water)."""
        if self.config.targets:
            return [t.model_dump() for t in self.config.targets]
        grid = self.config.grid
        cells = np.argwhere(grid.accessible)
        rng = np.random.default_rng([self.seed, 7])
        picked = cells[rng.choice(len(cells), size=min(self.targets, len(cells)), replace=False)]
        return [{"id": f"t{k + 1:02d}", "x_m": float(x), "y_m": float(y)}
                for k, (x, y) in enumerate(grid.centre_of(int(i), int(j)) for i, j in picked)]


def file_scenario(path: Path, fields: dict[str, Any], start: tuple[float, float] | None = None
                  ) -> FileScenario:
    """The scenario that rehearses the mission file at ``path``; ``fields`` are the other
    options given (``Scenario`` fields). Raises :class:`ConfigError` in one line: the file
    is not a mission, or an option would change what the file says."""
    document = load_document(path)
    config = load_mission(document)
    for name, source in FILE_FIELDS.items():
        if name in fields:
            raise ConfigError(f"--{name.replace('_', '-')}: the mission file {path} sets its "
                              f"{source}; change the file to change it")
    if config.robots and "robots" in fields:
        raise ConfigError(f"--robots: the mission file {path} names its robots "
                          f"({', '.join(config.robots)})")
    if config.targets and "targets" in fields:
        raise ConfigError(f"--targets: the mission file {path} places its targets "
                          f"([[targets]], {len(config.targets)} of them)")
    if start is not None:
        try:
            config.start_cell("start", *start)
        except InvalidGrid as exc:
            raise ConfigError(str(exc)) from None
    if fields.get("vehicle") == "mavlink" and config.frame is None:
        raise ConfigError(f"--vehicle mavlink: the mission file {path} has no origin (a MAVLink "
                          "vehicle navigates in latitude and longitude)")
    m, n = config.grid.shape
    derived: dict[str, Any] = {
        "mission": config.mission, "width_cells": m - 2, "height_cells": n - 2,
        "cell_m": config.cell_m, "nodes": len(config.nodes), "law": config.law,
        "t_back": config.t_back, "t_back0": config.t_back0, "delta_t": config.delta_t,
        "gate_radius_m": config.gate_radius_m, "link_range_m": config.link_range_m,
    }
    if config.robots:
        derived["robots"] = len(config.robots)
    if config.targets:
        derived["targets"] = len(config.targets)
    if config.frame is not None:
        derived["origin_lat_deg"] = config.frame.origin_lat_deg
        derived["origin_lon_deg"] = config.frame.origin_lon_deg
    return FileScenario.model_validate({
        **fields, **derived, "mission_path": str(path.resolve()), "document": document,
        "start_override_m": start})
