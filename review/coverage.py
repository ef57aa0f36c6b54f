"""Coverage, MSE and idleness of one source of visits (the robots' deposits, or their
waypoints), kept up to date visit by visit so that any mission step's state is a query, not a
replay."""

from __future__ import annotations

import numpy as np

from pheromone.metrics import coverage, density_mse
from review.idleness import IdlenessTracker
from review.results import CoverageMetrics, MissionIdleness


class CoverageState:
    """Visited cells, pheromone sum and idleness (in mission steps and in log seconds) of one
    source of visits."""

    def __init__(self, accessible: np.ndarray, initial_map: np.ndarray) -> None:
        self.accessible = accessible
        self.visited = np.zeros(accessible.shape, dtype=bool)
        self.pheromone = initial_map.copy()
        self.idle_steps = IdlenessTracker(accessible)
        self.idle_s = IdlenessTracker(accessible)
        self.visits = 0

    def visit(self, i: int, j: int, step: int, t_s: float, k: float) -> None:
        self.visited[i, j] = True
        self.pheromone[i, j] += k
        self.idle_steps.visit(i, j, step)
        self.idle_s.visit(i, j, t_s)
        self.visits += 1

    def coverage(self) -> float:
        return coverage(self.visited, self.accessible)

    def metrics(self, step: int, t_s: float) -> CoverageMetrics:
        """The state at mission step ``step`` (log time ``t_s``)."""
        mean_steps, max_steps = self.idle_steps.current(step)
        mean_s, max_s = self.idle_s.current(t_s)
        return CoverageMetrics(
            step=step,
            t_s=t_s,
            coverage=self.coverage(),
            mse=density_mse(self.pheromone, self.accessible),
            idleness_mean_steps=mean_steps,
            idleness_max_steps=max_steps,
            idleness_mean_s=mean_s,
            idleness_max_s=max_s,
            idleness_average_steps=self.idle_steps.average(step),
            idleness_average_s=self.idle_s.average(t_s),
        )

    def over_mission(self, step: int, t_s: float) -> MissionIdleness:
        """Average and worst idleness over the mission up to ``step`` (``t_s``)."""
        mean_steps, max_steps = self.idle_steps.over_mission(step)
        mean_s, max_s = self.idle_s.over_mission(t_s)
        return MissionIdleness(mean_steps=mean_steps, max_steps=max_steps, mean_s=mean_s, max_s=max_s)
