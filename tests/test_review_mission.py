"""The logs of a real multiprocess mission (node-server and robot-agent processes over Zenoh,
``sim.mission``) reviewed by swarm-review give what the mission runner reported: one analysis
(``review.analysis``) behind both, on mission time."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from helpers_review import PNG, run_review

from review.analysis import analyse
from sim.mission import MissionRunner
from sim.mission_scenario import Scenario
from sim.mission_summary import mission_run


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("mission")
    scenario = Scenario(
        mission="review",
        width_cells=6,
        height_cells=6,
        nodes=1,
        robots=2,
        steps=60,
        t_back=12.0,
        targets=2,
        law="global",
    )
    summary = MissionRunner(scenario, out).run()
    return summary, Path(summary["out_dir"])


@pytest.fixture(scope="module")
def reviewed(finished: tuple[dict[str, Any], Path]) -> dict[str, Any]:
    """``swarm-review summary --json`` of the mission's logs (the real command)."""
    proc = run_review("summary", "--json", str(finished[1]))
    assert proc.returncode == 0, proc.stderr
    assert "truncated" not in proc.stderr  # every process closed its file on SIGTERM
    (run,) = json.loads(proc.stdout)["runs"]
    return run


def test_mission_logs_give_the_runners_numbers(
    finished: tuple[dict[str, Any], Path], reviewed: dict[str, Any]
) -> None:
    summary, run = finished[0], reviewed
    assert run["final"]["coverage"] == summary["coverage"]
    assert run["steps"] == summary["steps"] == 60
    robots = run["robots"]
    assert len(robots) == 2 and len(run["nodes"]) == 1
    assert sum(r["exchanges"] for r in robots) == summary["exchanges"]
    assert sum(r["ok"] for r in robots) == summary["exchanges_ok"]
    assert sum(r["refused"] for r in robots) == summary["refusals"]
    assert summary["exchanges_ok"] > 0
    swarm = run["swarm"]
    for key in ("bytes_up_mean", "bytes_down_mean", "latency_p50_s", "latency_p99_s"):
        assert swarm[key] == pytest.approx(summary[key], rel=1e-12), key
    assert run["idleness"]["mean_steps"] == pytest.approx(summary["idleness_mean_steps"], rel=1e-12)
    assert run["idleness"]["max_steps"] == summary["idleness_max_steps"]
    assert 0 < summary["idleness_mean_steps"] < summary["idleness_max_steps"] <= 60
    found = {t["target_id"]: t for t in run["targets"] if t["detected_s"] is not None}
    assert set(found) == set(summary["targets_found"])
    for tid, t in summary["targets_found"].items():
        assert (found[tid]["detected_step"], found[tid]["detected_by"]) == (t["step"], t["robot_id"])
    assert all(run["t_back"].values())


def test_mission_series_run_on_mission_time(
    finished: tuple[dict[str, Any], Path], reviewed: dict[str, Any]
) -> None:
    """The stepped clock's ticks, not the wall clock: the series starts at step 0 with the
    robots' start cell visited, whatever the processes spent starting, and ends at the last
    step; coverage never falls and idleness never exceeds the steps elapsed."""
    summary, run = finished[0], reviewed
    series = run["series"]
    steps = [s["step"] for s in series]
    assert steps == list(range(61))  # one sample per step (default interval 1)
    assert series[0]["coverage"] == 1 / 36 and series[0]["t_s"] > 0  # start-up took log time
    coverages = [s["coverage"] for s in series]
    assert coverages == sorted(coverages) and coverages[-1] == summary["coverage"]
    assert all(s["idleness_max_steps"] <= s["step"] for s in series)


def test_mission_logs_draw_and_export(finished: tuple[dict[str, Any], Path], tmp_path: Path) -> None:
    _, out_dir = finished
    proc = run_review("map", str(out_dir), "-o", str(tmp_path / "map.png"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "map.png").read_bytes()[:8] == PNG
    proc = run_review("plot", str(out_dir), "-o", str(tmp_path / "plots"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "plots" / "idleness.png").read_bytes()[:8] == PNG
    proc = run_review("map", str(out_dir), "--source", "node", "-o", str(tmp_path / "n.png"))
    assert proc.returncode == 0, proc.stderr
    proc = run_review("export", str(out_dir), "-o", str(tmp_path / "csv"))
    assert proc.returncode == 0, proc.stderr
    rows = (tmp_path / "csv" / "exchanges.csv").read_text().splitlines()
    assert len(rows) > 1


def test_the_runners_summary_takes_no_series_and_the_same_final_numbers(
    finished: tuple[dict[str, Any], Path],
) -> None:
    """The mission runner prints no series, so it samples none (``max_samples=0``): a sample
    is a pass over the grid, about a thousand of them in a mission of 2000 steps."""
    run = mission_run(sorted(finished[1].glob("**/*.mcap")), processes=("robot",))
    full, final_only = analyse(run), analyse(run, max_samples=0)
    assert len(full.series) == 61 and [s.step for s in final_only.series] == [60]
    assert final_only.final is not None and full.final is not None
    for key in ("step", "coverage", "mse", "idleness_mean_steps", "idleness_max_steps"):
        assert getattr(final_only.final, key) == getattr(full.final, key), key
    assert final_only.idleness is not None and full.idleness is not None
    assert final_only.idleness.mean_steps == full.idleness.mean_steps
    assert final_only.swarm == full.swarm and final_only.targets == full.targets
