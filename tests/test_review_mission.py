"""The logs of a real multiprocess mission (node-server and robot-agent processes over Zenoh,
``sim.mission``) reviewed by swarm-review give what the mission runner reported."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers_review import run_review

mission = pytest.importorskip("sim.mission")
scenario_mod = pytest.importorskip("sim.mission_scenario")


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("mission")
    scenario = scenario_mod.Scenario(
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
    summary = mission.MissionRunner(scenario, out).run()
    return summary, Path(summary["out_dir"])


def test_mission_logs_give_the_runners_coverage(finished) -> None:
    summary, out_dir = finished
    proc = run_review("summary", "--json", str(out_dir))
    assert proc.returncode == 0, proc.stderr
    assert "truncated" not in proc.stderr  # every process closed its file on SIGTERM
    (run,) = json.loads(proc.stdout)["runs"]
    assert run["final"]["coverage"] == summary["coverage"]
    robots = run["robots"]
    assert len(robots) == 2 and len(run["nodes"]) == 1
    assert sum(r["exchanges"] for r in robots) == summary["exchanges"]
    assert sum(r["ok"] for r in robots) == summary["exchanges_ok"]
    assert sum(r["refused"] for r in robots) == summary["refusals"]
    assert summary["exchanges_ok"] > 0
    assert {t["target_id"] for t in run["targets"] if t["detected_s"] is not None} == set(
        summary["targets_found"]
    )
    assert all(run["t_back"].values())


def test_mission_logs_draw_and_export(finished, tmp_path: Path) -> None:
    _, out_dir = finished
    proc = run_review("map", str(out_dir), "-o", str(tmp_path / "map.png"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "map.png").read_bytes()[:4] == b"\x89PNG"
    proc = run_review("map", str(out_dir), "--source", "node", "-o", str(tmp_path / "n.png"))
    assert proc.returncode == 0, proc.stderr
    proc = run_review("export", str(out_dir), "-o", str(tmp_path / "csv"))
    assert proc.returncode == 0, proc.stderr
    rows = (tmp_path / "csv" / "exchanges.csv").read_text().splitlines()
    assert len(rows) > 1
