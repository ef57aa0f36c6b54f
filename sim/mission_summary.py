"""The summary of a simulated mission, from what its processes recorded (MCAP): coverage from
the robots' deposits (ground truth, DESIGN.md semantics 8), exchanges, refusals, bytes and
latency from the robots' ExchangeRecords, targets from their detections."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pheromone.grid import Grid
from pheromone.metrics import coverage
from review.reader import open_log


def robot_records(path: Path, kinds: set[str]):
    """``(kind, record as dict, log_time_ns)`` of a recording's robot topics of ``kinds``; a
    file cut short by a killed process is read up to its last complete chunk."""
    for message in open_log(path).messages():
        parts = message.topic.split("/")
        if len(parts) == 4 and parts[1] == "robot" and parts[3] in kinds:
            yield parts[3], json.loads(message.data), message.log_time_ns


def summarize(recordings: list[Path], grid: Grid, start: tuple[int, int]) -> dict:
    """The numbers ``swarm-sim mission`` prints; ``start``, the robots' start cell, counts as
    visited at step 0 (as in the batch simulator)."""
    visited = np.zeros(grid.shape, dtype=bool)
    visited[start] = True
    outcomes: dict[str, int] = {}
    bytes_up, bytes_down, latency = [], [], []
    found: dict[str, dict] = {}
    steps = 0
    for path in recordings:
        for kind, msg, _t in robot_records(path, {"deposit", "exchange", "detection"}):
            if kind == "deposit":
                visited[msg["cell_i"], msg["cell_j"]] = True
                steps = max(steps, msg["step"])
            elif kind == "exchange":
                outcomes[msg["outcome"]] = outcomes.get(msg["outcome"], 0) + 1
                if msg["outcome"] == "ok":
                    bytes_up.append(msg["bytes_up"])
                    bytes_down.append(msg["bytes_down"])
                    latency.append(msg["latency_s"])
            elif kind == "detection":
                t = msg["target_id"]
                if t not in found or msg["step"] < found[t]["step"]:
                    found[t] = {"step": msg["step"], "robot_id": msg["robot_id"]}
    lat = np.asarray(latency) if latency else np.full(1, np.nan)
    return {
        "coverage": coverage(visited, grid.accessible),
        "steps": steps,
        "exchanges": int(sum(outcomes.values())),
        "exchanges_ok": outcomes.get("ok", 0),
        "refusals": outcomes.get("refused", 0),
        "errors": outcomes.get("error", 0),
        "timeouts": outcomes.get("timeout", 0),
        "bytes_up_mean": float(np.mean(bytes_up)) if bytes_up else 0.0,
        "bytes_down_mean": float(np.mean(bytes_down)) if bytes_down else 0.0,
        "latency_p50_s": float(np.percentile(lat, 50)),
        "latency_p99_s": float(np.percentile(lat, 99)),
        "targets_found": dict(sorted(found.items())),
    }
