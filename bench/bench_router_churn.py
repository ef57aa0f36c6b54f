"""A node's router seen by robots that join and leave thousands of times: a real
``node-server`` on loopback, and a robot's Zenoh client that opens a session to it,
declares its liveliness token, asks the node's status (a route exists), and closes; JOINS
times, as robots r1..rROBOTS in turn (a fleet's fixed ids; ``--robots 0``: a new id each
time, which grows the router's key tree by design). Prints the node process's memory (VmRSS,
and private: VmRSS less RssShmem) at the start and every REPORT_EVERY joins, and the time per
join.

    .venv/bin/python bench/bench_router_churn.py --joins 10000
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from procfs import status_mb  # noqa: E402

from protocol import keys  # noqa: E402
from protocol.messages import StatusReply, StatusRequest, decode, encode  # noqa: E402
from runtime.settings import zenoh_config  # noqa: E402
from sim.mission_fleet import Fleet  # noqa: E402
from sim.mission_procs import mission_host  # noqa: E402
from sim.mission_scenario import Scenario  # noqa: E402


def memory_mb(pid: int) -> dict[str, float]:
    mb = status_mb(pid)
    assert mb is not None, f"process {pid} is gone"
    return {"rss_mb": mb["VmRSS"], "private_mb": mb["VmRSS"] - mb["RssShmem"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--joins", type=int, default=10_000)
    p.add_argument("--report-every", type=int, default=1000)
    p.add_argument("--robots", type=int, default=50)
    args = p.parse_args(argv)

    import zenoh

    sc = Scenario(mission="churn", nodes=1, robots=1)
    with tempfile.TemporaryDirectory() as tmp:
        fleet = Fleet(sc, Path(tmp), host=mission_host())
        try:
            node = fleet.start_node("n01")
            swarm = fleet.client()
            swarm.wait_alive("node", ["n01"], 60, fleet.procs)
            pid = node.popen.pid
            rows = [{"joins": 0, **memory_mb(pid)}]
            print(json.dumps(rows[-1]), flush=True)
            conf_json = zenoh_config("client", [], fleet.endpoints)
            request = encode(StatusRequest(mission=sc.mission))
            join_s: list[float] = []
            for k in range(1, args.joins + 1):
                t0 = time.perf_counter()
                conf = zenoh.Config.from_json5(str(conf_json))
                with zenoh.open(conf) as s:
                    token = s.liveliness().declare_token(keys.robot_alive(
                        sc.mission, f"r{k % args.robots if args.robots else k}"))
                    replies = list(s.get(keys.status(sc.mission, "n01"), payload=request,
                                         timeout=5.0))
                    assert replies and replies[0].ok is not None, f"join {k}: no status"
                    decode(replies[0].ok.payload.to_bytes(), StatusReply)
                    token.undeclare()
                join_s.append(time.perf_counter() - t0)
                if k % args.report_every == 0:
                    rows.append({"joins": k, **memory_mb(pid),
                                 "join_ms_median": 1e3 * statistics.median(
                                     join_s[-args.report_every:])})
                    print(json.dumps(rows[-1]), flush=True)
            fleet.procs.check_running()
        finally:
            fleet.close(grace_s=5)
    first, last = rows[0], rows[-1]
    print(f"router after {last['joins']} joins and leaves: rss {first['rss_mb']:.1f} -> "
          f"{last['rss_mb']:.1f} MB, private {first['private_mb']:.1f} -> "
          f"{last['private_mb']:.1f} MB; median join {1e3 * statistics.median(join_s):.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
