"""Benchmark (not a test): swarm-station watching a simulated mission.

Prints the station's CPU time (user + system, and as a share of one core over the run) and
its peak and final memory (VmHWM, VmRSS), the telemetry bytes per robot and per node per
minute as heard on Zenoh, and the latency from each ``ok`` exchange of a robot to the first
``/station/map_version`` on the Foxglove WebSocket that includes it (median, p90, max).

    .venv/bin/python bench/bench_station.py                 # small: 6 robots, 4 nodes
    .venv/bin/python bench/bench_station.py --paper-scale   # 50 robots, 16 nodes (~7 GB)
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from procfs import cpu_s, status_mb

from protocol import keys
from review.reader import open_log
from sim.mission import PAPER_SCALE, MissionRunner
from sim.mission_procs import free_port
from sim.mission_scenario import Scenario
from station.probe import FoxgloveClient


def _proc(pid: int) -> dict[str, float]:
    cpu, mb = cpu_s(pid), status_mb(pid)
    assert cpu is not None and mb is not None, f"process {pid} is gone"
    # VmRSS counts shared pages too (libraries, Zenoh's shared-memory pools): split it
    return {"cpu_s": cpu, "hwm_mb": mb["VmHWM"], "rss_mb": mb["VmRSS"], "anon_mb": mb["RssAnon"],
            "file_mb": mb["RssFile"], "shmem_mb": mb["RssShmem"]}


def _connect(url: str, timeout_s: float = 30.0) -> FoxgloveClient:
    """The station was started with the nodes; its port opens once it has imported."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return FoxgloveClient(url)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--paper-scale", action="store_true")
    p.add_argument("--out", type=Path, default=Path("/tmp/bench_station"))
    args = p.parse_args()
    fields: dict[str, Any] = (dict(PAPER_SCALE) if args.paper_scale
                              else {"robots": 6, "nodes": 4, "steps": 300})
    scenario = Scenario(mission="bench-station", record_decisions=False, **fields)
    port = free_port()
    bytes_heard: dict[str, int] = defaultdict(int)
    lock = threading.Lock()
    parts: dict = {}

    def on_telemetry(sample) -> None:
        key = str(sample.key_expr)
        who = f"robot/{keys.id_in(key, 'robot')}" if "/robot/" in key else \
            f"node/{keys.id_in(key, 'node')}"
        with lock:
            bytes_heard[who] += len(sample.payload.to_bytes())

    def on_step(step, fleet) -> None:
        if step == 0:
            swarm = fleet.client()
            parts["subs"] = [swarm.session.declare_subscriber(
                keys.robot_telemetry(scenario.mission, keys.ANY), on_telemetry),
                swarm.session.declare_subscriber(
                keys.node_telemetry(scenario.mission, keys.ANY), on_telemetry)]
            parts["client"] = _connect(f"ws://127.0.0.1:{port}")
            parts["pid"] = fleet.procs.children["station"].popen.pid
            parts["start"] = _proc(parts["pid"])
            parts["t0"] = time.monotonic()
        if step == scenario.steps:
            parts["end"] = _proc(parts["pid"])
            parts["t1"] = time.monotonic()

    runner = MissionRunner(scenario, args.out / time.strftime("%Y%m%d-%H%M%S"), on_step=on_step,
                           station_port=port)
    # the runner starts the station after the nodes; wait for its port before step 0's client
    summary = runner.run()
    client: FoxgloveClient = parts["client"]
    client.close()
    minutes = (parts["t1"] - parts["t0"]) / 60
    start, end = parts["start"], parts["end"]
    cpu_s = end["cpu_s"] - start["cpu_s"]
    robots = [b for w, b in bytes_heard.items() if w.startswith("robot/")]
    nodes = [b for w, b in bytes_heard.items() if w.startswith("node/")]

    # latency: an ok exchange (robot side, wall clock) -> the first map_version on the WS
    # whose version is at least the one the node replied with
    shown = [(m.at_monotonic, m.data["version"]) for m in client.got("/station/map_version")]
    wall_minus_mono = time.time() - time.monotonic()
    latencies = []
    for path in runner.fleet.recordings():
        if "_robot-" not in path.name:
            continue
        for m in open_log(path).messages():
            if m.schema != "ExchangeRecord":
                continue
            ex: Any = m.decode()
            if ex.outcome != "ok" or ex.map_version is None:
                continue
            t_ex = m.log_time_ns / 1e9 - wall_minus_mono
            after = [t for t, v in shown if v >= ex.map_version and t >= t_ex]
            if after:
                latencies.append(after[0] - t_ex)
    latencies.sort()
    result = {
        "robots": scenario.robots, "nodes": scenario.nodes, "steps": scenario.steps,
        "run_s": round(parts["t1"] - parts["t0"], 1),
        "station_cpu_s": round(cpu_s, 1),
        "station_cpu_share_of_one_core": round(cpu_s / (parts["t1"] - parts["t0"]), 3),
        "station_rss_at_first_tick_mb": round(start["rss_mb"], 1),
        "station_peak_rss_mb": round(end["hwm_mb"], 1), "station_rss_mb": round(end["rss_mb"], 1),
        "station_rss_anon_file_shmem_mb": [round(end[k], 1) for k in ("anon_mb", "file_mb",
                                                                      "shmem_mb")],
        "telemetry_bytes_per_robot_per_min": round(statistics.median(robots) / minutes) if robots else 0,
        "telemetry_bytes_per_node_per_min": round(statistics.median(nodes) / minutes) if nodes else 0,
        "exchange_to_ws_map_latency_s": {
            "n": len(latencies),
            "p50": round(statistics.median(latencies), 2) if latencies else None,
            "p90": round(latencies[int(0.9 * (len(latencies) - 1))], 2) if latencies else None,
            "max": round(latencies[-1], 2) if latencies else None},
        "ws_messages": {t: len(client.messages[t]) for t in sorted(client.messages)
                        if t.startswith("/station/")},
        "coverage": summary["coverage"], "converged": summary["converged"],
    }
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
