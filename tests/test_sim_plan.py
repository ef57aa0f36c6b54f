"""swarm-sim plan: where a node may go, the geometric start, the search, the CLI's files."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pheromone.grid import rectangle_grid
from protocol.config import load_document, load_mission
from sim.batch import Setting, World
from sim.cli import main
from sim.plan import Runner, Scorer, candidate_cells, geometric_start, search

NONE = np.zeros((0, 2), dtype=np.int64)


def test_candidates_leave_out_holes_outside_no_node_areas_fixed_and_unreachable_water():
    acc = np.zeros((12, 12), dtype=bool)
    acc[1:11, 1:11] = True
    acc[6, 1:11] = False          # a wall of land ...
    acc[7:11, 1:11] = True
    acc[6, :] = False             # ... that leaves rows 7-10 unreachable from the start
    forbidden = np.zeros_like(acc)
    forbidden[1:3, 1:11] = True   # a shipping lane
    fixed = np.array([[4, 4]])
    allowed = candidate_cells(acc, (3, 3), forbidden, fixed)
    assert not (allowed & ~acc).any()
    assert not allowed[7:].any()
    assert not (allowed & forbidden).any()
    assert not allowed[4, 4]
    assert allowed[3:6, 1:11].sum() == 3 * 10 - 1


def test_the_geometric_start_on_a_square_with_four_nodes_is_the_quadrant_medoids():
    grid = rectangle_grid(10, 10)
    acc = grid.accessible
    medoids = geometric_start(acc, acc.copy(), 4)
    # interior cells 1..10 (border 0 and 11); quadrants 1-5 and 6-10, centres 3 and 8
    assert sorted(map(tuple, medoids.tolist())) == [(3, 3), (3, 8), (8, 3), (8, 8)]


def test_fixed_nodes_stay_first_and_unchanged():
    acc = rectangle_grid(10, 10).accessible
    fixed = np.array([[1, 1]])
    allowed = acc.copy()
    allowed[1, 1] = False
    medoids = geometric_start(acc, allowed, 3, fixed)
    assert medoids[0].tolist() == [1, 1]
    assert all(allowed[tuple(c)] for c in medoids[1:])


def _small(seed: int = 0) -> tuple[Scorer, np.ndarray]:
    grid = rectangle_grid(16, 16)
    world = World(grid=grid, node_cells=np.array([[2, 2], [3, 3]]), start=(9, 9))
    setting = Setting(law="global", robots=3, t_back=40, steps=150, width=16, height=16, nodes=4)
    return Scorer(setting, world, seed, 2), grid.accessible


def test_a_seeded_search_is_reproducible_and_keeps_to_allowed_cells_and_fixed_nodes():
    scorer, acc = _small()
    allowed = acc.copy()
    allowed[5:12, 5:12] = False  # no node near the start
    start = np.array([[2, 2], [3, 3]])
    allowed[2, 2] = False  # node 0 is fixed
    runs = []
    for _ in range(2):
        with Runner(scorer, workers=1) as runner:
            runs.append(search(runner, start, allowed, n_fixed=1, max_evaluations=24))
    a, b = runs
    assert a.placement.tolist() == b.placement.tolist() and a.score == b.score
    assert a.placement[0].tolist() == [2, 2]
    assert all(allowed[tuple(c)] for c in a.placement[1:])
    assert a.score >= a.start_score  # the search never accepts what its own sample rates lower
    assert a.placement[1].tolist() != [3, 3]  # a node in a corner is worth moving


@pytest.fixture
def lane_mission(tmp_path: Path) -> Path:
    path = tmp_path / "lane.toml"
    path.write_text("""# a square with an island and a shipping lane
mission = "lane"
aoi = [[0, 0], [400, 0], [400, 400], [0, 400]]
aoi_holes = [[[240, 240], [320, 240], [320, 320], [240, 320]]]
cell_m = 20
nodes = [
    { id = "c1", x_m = 30, y_m = 30, fixed = true },
    { id = "b1", x_m = 370, y_m = 370 },
]
no_node_areas = [[[0, 180], [400, 180], [400, 220], [0, 220]]]
sector_centre_m = [110, 110]
law = "global"
t_back = 60.0
""")
    return path


def test_the_plan_is_the_better_finalist_and_the_search_result_on_a_tie():
    from sim.plan import select

    class Fixed:
        def __init__(self, means):
            self.means = means

        def scores(self, placements):
            return np.array([[m, m] for m in self.means[:len(placements)]])

    a, b = np.zeros((2, 2), dtype=np.int64), np.ones((2, 2), dtype=np.int64)
    assert select(Fixed([1.0, 2.0]), {"search": a, "file": b}) == ("file", {"search": 1.0,
                                                                            "file": 2.0})
    assert select(Fixed([2.0, 2.0]), {"search": a, "geometric": b})[0] == "search"


def _not_json(name: str) -> None:
    raise AssertionError(f"{name} in the report: not JSON")


def test_a_difference_of_none_at_all_reads_as_such_not_as_nan_standard_errors():
    """The plan equal to the file's nodes differs on no world: no SE to divide by."""
    from sim.plan_cli import _difference

    assert _difference({"mean": 0.0, "sem": 0.0, "margin_se": None}) == \
        "none (the same results on every world)"
    assert _difference({"mean": 1.5, "sem": 0.5, "margin_se": 3.0}) == "+1.5000 (0.5000; +3.0 SE)"


def test_the_cli_writes_a_mission_that_loads_with_fixed_nodes_kept_and_none_in_forbidden_cells(
        lane_mission, tmp_path, capsys):
    out = tmp_path / "plan"
    rc = main(["plan", "--mission", str(lane_mission), "--nodes", "3", "--robots", "3",
               "--steps", "200", "--reps", "2", "--eval-reps", "3", "--max-evaluations", "10",
               "--workers", "1", "--out", str(out), "--json", "--seed", "4"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out, parse_constant=_not_json)
    text = (out / "mission.toml").read_text()
    assert "# a square with an island and a shipping lane" in text  # the file's lines stay
    mission = load_mission(tomllib.loads(text))
    assert [n.id for n in mission.nodes][:1] == ["c1"] and mission.nodes[0].fixed
    assert (mission.nodes[0].x_m, mission.nodes[0].y_m) == (30, 30)
    assert len(mission.nodes) == 3
    forbidden = mission.no_node_mask()
    for c in mission.node_cells:
        assert mission.grid.accessible[tuple(c)] and not forbidden[tuple(c)]
    for name in ("file", "geometric", "planned"):
        p = report["placements"][name]
        assert 0 < p["coverage"]["mean"] <= 1 and p["coverage"]["sem"] >= 0
    assert report["placements"]["file"]["vs_file"] is None
    # the plan is the better of the search's result and the start it did not take, on
    # worlds of their own: the one named, cell for cell
    chosen = report["chosen"]
    assert chosen in report["validation"] or (chosen == "search" and not report["validation"])
    if report["validation"]:
        assert max(report["validation"], key=report["validation"].get) == chosen
    if chosen != "search":
        assert report["placements"]["planned"]["cells"] == report["placements"][chosen]["cells"]
    assert (out / "plan.png").stat().st_size > 10_000
    assert "| planned |" in (out / "report.md").read_text()
    original = load_document(lane_mission)
    assert {k: v for k, v in tomllib.loads(text).items() if k != "nodes"} == \
        {k: v for k, v in original.items() if k != "nodes"}


def test_the_planned_mission_runs_unchanged_in_the_batch_simulator(lane_mission, tmp_path, capsys):
    out = tmp_path / "plan"
    assert main(["plan", "--mission", str(lane_mission), "--nodes", "2", "--robots", "2",
                 "--steps", "100", "--reps", "1", "--eval-reps", "2", "--max-evaluations", "4",
                 "--workers", "1", "--out", str(out), "--json"]) == 0
    capsys.readouterr()
    assert main(["run", "--mission", str(out / "mission.toml"), "--robots", "2", "--steps", "50",
                 "--workers", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["coverage_mean"] > 0
    # ... and as a multiprocess rehearsal: real node-servers and robot-agents over Zenoh
    from sim.mission_cli import main as mission_main

    assert mission_main(["--mission", str(out / "mission.toml"), "--robots", "2", "--steps",
                         "70", "--targets", "0", "--no-decisions", "--json",
                         "--out", str(tmp_path / "rehearsal")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["exchanges_ok"] >= 1 and summary["exchanges_ok"] == summary["exchanges"]
    assert [n["id"] for n in load_document(out / "mission.toml")["nodes"]][0] == "c1"


@pytest.mark.parametrize(("extra", "words"), [
    (["--nodes", "0"], "--nodes"),
    (["--nodes", "2", "--start", "250,250"], "start"),
])
def test_bad_input_is_one_line_and_exit_2(lane_mission, tmp_path, capsys, extra, words):
    try:
        rc = main(["plan", "--mission", str(lane_mission), "--out", str(tmp_path / "o"), *extra])
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert words in err and len(err.splitlines()) == 1


def test_a_node_in_a_no_node_area_is_refused_by_name(lane_mission, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(lane_mission.read_text().replace("x_m = 370, y_m = 370", "x_m = 100, y_m = 200"))
    with pytest.raises(Exception, match=r"nodes\[b1\].*no_node_areas\[0\]"):
        load_mission(load_document(bad))


def test_on_a_large_grid_the_geometric_start_is_computed_coarse_and_lands_on_allowed_cells():
    from sim.plan import MEDOID_CELLS, coarse_start

    side = 120
    acc = rectangle_grid(side, side).accessible.copy()
    assert acc.sum() > MEDOID_CELLS
    acc[50:70, 50:70] = False  # an island in the middle
    allowed = acc.copy()
    allowed[:, 1:10] = False  # no node along the west edge
    fixed = np.array([[100, 100]])
    medoids = coarse_start(acc, allowed, 4, fixed)
    assert medoids[0].tolist() == [100, 100]
    assert len({tuple(c) for c in medoids.tolist()}) == 4
    assert all(allowed[tuple(c)] for c in medoids[1:])
    # the three free nodes share the square with the fixed one: one near each other quadrant
    quadrants = {(int(c[0] > side // 2), int(c[1] > side // 2)) for c in medoids.tolist()}
    assert quadrants == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_the_cli_offers_every_objective_the_search_knows():
    from sim.plan import OBJECTIVES
    from sim.plan_cli import OBJECTIVE_TEXT

    assert list(OBJECTIVE_TEXT) == list(OBJECTIVES)
