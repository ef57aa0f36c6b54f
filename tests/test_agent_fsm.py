"""The agent's FSM takes, step for step, the batch simulator's decisions (one robot: its
reports see no one else, so the two are equal cell for cell with the same seed)."""

from __future__ import annotations

import numpy as np
import pytest

from pheromone.tback import TBackParams
from robot_agent.fsm import REPORT, Brain
from sim.batch import Setting, run_one


@pytest.mark.parametrize(("law", "t_back"), [
    ("local", 20.0), ("global", 20.0), ("global", "dynamic"), ("local", "dynamic"),
    ("random", float("inf")),
])
def test_one_robot_visits_exactly_the_cells_of_the_batch_simulator(law, t_back):
    setting = Setting(law=law, robots=1, t_back=t_back, width=30, height=30, nodes=4, steps=300)
    world = setting.world()
    expected = run_one(setting, world, 0, seed=1234, keep_maps=True)
    brain = Brain(world.grid, world.node_cells, law, t_back, TBackParams(), 1.0,
                  np.random.default_rng(1234))
    visits = np.zeros(world.grid.shape)
    cell = world.start
    for _ in range(setting.steps):
        plan = brain.plan(cell)
        if plan.state == REPORT:
            brain.reported(np.zeros(0, dtype=np.int64))
        cell = plan.cell
        brain.deposit(cell)
        visits[cell] += 1
    np.testing.assert_array_equal(visits, expected.visits)
    assert brain.reports == expected.reports
