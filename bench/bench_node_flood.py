"""Benchmark: one real node-server under a flood of refused queries (docs/PERFORMANCE.md).

A legitimate robot (r01) exchanges at the node in a loop (a one-cell delta each time) while
8 Zenoh sessions send 2,000 exchange queries of 100 KB between them (``--rounds`` times, one
flood after the other, for more of the robot's samples under flood), as fast as the sessions
take them (non-blocking gets), each from a robot of the fleet standing outside the proximity
gate, so every one is refused. Prints the legitimate robot's exchange latency p50/p99 before
and during the flood, how the flood was answered, and the node's RSS idle, at its peak
during the flood, and after it. Targets: p99 < 100 ms, RSS within 100 MB of idle during the
flood and within 20 MB of idle after it.

    .venv/bin/python bench/bench_node_flood.py
    .venv/bin/python bench/bench_node_flood.py --baseline-src /tmp/pheronet-base  # side by side

``--baseline-src`` runs the same flood, in the same run, against a node server from another
source tree (e.g. ``git archive <commit> | tar -x -C /tmp/pheronet-base``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import zenoh
from procfs import status_mb

from protocol import keys
from protocol.messages import ExchangeRequest, Fix, WireDelta, encode
from runtime.security import open_session_or_explain
from runtime.settings import zenoh_config
from sim.mission_fleet import Fleet
from sim.mission_procs import endpoint
from sim.mission_scenario import Scenario

SC = Scenario(mission="b-flood", width_cells=10, height_cells=10, nodes=1, robots=9)
CELL = 5 * 12 + 5


def rss_mib(pid: int, field: str = "VmRSS") -> float:
    """The node's resident memory (``VmRSS``), or a part of it (``RssAnon``: its own heap)."""
    return (status_mb(pid) or {}).get(field, float("nan"))


def remote_client(port: int) -> zenoh.Session:
    """A flooding client as one on another machine would be: no shared memory with the node
    (a local client's shared-memory pool, ~16 MiB, would be mapped into the node's RSS)."""
    conf = zenoh_config("client", [], [endpoint(port)])
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return open_session_or_explain(conf, "flood")


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def flood_payload(robot: str, size: int) -> bytes:
    """An exchange of ``robot`` from 1 km away (refused at the gate) padded with deltas to
    ``size`` bytes."""
    def deltas(n: int) -> list[WireDelta]:
        return [WireDelta(robot_id=robot, seq=s, first_step=s, last_step=s, cells=[CELL],
                          values=[1.0]) for s in range(1, n + 1)]

    n = max(1, size // 60)
    req = ExchangeRequest(mission=SC.mission, robot_id=robot, exchange_id="flood",
                          fix=Fix(x_m=1000.0, y_m=1000.0, age_s=0.0), deltas=deltas(n))
    raw = encode(req)
    while len(raw) < size:
        n += max(1, (size - len(raw)) // 40)
        raw = encode(req.model_copy(update={"deltas": deltas(n)}))
    return raw


def run(label: str, baseline_src: Path | None, queries: int, sessions: int, size: int,
        rounds: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        fleet = Fleet(SC, Path(tmp) / "fleet")
        try:
            if baseline_src is None:
                fleet.start_node("n01")
            else:  # python -m puts the working directory first on the path
                here, old_pp = os.getcwd(), os.environ.get("PYTHONPATH")
                os.chdir(baseline_src)
                os.environ["PYTHONPATH"] = str(baseline_src)
                try:
                    fleet.start_node("n01")
                finally:
                    os.chdir(here)
                    if old_pp is None:
                        os.environ.pop("PYTHONPATH")
                    else:
                        os.environ["PYTHONPATH"] = old_pp
            node = json.loads(fleet.mission_file.read_text())["nodes"][0]
            swarm = fleet.client()
            swarm.wait_alive("node", ["n01"], timeout_s=30, procs=fleet.procs)
            pid = fleet.procs.children["n01"].popen.pid
            key = keys.exchange(SC.mission, "n01", "r01")
            seq = [0]
            lat_idle: list[float] = []
            lat_flood: list[float] = []
            outcomes: Counter[str] = Counter()
            flooding = threading.Event()
            stop = threading.Event()

            def legit() -> None:
                while not stop.is_set():
                    seq[0] += 1
                    req = ExchangeRequest(
                        mission=SC.mission, robot_id="r01", exchange_id=f"l{seq[0]}",
                        fix=Fix(x_m=node["x_m"], y_m=node["y_m"], age_s=0.0),
                        have={"r01": [(1, seq[0])]},
                        deltas=[WireDelta(robot_id="r01", seq=seq[0], first_step=seq[0],
                                         last_step=seq[0], cells=[CELL], values=[1.0])])
                    t0 = time.monotonic()
                    raw = swarm.query(key, encode(req), timeout_s=5)
                    dt = time.monotonic() - t0
                    (lat_flood if flooding.is_set() else lat_idle).append(dt if raw else 5.0)
                    outcomes["legit " + (json.loads(raw)["outcome"] if raw else "timeout")] += 1
                    time.sleep(0.02)

            idle_rss = rss_mib(pid)
            idle_anon = rss_mib(pid, "RssAnon")
            t = threading.Thread(target=legit, daemon=True)
            t.start()
            time.sleep(2.0)  # the idle latency sample
            idle_rss = max(idle_rss, rss_mib(pid))
            floods = [remote_client(fleet.ports["n01"]) for _ in range(sessions)]
            payloads = [flood_payload(f"r{k + 2:02d}", size) for k in range(sessions)]
            done = threading.Semaphore(0)
            lock = threading.Lock()

            def on_reply(reply: zenoh.Reply) -> None:
                ok = reply.ok
                with lock:
                    if ok is None:
                        outcomes["flood no reply (error)"] += 1
                    else:
                        doc = json.loads(ok.payload.to_bytes())
                        outcomes[f"flood {doc['outcome']} {doc.get('code', '')}"] += 1

            peak = [idle_rss, idle_anon]

            def sample_rss() -> None:
                while not stop.is_set():
                    peak[0] = max(peak[0], rss_mib(pid))
                    peak[1] = max(peak[1], rss_mib(pid, "RssAnon"))
                    time.sleep(0.05)

            sampler = threading.Thread(target=sample_rss, daemon=True)
            sampler.start()
            def flood(k: int) -> None:
                s = floods[k]
                fkey = keys.exchange(SC.mission, "n01", f"r{k + 2:02d}")
                for _ in range(queries // sessions):
                    s.get(fkey, zenoh.handlers.Callback(on_reply, done.release),
                          payload=payloads[k], timeout=10.0)

            flood_s = 0.0
            for _ in range(rounds):  # the same flood again: more of the robot's samples in it
                flooding.set()
                t_flood = time.monotonic()
                senders = [threading.Thread(target=flood, args=(k,)) for k in range(sessions)]
                for sender in senders:
                    sender.start()
                for sender in senders:
                    sender.join()
                for _ in range(queries // sessions * sessions):
                    done.acquire(timeout=30)
                flood_s += time.monotonic() - t_flood
                flooding.clear()
                time.sleep(0.5)
            for s in floods:  # the flood is over: its sessions leave
                s.close()
            time.sleep(3.0)  # settle
            stop.set()
            t.join(timeout=10)
            after_rss = rss_mib(pid)
            after_anon = rss_mib(pid, "RssAnon")
            fleet.procs.check_running()
            return {"label": label, "idle_p50_ms": statistics.median(lat_idle) * 1e3,
                    "idle_p99_ms": pct(lat_idle, 0.99) * 1e3,
                    "flood_p50_ms": statistics.median(lat_flood) * 1e3 if lat_flood else None,
                    "flood_p99_ms": pct(lat_flood, 0.99) * 1e3 if lat_flood else None,
                    "legit_during_flood": len(lat_flood), "flood_s": flood_s,
                    "rss_idle_mib": idle_rss, "rss_peak_mib": peak[0], "rss_after_mib": after_rss,
                    "anon_idle_mib": idle_anon, "anon_peak_mib": peak[1],
                    "anon_after_mib": after_anon,
                    "outcomes": dict(sorted(outcomes.items()))}
        finally:
            fleet.close(grace_s=5.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--size", type=int, default=100_000, help="bytes per flood query")
    ap.add_argument("--rounds", type=int, default=5,
                    help="floods, one after the other (the RSS after is read after the last)")
    ap.add_argument("--baseline-src", type=Path, help="another source tree to compare with")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    results = [run("this tree", None, args.queries, args.sessions, args.size, args.rounds)]
    if args.baseline_src is not None:
        results.append(run(f"baseline {args.baseline_src}", args.baseline_src, args.queries,
                           args.sessions, args.size, args.rounds))
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"flood: {args.queries} refused exchange queries of {args.size / 1000:.0f} KB from "
          f"{args.sessions} sessions, {args.rounds} times; a legitimate robot exchanging every "
          f"20 ms")
    for r in results:
        fp50 = r["flood_p50_ms"]
        fp99 = r["flood_p99_ms"]
        print(f"\n[{r['label']}]")
        print(f"  legit exchange idle   p50 {r['idle_p50_ms']:7.1f} ms  p99 {r['idle_p99_ms']:7.1f} ms")
        if fp50 is not None:
            print(f"  legit exchange flood  p50 {fp50:7.1f} ms  p99 {fp99:7.1f} ms  "
                  f"({r['legit_during_flood']} exchanges during {r['flood_s']:.1f} s of flood)")
        print(f"  node RSS idle {r['rss_idle_mib']:.1f} MiB, peak during {r['rss_peak_mib']:.1f} MiB "
              f"(+{r['rss_peak_mib'] - r['rss_idle_mib']:.1f}), after {r['rss_after_mib']:.1f} MiB "
              f"(+{r['rss_after_mib'] - r['rss_idle_mib']:.1f})")
        print(f"  of which its own heap (RssAnon): idle {r['anon_idle_mib']:.1f} MiB, peak "
              f"+{r['anon_peak_mib'] - r['anon_idle_mib']:.1f}, after "
              f"+{r['anon_after_mib'] - r['anon_idle_mib']:.1f}")
        for k, v in r["outcomes"].items():
            print(f"    {v:6d}  {k}")


if __name__ == "__main__":
    main()
