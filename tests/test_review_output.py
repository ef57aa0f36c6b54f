"""What the analysis of recordings prints, pinned byte for byte: ``swarm-review summary`` as
JSON and as text, and the summary ``swarm-sim mission`` prints, of a few small recorded runs
that between them hold every kind of record, a file cut short, a run whose coverage comes
from waypoints and one with no visits at all. Other tools read the JSON; a change of a key,
of the order of keys or of a number's formatting is a change of format, and shows here.

The recordings are written here, the same bytes every time; the expected outputs are in
``tests/pinned/``, with the recordings' directory written as ``<DIR>``. After a change meant
to alter an output, ``python tests/test_review_output.py`` writes them anew (then read the
difference before committing it).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path

from helpers_review import one_of_each
from helpers_synthetic import EPOCH_NS, generate, mission_doc, process_recorder

from protocol.config import load_mission
from protocol.records import (
    ExchangeRecord,
    FixRecord,
    MapVersionRecord,
    WaypointRecord,
    topic,
)
from review.cli import main
from sim.mission_summary import summarize

PINNED = Path(__file__).with_name("pinned")
MISSION = "pinned"
#: Kinds of :func:`helpers_review.one_of_each` a node records; the robot records the others.
NODE_KINDS = {"replication", "map_version", "target", "map"}
#: Chunks as the records come, not as the wall clock runs: the same bytes every time.
QUIET = {"flush_interval_s": None}


def record_runs(directory: Path) -> list[Path]:
    """Write the runs under ``directory``; return the robots' recordings of the mission that
    ``swarm-sim mission``'s summary is taken of."""
    doc = mission_doc(mission=MISSION, width_cells=12, height_cells=10, nodes=1)
    truth = generate(
        directory / "mission", robots=2, steps=40, seed=5, doc=doc, t_back=8, map_every=10, refuse_every=2
    )
    robots = [p for p in truth.paths if "_robot-" in p.name]
    # a second mission, of the same robots, whose last file a killed process left cut short
    cut_dir = directory / "cut"
    cut_doc = mission_doc(mission="cut", width_cells=8, height_cells=8, nodes=1)
    options = {"chunk_size_bytes": 2048}
    generate(cut_dir, robots=2, steps=16, seed=6, doc=cut_doc, t_back=6, recorder_options=options)
    cut = next(cut_dir.glob("*_robot-r2_*.mcap"))
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    # every kind of record once, from one robot and one node (an infinite t_back among them)
    each = directory / "each"
    records = one_of_each()
    robot = process_recorder(each, mission_doc(), "robot", "r1", start_s=100.0, **QUIET)
    node = process_recorder(each, mission_doc(), "node", "n1", start_s=100.5, **QUIET)
    for k, (kind, record) in enumerate(records[1:]):
        at = EPOCH_NS + int((101 + k) * 1e9)
        if kind in NODE_KINDS or (isinstance(record, ExchangeRecord) and record.side == "node"):
            node.record(topic("node", "n1", kind), record, log_time_ns=at)
        else:
            robot.record(topic("robot", "r1", kind), record, log_time_ns=at)
    robot.close()
    node.close()
    # a robot that records waypoints and no deposit: coverage from its waypoints
    wp_doc = mission_doc(mission="waypoints", nodes=1)
    wp = process_recorder(directory / "waypoints", wp_doc, "robot", "w1", start_s=200.0, **QUIET)
    wp_grid = load_mission(wp_doc).grid
    cx, cy = (float(v) for v in wp_grid.centre_of(5, 5))
    wp.record(
        topic("robot", "w1", "fix"),
        FixRecord(
            robot_id="w1", x_m=cx, y_m=cy, depth_m=1.0, accuracy_m=1.0, age_s=0.0, source="sim", trusted=True
        ),
        log_time_ns=EPOCH_NS + int(200.5e9),
    )
    for step in range(1, 9):
        i, j = 5 + step % 3, 5 + step // 3
        x, y = (float(v) for v in wp_grid.centre_of(i, j))
        wp.record(
            topic("robot", "w1", "waypoint"),
            WaypointRecord(robot_id="w1", step=step, state="search", cell_i=i, cell_j=j, x_m=x, y_m=y),
            log_time_ns=EPOCH_NS + int((201 + 0.7 * step) * 1e9),
        )
    wp.close()
    # a node alone: no visit, no coverage
    quiet_doc = mission_doc(mission="quiet", nodes=1)
    quiet = process_recorder(directory / "quiet", quiet_doc, "node", "n1", start_s=300.0, **QUIET)
    quiet.record(
        topic("node", "n1", "map_version"),
        MapVersionRecord(node_id="n1", version=0, deltas_applied=0, robots_seen=[], targets=0),
        log_time_ns=EPOCH_NS + int(301e9),
    )
    quiet.close()
    return robots


def _review(*args: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(list(args)) == 0
    return out.getvalue()


def outputs(directory: Path) -> dict[str, str]:
    """The pinned outputs of the runs under ``directory``, by file name in ``tests/pinned``."""
    robots = record_runs(directory)
    grid = load_mission(mission_doc(mission=MISSION, width_cells=12, height_cells=10, nodes=1)).grid
    centre = (grid.shape[0] // 2, grid.shape[1] // 2)
    texts = {
        "review_summary.json": _review("summary", "--json", str(directory)),
        "review_summary_every_4_steps.json": _review(
            "summary", "--json", "--sample-steps", "4", str(directory / "mission")
        ),
        "review_summary.txt": _review("summary", str(directory)),
        "mission_summary.json": json.dumps(summarize(robots, grid, centre), indent=1) + "\n",
    }
    return {name: text.replace(str(directory), "<DIR>") for name, text in texts.items()}


def test_outputs_are_as_pinned(tmp_path: Path) -> None:
    for name, text in outputs(tmp_path).items():
        assert text == (PINNED / name).read_text(), f"{name} differs from tests/pinned/{name}"


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        PINNED.mkdir(exist_ok=True)
        for name, text in outputs(Path(tmp)).items():
            (PINNED / name).write_text(text)
            print(PINNED / name, file=sys.stderr)
