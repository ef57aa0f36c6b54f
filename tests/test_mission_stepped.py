"""``swarm-sim mission`` in stepped mode: real processes over Zenoh give the batch
simulator's coverage for the same scenario, within statistical tolerance; every process
stops cleanly on SIGTERM and leaves its recording."""

from __future__ import annotations

import numpy as np
import pytest

from sim.batch import Setting, simulate
from sim.mission import MissionRunner
from sim.mission_cli import main
from sim.mission_scenario import Scenario

SCENARIO = Scenario(mission="t-mission", width_cells=20, height_cells=20, nodes=4, robots=4,
                    steps=200, law="global", t_back="dynamic", targets=3, seed=3)


@pytest.mark.parametrize(("law", "steps"), [("global", 200), ("sector", 100)])
def test_stepped_mission_matches_the_batch_simulator(tmp_path, law, steps):
    """``sector`` also shows the roster at work in the field: each agent takes its sector
    from its place in the mission's ``robots``. At 100 steps the batch simulator gives it
    0.89 (standard deviation 0.016) against f_global's 0.68 and frontier's 0.69, so agents
    that ignored their sectors would fail here."""
    scenario = SCENARIO.model_copy(update={"law": law, "steps": steps})
    runner = MissionRunner(scenario, tmp_path / "m")
    s = runner.run()
    batch = simulate(Setting(law=law, robots=4, t_back="dynamic", width=20, height=20,
                             nodes=4, steps=steps), reps=40, seed=11)
    cov = np.array([r.coverage for r in batch])
    tolerance = max(4 * cov.std(), 0.03)
    assert abs(s["coverage"] - cov.mean()) <= tolerance, (s["coverage"], cov.mean(), cov.std())
    reports = np.mean([r.reports for r in batch])
    assert 0.5 * reports <= s["exchanges_ok"] <= 1.5 * reports + 2, (s["exchanges_ok"], reports)
    assert s["steps"] == steps
    assert s["errors"] == 0 and s["refusals"] == 0 and s["converged"]
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    names = sorted(p.name.split("_")[1] for p in runner.fleet.recordings())  # one per process
    assert names == sorted([f"node-{n}" for n in SCENARIO.node_ids]
                           + [f"robot-{r}" for r in SCENARIO.robot_ids])
    assert s["latency_p50_s"] > 0 and s["bytes_up_mean"] > 0


def test_mission_cli_rejects_bad_flags_in_one_line(capsys, tmp_path):
    assert main(["--nodes", "3", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm-sim mission: ") and "\n" not in err and "perfect square" in err
