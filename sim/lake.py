"""The field scenario of Section 6.2 (Xiuhu Lake): a 150 x 150 m square AOI in 30 m cells
with a 30 m border, one node at the centre, two USVs at 1.5 m/s for 20 minutes, dynamic
t_back; coverage and density MSE for both laws beside the paper's numbers."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.config import load_mission
from sim.batch import RunResult, Setting, World, run_one, world_seed

#: Section 6.2: coverage and MSE the paper reports for one trial of each law.
PAPER_LAKE = {"local": (0.88, 0.3594), "global": (1.00, 0.2899)}


@dataclass(frozen=True, kw_only=True)
class LakeScenario:
    side_m: float = 150.0
    cell_m: float = 30.0
    border_m: float = 30.0
    robots: int = 2
    speed_m_s: float = 1.5
    minutes: float = 20.0
    t_back0: float = 50.0
    delta_t: float = 50.0

    @property
    def steps(self) -> int:
        """One step is one cell at cruise speed: 20 min x 1.5 m/s / 30 m = 60 steps."""
        return max(1, math.floor(self.minutes * 60 * self.speed_m_s / self.cell_m))

    def mission(self, law: str):
        s = self.side_m
        return load_mission({
            "mission": "lake",
            "aoi": [[0, 0], [s, 0], [s, s], [0, s]],
            "cell_m": self.cell_m,
            "margin_m": self.border_m,
            "nodes": [{"id": "buoy", "x_m": s / 2, "y_m": s / 2}],
            "law": law,
            "t_back": "dynamic",
            "t_back0": self.t_back0,
            "delta_t": self.delta_t,
        })


def run_lake(scenario: LakeScenario, law: str, reps: int, seed: int, reading: str = "normative",
             on_result: Callable[[RunResult], None] | None = None) -> tuple[World, list[RunResult]]:
    """``reps`` trials of one law in the lake under ``reading`` (as :func:`sim.batch.simulate`,
    one world after the other, each passed to ``on_result`` as it ends); the robots start at
    the buoy."""
    mission = scenario.mission(law)
    node = (int(mission.node_cells[0][0]), int(mission.node_cells[0][1]))
    world = World(grid=mission.grid, node_cells=mission.node_cells, start=node)
    interior = mission.grid.accessible
    w = int(interior.any(axis=1).sum())
    h = int(interior.any(axis=0).sum())
    setting = Setting(law=law, robots=scenario.robots, t_back="dynamic", width=w, height=h,
                      nodes=1, steps=scenario.steps, t_back0=scenario.t_back0,
                      delta_t=scenario.delta_t, reading=reading)
    results = []
    for rep in range(reps):
        results.append(run_one(setting, world, rep, world_seed(seed, setting.key(), rep), keep_maps=True))
        if on_result:
            on_result(results[-1])
    return world, results


def plot_lake(world: World, results: dict[str, RunResult], path: Path) -> Path:
    """Figure 11: deposits per cell after one trial of each law; the darker, the denser;
    the +inf border black; the node a red star."""
    from sim.figures import pyplot, save_png

    plt = pyplot()

    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4.2), squeeze=False)
    acc = world.grid.accessible
    for ax, (law, res) in zip(axes[0], results.items(), strict=True):
        assert res.visits is not None, "run_lake keeps the maps"
        density = np.where(acc, res.visits, 0.0).astype(float)
        vmax = density.max() or 1.0
        # Interior from white (no pheromone) to dark grey (densest); the border pure black.
        shown = np.where(acc, 0.8 * density / vmax, 1.0)
        ax.imshow(shown.T, origin="lower", cmap="Greys", vmin=0, vmax=1)
        ni, nj = world.node_cells[:, 0], world.node_cells[:, 1]
        ax.plot(ni, nj, marker="*", color="red", markersize=16, linestyle="none")
        ax.set_title(f"f_{law}: coverage {res.coverage:.0%}, MSE {res.mse:.3f}")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Pheromone distribution in the lake scenario (cf. Figure 11)")
    fig.tight_layout()
    return save_png(fig, path)
