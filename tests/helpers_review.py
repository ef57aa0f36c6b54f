"""Shared pieces for the recording and review tests: one record of every kind, and running the
real ``swarm-review`` as a subprocess."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Literal

import numpy as np
from helpers_procs import dies_with_us
from helpers_synthetic import EPOCH_NS, mission_doc
from pydantic import BaseModel

from protocol.config import load_mission
from protocol.foxglove_records import map_grid
from protocol.records import (
    DecisionRecord,
    DepositRecord,
    DetectionRecord,
    ExchangeRecord,
    FixRecord,
    MapVersionRecord,
    MissionRecord,
    ReplicationRecord,
    StateRecord,
    TargetRecord,
    TBackRecord,
    WaypointRecord,
)


def one_of_each(process: Literal["robot", "node"] = "robot", pid: str = "r1") -> list[tuple[str, BaseModel]]:
    """``(kind, record)`` for every record kind, the MissionRecord first."""
    doc = mission_doc()
    grid = load_mission(doc).grid
    values = grid.initial_map()
    values[3, 4] = 2.5
    return [
        (
            "mission",
            MissionRecord(
                process=process,
                process_id=pid,
                mission="synthetic",
                mission_config=doc,
                started_unix_s=EPOCH_NS / 1e9,
            ),
        ),
        (
            "fix",
            FixRecord(
                robot_id=pid,
                x_m=1.5,
                y_m=-2.0,
                depth_m=3.0,
                accuracy_m=5.0,
                age_s=0.2,
                source="gps",
                trusted=False,
            ),
        ),
        (
            "waypoint",
            WaypointRecord(robot_id=pid, step=3, state="visit", cell_i=2, cell_j=5, x_m=15.0, y_m=45.0),
        ),
        (
            "decision",
            DecisionRecord(
                robot_id=pid,
                step=3,
                law="global",
                cell_i=2,
                cell_j=5,
                p_local=[None, 1.0, 0.0, 2.0, 0.0, 0.0, None, 1.0, 3.0],
                p_global=[0.5] * 9,
                chosen=2,
            ),
        ),
        (
            "state",
            StateRecord(robot_id=pid, step=3, state_from="search", state_to="visit", reason="t_back reached"),
        ),
        ("deposit", DepositRecord(robot_id=pid, step=3, cell_i=2, cell_j=5, k=1.0)),
        ("t_back", TBackRecord(robot_id=pid, report=1, p_back=0.25, k=-1, t_back=float("inf"))),
        ("detection", DetectionRecord(robot_id=pid, target_id="t1", x_m=1.0, y_m=2.0, step=4)),
        (
            "exchange",
            ExchangeRecord(
                side="robot",
                robot_id=pid,
                node_id="n1",
                exchange_id="e1",
                outcome="error",
                reason="bad delta",
                request={"delta": {"cells": [[1, 2]], "values": [1.0]}},
                reply={"error": "negative value", "field": "values[0]"},
                bytes_up=40,
                bytes_down=30,
                latency_s=0.05,
                map_version=7,
            ),
        ),
        (
            "exchange",
            ExchangeRecord(
                side="node",
                robot_id=pid,
                node_id="n1",
                exchange_id="e2",
                outcome="timeout",
                request={},
                reply=None,
                bytes_up=2,
                bytes_down=0,
            ),
        ),
        (
            "replication",
            ReplicationRecord(
                node_id="n1", peer_id="n2", direction="sent", delta_ids=["r1/1", "r1/2"], bytes=900
            ),
        ),
        (
            "map_version",
            MapVersionRecord(node_id="n1", version=7, deltas_applied=3, robots_seen=["r1"], targets=1),
        ),
        (
            "target",
            TargetRecord(
                node_id="n1",
                target_id="t1",
                x_m=1.0,
                y_m=2.0,
                reported_by=["r1"],
                first_detected_step=4,
            ),
        ),
        ("map", map_grid(values, grid, EPOCH_NS)),
    ]


def grid_of_each() -> np.ndarray:
    values = load_mission(mission_doc()).grid.initial_map()
    values[3, 4] = 2.5
    return values


def run_review(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """The real ``swarm-review`` (``python -m review.cli``) with ``args``."""
    return subprocess.run(
        [sys.executable, "-m", "review.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


SYNTHETIC = Path(__file__).with_name("helpers_synthetic.py")
PNG = b"\x89PNG\r\n\x1a\n"


def killed_recording(directory: Path) -> tuple[Path, int]:
    """Start ``helpers_synthetic.py record-loop``, wait until it says it flushed 500 deposits,
    SIGKILL it; return (its file, the deposits it had flushed)."""
    proc = subprocess.Popen(
        [sys.executable, str(SYNTHETIC), "record-loop", str(directory)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True, preexec_fn=dies_with_us(),
    )
    assert proc.stdout is not None
    try:
        flushed = 0
        for line in proc.stdout:  # readiness: the child says what it has flushed
            flushed = int(line.split()[1])
            if flushed >= 500:
                break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    (path,) = Path(directory).glob("killed_robot-r1_*.mcap")
    return path, flushed


def peak_rss_mb(*args: str) -> tuple[int, float, str]:
    """Run ``swarm-review ARGS`` and return (exit code, its own peak RSS in MB, stderr)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "review.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stderr.close()
    return proc.returncode, usage.ru_maxrss / 1024, err
