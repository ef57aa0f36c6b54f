"""Benchmark: what reading Zenoh's access-control log costs a secured node.

A real ``node-server`` with the fleet ACL (mtls) answers ``--queries`` status queries of robot
r1, one after the other, then takes as many denied queries (r1 on r2's exchange key). A node
with an ACL turns on Zenoh's trace log of the ACL's decisions (one line per message, allowed
or not) and reads it (``node_server.refusals``). Prints the status latency p50/p99 and the
node's CPU seconds per 1,000 queries of each kind; ``--baseline-src`` runs the same against a
node server from another source tree in the same run (e.g. ``git worktree add --detach
/tmp/base <commit>``).

    .venv/bin/python bench/bench_refusal_log.py --baseline-src /tmp/base
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from procfs import cpu_s

from protocol import keys
from protocol.messages import StatusRequest, encode
from runtime.fleet import FleetFile, FleetNode
from runtime.fleet_init import init_fleet
from runtime.security import open_session_or_explain
from runtime.settings import zenoh_config
from sim.mission_procs import free_port

ROOT = Path(__file__).resolve().parents[1]
M = "tbench"


def node_cpu_s(pid: int) -> float:
    cpu = cpu_s(pid)
    assert cpu is not None, "the node died"
    return cpu


def run(src: Path, queries: int) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        ep = f"tls/127.0.0.1:{free_port()}"
        init_fleet(FleetFile(mission=M, robots=["r1", "r2"], nodes=[FleetNode(id="n1", listen=[ep])]),
                   tmp / "creds", auth="mtls")
        (tmp / "mission.toml").write_text(
            f'mission = "{M}"\naoi = [[0, 0], [100, 0], [100, 100], [0, 100]]\ncell_m = 10\n'
            'nodes = [{ id = "n1", x_m = 50, y_m = 50 }]\n')
        (tmp / "node.toml").write_text(
            'node_id = "n1"\nmission_file = "mission.toml"\nfleet = ["r1", "r2"]\n'
            f'listen = ["{ep}"]\nconnect = []\nzenoh_config = "{tmp / "creds/n1/zenoh-n1.json5"}"\n'
            'state_dir = "state"\n')
        with open(tmp / "node.log", "wb") as log:
            node = subprocess.Popen([sys.executable, "-m", "node_server", "--config", str(tmp / "node.toml")],
                                    stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    cwd=src, env={**os.environ, "PYTHONPATH": str(src)},
                                    start_new_session=True)
            try:
                r1 = open_session_or_explain(
                    zenoh_config("client", [], [ep], tmp / "creds/r1/zenoh-r1.json5"), "robot r1",
                    connect_timeout_s=60)
                alive = threading.Event()
                r1.liveliness().declare_subscriber(keys.node_alive(M, "n1"), lambda s: alive.set(),
                                                   history=True)
                assert alive.wait(60), (tmp / "node.log").read_text()[-500:]
                status, payload = keys.status(M, "n1"), encode(StatusRequest(mission=M))
                for _ in range(20):  # warm up
                    list(r1.get(status, payload=payload, timeout=5))
                lat = []
                c0 = node_cpu_s(node.pid)
                for _ in range(queries):
                    t0 = time.perf_counter()
                    assert list(r1.get(status, payload=payload, timeout=5))
                    lat.append(time.perf_counter() - t0)
                c1 = node_cpu_s(node.pid)
                denied = keys.exchange(M, "n1", "r2")
                for _ in range(queries):
                    list(r1.get(denied, payload=b"{}", timeout=1))
                time.sleep(0.5)  # the node reads its log on its own thread
                c2 = node_cpu_s(node.pid)
                r1.close()
            finally:
                os.killpg(node.pid, signal.SIGTERM)
                node.wait(timeout=30)
    lat.sort()
    return {"status_p50_ms": 1000 * statistics.median(lat),
            "status_p99_ms": 1000 * lat[int(0.99 * (len(lat) - 1))],
            "cpu_s_per_1000_status": 1000 * (c1 - c0) / queries,
            "cpu_s_per_1000_denied": 1000 * (c2 - c1) / queries}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--queries", type=int, default=1000)
    p.add_argument("--baseline-src", type=Path)
    args = p.parse_args()
    out = {"this": run(ROOT, args.queries)}
    if args.baseline_src is not None:
        out["baseline"] = run(args.baseline_src.resolve(), args.queries)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
