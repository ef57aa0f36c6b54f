"""The summary ``swarm-sim mission`` prints, from what its processes recorded (MCAP), by the one
analysis of recordings that ``swarm-review summary`` also runs (:mod:`review.analysis`):
coverage from the robots' deposits (ground truth, docs/SPEC.md semantics 8), exchanges, refusals,
bytes and latency from the robots' ExchangeRecords, targets from their detections, and the
long-run idleness of the cells."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pheromone.grid import Grid
from review.analysis import analyse
from review.errors import EmptyLog
from review.reader import Run, open_log

log = logging.getLogger(__name__)


def robot_records(path: Path, kinds: set[str]) -> Iterator[tuple[str, dict[str, Any], int]]:
    """``(kind, record as dict, log_time_ns)`` of a recording's robot topics of ``kinds``; a
    file cut short by a killed process is read up to its last complete chunk (for tests that
    check raw records, e.g. the exactly-once oracle)."""
    for message in open_log(path).messages():
        parts = message.topic.split("/")
        if len(parts) == 4 and parts[1] == "robot" and parts[3] in kinds:
            yield parts[3], json.loads(message.data), message.log_time_ns


def mission_run(recordings: list[Path], processes: tuple[str, ...] = ("robot", "node")) -> Run:
    """The recordings of one mission's ``processes`` as one :class:`~review.reader.Run`; a
    file that holds no message (its process died before its first flush) is left out, with
    a warning."""
    files = []
    for path in recordings:
        try:
            log_file = open_log(path)
        except EmptyLog as exc:
            log.warning("%s", exc)
            continue
        if log_file.mission.process in processes:
            files.append(log_file)
    if not files:
        raise ValueError(f"no recordings of {' or '.join(processes)} processes to summarise")
    names = sorted({f.mission.mission for f in files})
    if len(names) > 1:
        raise ValueError(f"recordings of several missions: {', '.join(names)}")
    return Run(mission=names[0], config_doc=files[0].mission.mission_config, files=files)


def summarize(recordings: list[Path], grid: Grid, start: tuple[int, int]) -> dict[str, Any]:
    """The numbers ``swarm-sim mission`` prints; ``start``, the robots' start cell, counts as
    visited at step 0 (as in the batch simulator). ``idleness_mean_steps`` and
    ``idleness_max_steps`` are the average and the worst idleness over the mission
    (:mod:`review.idleness`)."""
    run = mission_run(recordings, processes=("robot",))  # every number here is the robots'
    if run.config.grid.shape != grid.shape:
        raise ValueError(
            f"the recordings' mission grid is {run.config.grid.shape}, the runner's {grid.shape}"
        )
    result = analyse(run, start_cell=start, max_samples=0)  # no series is printed
    swarm, final, idle = result.swarm, result.final, result.idleness
    assert final is not None and idle is not None  # the start cell is a visit
    nan = math.nan
    return {
        "coverage": final.coverage,
        "steps": result.steps,
        "exchanges": swarm.exchanges,
        "exchanges_ok": swarm.ok,
        "refusals": swarm.refused,
        "errors": swarm.errors,
        "timeouts": swarm.timeouts,
        "bytes_up_mean": swarm.bytes_up_mean,
        "bytes_down_mean": swarm.bytes_down_mean,
        "latency_p50_s": nan if swarm.latency_p50_s is None else swarm.latency_p50_s,
        "latency_p99_s": nan if swarm.latency_p99_s is None else swarm.latency_p99_s,
        "idleness_mean_steps": idle.mean_steps,
        "idleness_max_steps": idle.max_steps,
        "targets_found": {
            t.target_id: {"step": t.detected_step, "robot_id": t.detected_by}
            for t in result.targets
            if t.detected_step is not None
        },
    }
