"""``swarm-review export``: CSV tables written while the logs stream by (bounded memory).

- ``exchanges.csv``: one row per ExchangeRecord, both sides, with the request and reply as
  compact JSON (lossless: the wire messages as recorded).
- ``tracks.csv``: one row per FixRecord and WaypointRecord.
- ``targets.csv``: one row per DetectionRecord (robot) and TargetRecord (node registry).
"""

from __future__ import annotations

import csv
import json
from contextlib import ExitStack
from pathlib import Path

from protocol.records import (
    DetectionRecord,
    ExchangeRecord,
    FixRecord,
    TargetRecord,
    WaypointRecord,
)
from review.errors import ReviewError
from review.reader import Run

COLUMNS = {
    "exchanges": [
        "mission",
        "t_s",
        "log_time_ns",
        "process",
        "side",
        "robot_id",
        "node_id",
        "exchange_id",
        "outcome",
        "reason",
        "bytes_up",
        "bytes_down",
        "latency_s",
        "map_version",
        "request",
        "reply",
    ],
    "tracks": [
        "mission",
        "t_s",
        "log_time_ns",
        "robot_id",
        "kind",
        "x_m",
        "y_m",
        "depth_m",
        "accuracy_m",
        "trusted",
        "source",
        "step",
        "state",
        "cell_i",
        "cell_j",
    ],
    "targets": [
        "mission",
        "t_s",
        "log_time_ns",
        "event",
        "target_id",
        "process",
        "x_m",
        "y_m",
        "step",
        "reported_by",
    ],
}


def export_runs(runs: list[Run], out_dir: Path) -> dict[str, int]:
    """Write the three CSV files into ``out_dir``; returns the row count of each."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReviewError(f"{out_dir}: cannot create the output directory: {exc.strerror}") from None
    counts = dict.fromkeys(COLUMNS, 0)
    with ExitStack() as stack:
        writers = {}
        for name, cols in COLUMNS.items():
            path = out_dir / f"{name}.csv"
            try:
                f = stack.enter_context(open(path, "w", newline=""))
            except OSError as exc:
                raise ReviewError(f"{path}: cannot write: {exc.strerror}") from None
            writers[name] = csv.DictWriter(f, fieldnames=cols)
            writers[name].writeheader()
        for run in runs:
            for msg in run.messages():
                if msg.schema not in _KINDS:
                    continue
                rec = msg.decode()
                base = {
                    "mission": run.mission,
                    "t_s": f"{run.seconds(msg.log_time_ns):.6f}",
                    "log_time_ns": msg.log_time_ns,
                }
                table, row = _row(rec, msg.file.process)
                writers[table].writerow(base | row)
                counts[table] += 1
    return counts


_KINDS = {"ExchangeRecord", "FixRecord", "WaypointRecord", "DetectionRecord", "TargetRecord"}


def _row(rec, process: str) -> tuple[str, dict]:
    if isinstance(rec, ExchangeRecord):
        return "exchanges", {
            "process": process,
            "side": rec.side,
            "robot_id": rec.robot_id,
            "node_id": rec.node_id,
            "exchange_id": rec.exchange_id,
            "outcome": rec.outcome,
            "reason": rec.reason,
            "bytes_up": rec.bytes_up,
            "bytes_down": rec.bytes_down,
            "latency_s": "" if rec.latency_s is None else rec.latency_s,
            "map_version": "" if rec.map_version is None else rec.map_version,
            "request": json.dumps(rec.request, separators=(",", ":")),
            "reply": "" if rec.reply is None else json.dumps(rec.reply, separators=(",", ":")),
        }
    if isinstance(rec, FixRecord):
        return "tracks", {
            "robot_id": rec.robot_id,
            "kind": "fix",
            "x_m": rec.x_m,
            "y_m": rec.y_m,
            "depth_m": rec.depth_m,
            "accuracy_m": rec.accuracy_m,
            "trusted": rec.trusted,
            "source": rec.source,
        }
    if isinstance(rec, WaypointRecord):
        return "tracks", {
            "robot_id": rec.robot_id,
            "kind": "waypoint",
            "x_m": rec.x_m,
            "y_m": rec.y_m,
            "step": rec.step,
            "state": rec.state,
            "cell_i": rec.cell_i,
            "cell_j": rec.cell_j,
        }
    if isinstance(rec, DetectionRecord):
        return "targets", {
            "event": "detected",
            "target_id": rec.target_id,
            "process": process,
            "x_m": rec.x_m,
            "y_m": rec.y_m,
            "step": rec.step,
        }
    assert isinstance(rec, TargetRecord)
    return "targets", {
        "event": "registered",
        "target_id": rec.target_id,
        "process": process,
        "x_m": rec.x_m,
        "y_m": rec.y_m,
        "step": "" if rec.first_detected_step is None else rec.first_detected_step,
        "reported_by": " ".join(rec.reported_by),
    }
