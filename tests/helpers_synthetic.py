"""Synthetic mission logs for tests and load checks: a small swarm on a rectangle, recorded by
one :class:`~runtime.recording.Recorder` per robot and per node, exactly as the real processes
do (same record models and topics), with a simulated clock of one step per ``step_s``.

The robots here are a cheap stand-in (greedy on the true deposit map, then straight to the
nearest node), not the paper's laws: the point is the log format and the ground truth
(:class:`SyntheticTruth`) that review must reproduce.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from pheromone.grid import NEIGHBOUR_OFFSETS
from pheromone.metrics import coverage, idleness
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
    topic,
)
from runtime.recording import Recorder

EPOCH_NS = 1_760_000_000 * 1_000_000_000

Process = Literal["robot", "node"]
FsmState = Literal["search", "visit", "report"]
Outcome = Literal["ok", "refused", "error", "timeout"]


@dataclass
class SyntheticTruth:
    """What the generator knows, for tests to compare review against."""

    paths: list[Path]
    coverage: float
    deposits: int
    exchanges: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per robot: ok / refused / error counts (robot side)."""
    targets_found: list[str] = field(default_factory=list)
    end_s: float = 0.0
    pheromone: np.ndarray | None = None
    last_step: int = 0
    idleness_average_steps: float = 0.0
    """Time-average over steps [0, last_step] of the mean idleness over cells: visits come at
    whole steps, so it is the mean of the idleness after each step s < last_step, plus 1/2."""
    idleness_worst_steps: float = 0.0
    """The longest any cell waited for a visit, in steps (never visited: since step 0)."""


def mission_doc(
    mission: str = "synthetic",
    width_cells: int = 20,
    height_cells: int = 20,
    cell_m: float = 10.0,
    nodes: int = 4,
    law: str = "local",
    georeferenced: bool = True,
) -> dict:
    """A rectangle mission with a sqrt(K) x sqrt(K) lattice of nodes (docs/SPEC.md, item 2)."""
    s = math.isqrt(nodes)
    w, h = width_cells * cell_m, height_cells * cell_m
    node_specs = [
        {
            "id": f"n{a * s + b + 1}",
            "x_m": (math.floor(width_cells / s * a + width_cells / (2 * s)) + 0.5) * cell_m,
            "y_m": (math.floor(height_cells / s * b + height_cells / (2 * s)) + 0.5) * cell_m,
        }
        for a in range(s)
        for b in range(s)
    ]
    doc = {
        "mission": mission,
        "aoi": [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]],
        "cell_m": cell_m,
        "margin_m": cell_m,
        "nodes": node_specs,
        "gate_radius_m": cell_m,
        "law": law,
        "t_back": "dynamic",
    }
    if georeferenced:
        doc["origin"] = {"lat_deg": 41.934899, "lon_deg": 123.653555}
    return doc


def process_recorder(
    directory: Path, doc: dict, kind: Process, pid: str, *, start_s: float = 0.0, **options: Any
) -> Recorder:
    """The recorder of one process of ``doc``'s mission, started ``start_s`` after
    :data:`EPOCH_NS`, its MissionRecord written (review reads a file from it)."""
    started_unix_s = EPOCH_NS / 1e9 + start_s
    rec = Recorder.for_process(directory, doc["mission"], kind, pid, start_unix_s=started_unix_s, **options)
    rec.record(
        topic(kind, pid, "mission"),
        MissionRecord(
            process=kind,
            process_id=pid,
            mission=doc["mission"],
            mission_config=doc,
            started_unix_s=started_unix_s,
        ),
        log_time_ns=EPOCH_NS + int(start_s * 1e9),
    )
    return rec


def generate(
    directory: Path,
    *,
    robots: int = 3,
    steps: int = 200,
    doc: dict | None = None,
    seed: int = 0,
    step_s: float = 1.0,
    t_back: int = 30,
    refuse_every: int = 7,
    targets: int = 2,
    map_every: int = 50,
    payload_cells: int = 0,
    recorder_options: dict | None = None,
) -> SyntheticTruth:
    """Write one MCAP per robot and per node under ``directory``; return the ground truth.

    :param payload_cells: pad each exchange request with this many extra delta entries (a
        large upload), to make big logs quickly.
    """
    doc = doc or mission_doc()
    cfg = load_mission(doc)
    grid = cfg.grid
    rng = np.random.default_rng(seed)
    opts: dict[str, Any] = {"flush_interval_s": None, "fsync": False} | (recorder_options or {})
    acc = grid.accessible
    truth_map = grid.initial_map()
    visited = np.zeros(grid.shape, dtype=bool)
    node_cells = cfg.node_cells
    interior = np.argwhere(acc)
    target_cells = {
        f"t{k + 1}": tuple(int(v) for v in interior[rng.integers(len(interior))]) for k in range(targets)
    }
    found: dict[str, str] = {}
    reported: set[str] = set()

    def t_ns(step: int, frac: float = 0.0) -> int:
        return EPOCH_NS + int((step + frac) * step_s * 1e9)

    recorders: dict[tuple[str, str], Recorder] = {}
    processes: list[tuple[Process, str]] = [("robot", f"r{k + 1}") for k in range(robots)]
    processes += [("node", n.id) for n in cfg.nodes]
    for kind, pid in processes:
        recorders[(kind, pid)] = process_recorder(directory, doc, kind, pid, **opts)

    centre = (grid.shape[0] // 2, grid.shape[1] // 2)
    pos = [centre for _ in range(robots)]
    visited[centre] = True  # the start: visited without a deposit, as the agent does
    last_step = np.full(grid.shape, -1.0)  # brute-force idleness: last visit, -1 for never
    last_step[centre] = 0
    worst_gap = 0.0
    idle_after_step: list[float] = []
    cx, cy = (float(v) for v in grid.centre_of(*centre))
    for r in range(robots):
        recorders[("robot", f"r{r + 1}")].record(
            topic("robot", f"r{r + 1}", "fix"),
            FixRecord(
                robot_id=f"r{r + 1}",
                x_m=cx,
                y_m=cy,
                depth_m=2.0,
                accuracy_m=2.0,
                age_s=0.1,
                source="sim",
                trusted=True,
            ),
            log_time_ns=t_ns(0),
        )
    state: list[FsmState] = ["search"] * robots
    counter = [0] * robots
    reports = [0] * robots
    seq = [0] * robots
    attempts = [0] * robots
    pending: list[list[tuple[int, int]]] = [[] for _ in range(robots)]
    t_back_now = [float(t_back)] * robots
    net_version = 0
    net_deltas = 0
    seen: set[str] = set()
    exchanges = {f"r{k + 1}": {"ok": 0, "refused": 0, "error": 0} for k in range(robots)}
    deposits = 0
    padding = rng.integers(0, 99, (payload_cells, 2)).tolist()  # one random upload, reused
    for step in range(steps):
        for r in range(robots):
            rid = f"r{r + 1}"
            rec = recorders[("robot", rid)]
            i, j = pos[r]
            if state[r] == "search":
                block = np.array([truth_map[i + a, j + b] for a, b in NEIGHBOUR_OFFSETS], dtype=float)
                best = np.flatnonzero(block == block.min())
                chosen = int(best[rng.integers(len(best))])
                a, b = NEIGHBOUR_OFFSETS[chosen]
                rec.record(
                    topic("robot", rid, "decision"),
                    DecisionRecord(
                        robot_id=rid,
                        step=step,
                        law=cfg.law,
                        cell_i=i,
                        cell_j=j,
                        p_local=[None if math.isinf(v) else float(v) for v in block],
                        chosen=chosen,
                    ),
                    log_time_ns=t_ns(step, 0.1),
                )
                i, j = i + int(a), j + int(b)
                counter[r] += 1
            else:
                near = node_cells[np.argmin(np.hypot(*(node_cells - np.array([i, j])).T))]
                i += int(np.sign(near[0] - i))
                j += int(np.sign(near[1] - j))
            pos[r] = (i, j)
            x, y = grid.centre_of(i, j)
            rec.record(
                topic("robot", rid, "waypoint"),
                WaypointRecord(
                    robot_id=rid,
                    step=step,
                    state=state[r],
                    cell_i=i,
                    cell_j=j,
                    x_m=float(x),
                    y_m=float(y),
                ),
                log_time_ns=t_ns(step, 0.2),
            )
            rec.record(
                topic("robot", rid, "fix"),
                FixRecord(
                    robot_id=rid,
                    x_m=float(x) + rng.normal(0, 1),
                    y_m=float(y) + rng.normal(0, 1),
                    depth_m=2.0,
                    accuracy_m=2.0,
                    age_s=0.1,
                    source="sim",
                    trusted=True,
                ),
                log_time_ns=t_ns(step, 0.5),
            )
            truth_map[i, j] += cfg.deposit_k
            visited[i, j] = True
            worst_gap = max(worst_gap, step - max(last_step[i, j], 0.0))
            last_step[i, j] = step
            deposits += 1
            pending[r].append((i, j))
            rec.record(
                topic("robot", rid, "deposit"),
                DepositRecord(robot_id=rid, step=step, cell_i=i, cell_j=j, k=cfg.deposit_k),
                log_time_ns=t_ns(step, 0.6),
            )
            for tid, cell in target_cells.items():
                if cell == (i, j) and tid not in found:
                    found[tid] = rid
                    rec.record(
                        topic("robot", rid, "detection"),
                        DetectionRecord(robot_id=rid, target_id=tid, x_m=float(x), y_m=float(y), step=step),
                        log_time_ns=t_ns(step, 0.65),
                    )
            if state[r] == "search" and counter[r] >= t_back_now[r]:
                _state(rec, rid, step, "search", "visit", t_ns(step, 0.7))
                state[r] = "visit"
            elif state[r] == "visit" and any((i, j) == tuple(c) for c in node_cells):
                node = cfg.nodes[[tuple(c) for c in node_cells].index((i, j))].id
                nrec = recorders[("node", node)]
                seq[r] += 1
                delta = {
                    "cells": [[c[0], c[1]] for c in pending[r]] + padding,
                    "values": [cfg.deposit_k] * (len(pending[r]) + payload_cells),
                }
                request = {"robot": rid, "seq": seq[r], "have_version": net_version, "delta": delta}
                attempts[r] += 1
                refused = refuse_every > 0 and attempts[r] % refuse_every == 0
                outcome: Outcome
                if refused:
                    outcome, reason = "refused", "outside the proximity gate"
                    reply = {"ok": False, "error": "refused", "reason": reason}
                    seq[r] -= 1
                else:
                    outcome, reason = "ok", ""
                    net_version += 1
                    net_deltas += 1
                    seen.add(rid)
                    reply = {"ok": True, "version": net_version, "ack": [rid, seq[r]]}
                up, down = len(json.dumps(request)), len(json.dumps(reply))
                latency = float(rng.uniform(0.01, 0.2))
                ex_id = f"{rid}-{step}"
                t0 = t_ns(step, 0.75)
                sides: tuple[tuple[Process, Recorder, int], ...] = (
                    ("node", nrec, t0 + int(latency * 0.5e9)),
                    ("robot", rec, t0 + int(latency * 1e9)),
                )
                for side, rr, lt in sides:
                    rr.record(
                        topic(side, rid if side == "robot" else node, "exchange"),
                        ExchangeRecord(
                            side=side,
                            robot_id=rid,
                            node_id=node,
                            exchange_id=ex_id,
                            outcome=outcome,
                            reason=reason,
                            request=request,
                            reply=reply,
                            bytes_up=up,
                            bytes_down=down,
                            latency_s=latency if side == "robot" else latency / 2,
                            map_version=net_version,
                        ),
                        log_time_ns=lt,
                    )
                exchanges[rid][outcome] += 1
                if refused:
                    continue
                tn = t0 + int(latency * 0.5e9)
                nrec.record(
                    topic("node", node, "map_version"),
                    MapVersionRecord(
                        node_id=node,
                        version=net_version,
                        deltas_applied=net_deltas,
                        robots_seen=sorted(seen),
                        targets=len(reported),
                    ),
                    log_time_ns=tn + 1,
                )
                for peer in cfg.nodes:
                    if peer.id != node:
                        nrec.record(
                            topic("node", node, "replication"),
                            ReplicationRecord(
                                node_id=node,
                                peer_id=peer.id,
                                direction="sent",
                                delta_ids=[f"{rid}/{seq[r]}"],
                                bytes=up,
                            ),
                            log_time_ns=tn + 2,
                        )
                        recorders[("node", peer.id)].record(
                            topic("node", peer.id, "replication"),
                            ReplicationRecord(
                                node_id=peer.id,
                                peer_id=node,
                                direction="received",
                                delta_ids=[f"{rid}/{seq[r]}"],
                                bytes=up,
                            ),
                            log_time_ns=tn + 3,
                        )
                for tid, who in found.items():
                    if who == rid and tid not in reported:
                        reported.add(tid)
                        tx, ty = grid.centre_of(*target_cells[tid])
                        nrec.record(
                            topic("node", node, "target"),
                            TargetRecord(
                                node_id=node,
                                target_id=tid,
                                x_m=float(tx),
                                y_m=float(ty),
                                reported_by=[rid],
                            ),
                            log_time_ns=tn + 4,
                        )
                pending[r].clear()
                reports[r] += 1
                p_back = float(rng.uniform(0, 1))
                t_back_now[r] = max(10.0, t_back_now[r] + rng.choice([-10.0, 10.0]))
                rec.record(
                    topic("robot", rid, "t_back"),
                    TBackRecord(robot_id=rid, report=reports[r], p_back=p_back, k=1, t_back=t_back_now[r]),
                    log_time_ns=t_ns(step, 0.9),
                )
                _state(rec, rid, step, "visit", "search", t_ns(step, 0.95))
                state[r] = "search"
                counter[r] = 0
        idle_after_step.append(idleness(last_step, acc, step)[0])
        if map_every and step % map_every == 0:
            for n in cfg.nodes:
                recorders[("node", n.id)].record(
                    topic("node", n.id, "map"),
                    map_grid(truth_map, grid, t_ns(step, 0.99)),
                    log_time_ns=t_ns(step, 0.99),
                )
    paths: list[Path] = []
    for rec in recorders.values():
        rec.close()
        paths.extend(rec.paths)
    return SyntheticTruth(
        paths=paths,
        coverage=coverage(visited, acc),
        deposits=deposits,
        exchanges=exchanges,
        targets_found=sorted(reported),
        end_s=(steps - 1 + 0.99) * step_s,
        pheromone=truth_map,
        last_step=steps - 1,
        idleness_average_steps=float(np.mean(idle_after_step[: steps - 1])) + 0.5 if steps > 1 else 0.0,
        idleness_worst_steps=max(worst_gap, steps - 1 - float(np.maximum(last_step[acc], 0).min())),
    )


def _state(rec: Recorder, rid: str, step: int, a: str, b: str, t: int) -> None:
    rec.record(
        topic("robot", rid, "state"),
        StateRecord(robot_id=rid, step=step, state_from=a, state_to=b),
        log_time_ns=t,
    )


def record_loop(directory: Path, flush_every: int = 50) -> None:
    """Record forever as a robot would, printing ``flushed <n>`` after each explicit flush
    (a readiness signal for the SIGKILL test): the file must be readable up to there."""
    doc = mission_doc(mission="killed")
    rec = Recorder.for_process(directory, "killed", "robot", "r1", flush_interval_s=0.2)
    rec.record(
        topic("robot", "r1", "mission"),
        MissionRecord(
            process="robot",
            process_id="r1",
            mission="killed",
            mission_config=doc,
            started_unix_s=EPOCH_NS / 1e9,
        ),
    )
    n = 0
    while True:
        n += 1
        rec.record(
            topic("robot", "r1", "deposit"),
            DepositRecord(robot_id="r1", step=n, cell_i=1 + n % 20, cell_j=1 + n // 20 % 20, k=1.0),
        )
        if n % flush_every == 0:
            rec.flush()
            print(f"flushed {n} {rec.paths[-1]}", flush=True)


def main(argv: list[str] | None = None) -> int:
    """``python tests/helpers_synthetic.py mission DIR [--robots N --steps S ...]`` writes a
    synthetic mission; ``record-loop DIR`` records until killed (tests)."""
    import argparse

    parser = argparse.ArgumentParser(prog="helpers_synthetic.py", description=main.__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    m = sub.add_parser("mission", help="write a synthetic mission's logs")
    m.add_argument("directory", type=Path)
    m.add_argument("--robots", type=int, default=3)
    m.add_argument("--steps", type=int, default=200)
    m.add_argument("--width-cells", type=int, default=20)
    m.add_argument("--nodes", type=int, default=4)
    m.add_argument("--law", default="local")
    m.add_argument("--payload-cells", type=int, default=0)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--mission", default="synthetic")
    loop = sub.add_parser("record-loop", help="record until killed")
    loop.add_argument("directory", type=Path)
    args = parser.parse_args(argv)
    if args.command == "record-loop":
        record_loop(args.directory)
        return 0
    doc = mission_doc(
        mission=args.mission,
        width_cells=args.width_cells,
        height_cells=args.width_cells,
        nodes=args.nodes,
        law=args.law,
    )
    truth = generate(
        args.directory,
        robots=args.robots,
        steps=args.steps,
        doc=doc,
        seed=args.seed,
        payload_cells=args.payload_cells,
    )
    print(
        json.dumps(
            {
                "coverage": truth.coverage,
                "deposits": truth.deposits,
                "files": [str(p) for p in truth.paths],
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
