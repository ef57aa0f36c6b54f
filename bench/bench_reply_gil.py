"""How long a Zenoh reply takes from Python while other threads of the process are busy.

A router session serves a queryable from a thread of its own, as the node server's state stage
does. The replying thread times each ``query.reply`` (a 50-byte reply), and a client session
in the same process times each whole ``get``. This runs with no other thread busy, then with
``--hogs`` threads that run Python bytecode, then with as many that spend their time in one
C call of a few milliseconds (``json.dumps`` of a list), as pydantic's validation and
serialization of a large message are.

``query.reply`` gives up the GIL, and it must take it back to return. So does every callback
that Zenoh delivers into Python. Each busy thread of the process makes a reply wait for it:
about one switch interval (``sys.getswitchinterval()``, 5 ms) for a bytecode thread, and up to
a whole C call for the other kind (docs/PERFORMANCE.md, "Exchange latency").

    .venv/bin/python bench/bench_reply_gil.py --hogs 1 3
    .venv/bin/python bench/bench_reply_gil.py --hogs 1 3 --switch-ms 0.5
"""

from __future__ import annotations

import argparse
import json
import queue
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from runtime.settings import open_session, zenoh_config  # noqa: E402
from sim.mission_procs import endpoint, free_port  # noqa: E402

BIG = [{"id": k, "values": [1.0] * 20} for k in range(1_000)]
"""About 5 ms of ``json.dumps`` on this machine: a large pydantic validation or dump."""


def _hog(kind: str, stop: threading.Event) -> None:
    while not stop.is_set():
        if kind == "c-call":
            json.dumps(BIG)
        else:
            x = 0
            for k in range(100_000):
                x += k


def _ms(values: list[float]) -> str:
    v = sorted(values)
    return (f"median {statistics.median(v) * 1e3:6.2f}  p90 {v[int(0.9 * (len(v) - 1))] * 1e3:7.2f}"
            f"  max {v[-1] * 1e3:7.2f} ms")


def run(kind: str, hogs: int, queries: int) -> None:
    ep = endpoint(free_port(), "tcp")
    router = open_session(zenoh_config("router", [ep], []), "bench router")
    client = open_session(zenoh_config("client", [], [ep]), "bench client")
    arrived: queue.Queue = queue.Queue()
    queryable = router.declare_queryable("bench/reply", arrived.put)
    stop = threading.Event()
    reply_s: list[float] = []

    def serve() -> None:
        while not stop.is_set():
            try:
                query = arrived.get(timeout=0.1)
            except queue.Empty:
                continue
            t0 = time.monotonic()
            query.reply("bench/reply", b"x" * 50)
            reply_s.append(time.monotonic() - t0)
            query.drop()

    threads = [threading.Thread(target=serve)]
    threads += [threading.Thread(target=_hog, args=(kind, stop)) for _ in range(hogs)]
    for t in threads:
        t.start()
    try:
        list(client.get("bench/reply", timeout=5.0))  # the route, before timing
        get_s = []
        for _ in range(queries):
            t0 = time.monotonic()
            if not list(client.get("bench/reply", timeout=5.0)):
                raise SystemExit("bench_reply_gil: a query went unanswered")
            get_s.append(time.monotonic() - t0)
    finally:
        stop.set()
        for t in threads:
            t.join()
        queryable.undeclare()
        client.close()
        router.close()
    label = "no busy thread" if hogs == 0 else f"{hogs} busy ({kind})"
    print(f"{label:24s} reply {_ms(reply_s[1:])} | get {_ms(get_s)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hogs", type=int, nargs="+", default=[1, 3],
                    help="how many busy threads (each count runs with both kinds)")
    ap.add_argument("--queries", type=int, default=100)
    ap.add_argument("--switch-ms", type=float, help="sys.setswitchinterval, in ms")
    args = ap.parse_args()
    if args.switch_ms is not None:
        sys.setswitchinterval(args.switch_ms / 1e3)
    t0 = time.perf_counter()
    json.dumps(BIG)
    print(f"switch interval {sys.getswitchinterval() * 1e3:.1f} ms, one C call "
          f"{(time.perf_counter() - t0) * 1e3:.1f} ms, {args.queries} queries each")
    run("python", 0, args.queries)
    for kind in ("python", "c-call"):
        for hogs in args.hogs:
            run(kind, hogs, args.queries)


if __name__ == "__main__":
    main()
