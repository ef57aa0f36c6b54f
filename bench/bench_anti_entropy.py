"""Benchmark of the nodes' anti-entropy: what its rounds cost, and how late replication is.

``idle``: the paper-scale mission's 16 node servers, no robot, on their ring of links; once
every node is alive and settled, their summed CPU (cores) over ``--seconds`` and the sync
queries they asked (``StatusReply.sync_asked``): with no delta to push, that is the rounds.

``lag OUT_DIR ...``: from a finished mission's recordings (``swarm-sim mission --out``), for
every delta and every node other than the one that applied it first, the time from that
node's replication ``sent`` record to the peer's ``received`` record (by push or by a sync
answer, whichever came first): p50, p99, the largest, how many came later than 1 s.

    .venv/bin/python bench/bench_anti_entropy.py idle
    .venv/bin/python bench/bench_anti_entropy.py idle --anti-entropy-s 1000   # rounds off
    .venv/bin/python bench/bench_anti_entropy.py lag runs/mission/20260101-120000

A benchmark prints numbers; it asserts nothing. On a shared machine compare against a base
tree run in turn with this one (docs/PERFORMANCE.md, "The nodes' anti-entropy").
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

try:  # the tree on the path (PYTHONPATH=. in another checkout: that one), else this one
    import sim.mission
except ImportError:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from procfs import cpu_s  # noqa: E402  (bench/ is the script's directory)

from sim.mission import PAPER_SCALE  # noqa: E402
from sim.mission_fleet import Fleet  # noqa: E402
from sim.mission_scenario import Scenario  # noqa: E402


def idle(seconds: float, anti_entropy_s: float | None) -> None:
    sc = Scenario(mission="idle-nodes", width_cells=PAPER_SCALE["width_cells"],
                  height_cells=PAPER_SCALE["height_cells"], nodes=PAPER_SCALE["nodes"],
                  robots=PAPER_SCALE["robots"], steps=10)
    settings: dict[str, Any] = {} if anti_entropy_s is None else {"anti_entropy_s": anti_entropy_s}
    with tempfile.TemporaryDirectory(prefix="bench-anti-entropy-") as tmp:
        fleet = Fleet(sc, Path(tmp))
        try:
            for node in sc.node_ids:
                fleet.start_node(node, **settings)
            client = fleet.client()
            client.wait_alive("node", sc.node_ids, timeout_s=120, procs=fleet.procs)
            time.sleep(10.0)  # past the start-up's imports and first links
            pids = [fleet.procs.children[n].popen.pid for n in sc.node_ids]
            asked0 = sum(client.status(n).sync_asked for n in sc.node_ids)
            cpu0, t0 = sum(cpu_s(p) or 0.0 for p in pids), time.monotonic()
            time.sleep(seconds)
            cpu1, t1 = sum(cpu_s(p) or 0.0 for p in pids), time.monotonic()
            asked1 = sum(client.status(n).sync_asked for n in sc.node_ids)
        finally:
            fleet.close(grace_s=5.0)
    tree = Path(sim.mission.__file__).parents[1]
    print(f"{tree}: {len(pids)} idle nodes, {(cpu1 - cpu0) / (t1 - t0):.3f} cores, "
          f"{(asked1 - asked0) / (t1 - t0):.1f} sync queries a second "
          f"(load average {os.getloadavg()[0]:.1f})")


def lag(out_dir: Path) -> None:
    from protocol.records import ReplicationRecord
    from review.reader import open_log

    sent: dict[str, int] = {}
    received: dict[tuple[str, str], int] = {}
    for path in sorted(out_dir.glob("**/*node-*.mcap")):
        for m in open_log(path).messages():
            if not m.topic.endswith("/replication"):
                continue
            rec = m.decode()
            if not isinstance(rec, ReplicationRecord):
                continue
            for d in rec.delta_ids:
                if rec.direction == "sent":
                    sent.setdefault(d, m.log_time_ns)
                else:
                    received.setdefault((d, rec.node_id), m.log_time_ns)
    lags = sorted((t - sent[d]) / 1e9 for (d, _), t in received.items() if d in sent)
    if not lags:
        print(f"{out_dir}: no replication records")
        return
    n = len(lags)
    print(f"{out_dir}: {len(sent)} deltas, {n} receipts at peers; lag p50 "
          f"{lags[n // 2] * 1e3:.0f} ms, p99 {lags[min(n - 1, int(n * 0.99))] * 1e3:.0f} ms, "
          f"max {lags[-1]:.2f} s, {sum(x > 1.0 for x in lags)} later than 1 s")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    i = sub.add_parser("idle", help="16 idle node servers: CPU and sync queries a second")
    i.add_argument("--seconds", type=float, default=30.0)
    i.add_argument("--anti-entropy-s", type=float, help="the nodes' round period (default theirs)")
    lg = sub.add_parser("lag", help="replication lag from missions' recordings")
    lg.add_argument("out_dirs", type=Path, nargs="+")
    args = p.parse_args(argv)
    if args.what == "idle":
        idle(args.seconds, args.anti_entropy_s)
    else:
        for out in args.out_dirs:
            lag(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
