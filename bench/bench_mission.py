"""Benchmark of a simulated mission (``swarm-sim mission``, stepped clock, loopback): every
figure of docs/PERFORMANCE.md "Simulated missions" from one run.

Runs the mission in this process (``sim.mission.MissionRunner``, as the command does) and
prints: the wall time (whole mission, start to summary) and the stepping time; when every
process was READY (the first tick: it goes out once every node and robot holds its
liveliness token); the exchanges and how many were ok, their latency p50 and p99; the
coverage beside the batch simulator's spread for the same setting (``--batch-reps`` worlds,
``sim.batch``); the CPU per robot per tick over the stepped ticks (and the nodes' and the
runner's per tick); the summed PSS of every process of the mission halfway through.

    .venv/bin/python bench/bench_mission.py                    # paper scale (minutes)
    .venv/bin/python bench/bench_mission.py --steps 300        # paper scale, 300 ticks
    .venv/bin/python bench/bench_mission.py --robots 100 --steps 300

A benchmark prints numbers; it asserts nothing. On a shared machine compare against a base
tree run in turn with this one (docs/PERFORMANCE.md, "Simulated missions").
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

try:  # the tree on the path (PYTHONPATH=. in another checkout: that one), else this one
    import sim.mission
except ImportError:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from procfs import cpu_s, smaps_mb, thread_cpu_s  # noqa: E402

import sim.mission  # noqa: E402
from sim.mission import PAPER_SCALE, MissionRunner  # noqa: E402
from sim.mission_scenario import Scenario  # noqa: E402


class Probe:
    """``MissionRunner``'s ``on_step``: the READY time, CPU snapshots, the PSS at half way."""

    def __init__(self, steps: int, robots: list[str]) -> None:
        self.t0 = time.monotonic()
        self.steps, self.robots = steps, set(robots)
        self.ready_s = float("nan")
        self.cpu: dict[int, dict[str, float]] = {}
        self.pss_mb: dict[str, float] = {}
        self.t_first = self.t_last = 0.0
        self.threads: dict[int, dict[str, dict[str, float]]] = {}

    def pids(self, fleet) -> dict[str, int]:
        pids = {name: c.popen.pid for name, c in fleet.procs.children.items()}
        pids["runner"] = os.getpid()
        prefork = getattr(fleet.procs, "_prefork", None)
        if prefork is not None:
            pids["prefork"] = prefork.popen.pid
        return pids

    def snapshot(self, fleet) -> dict[str, float]:
        by_kind = {"robots": 0.0, "nodes": 0.0, "runner": cpu_s(os.getpid()) or 0.0}
        for name, pid in self.pids(fleet).items():
            if name in ("runner", "prefork"):
                continue
            by_kind["robots" if name in self.robots else "nodes"] += cpu_s(pid) or 0.0
        return by_kind

    def thread_snapshot(self, fleet) -> dict[str, dict[str, float]]:
        """CPU seconds by kind of process (robots, nodes) and thread name, summed."""
        by_kind: dict[str, dict[str, float]] = {"robots": {}, "nodes": {}}
        for name, pid in self.pids(fleet).items():
            if name in ("runner", "prefork"):
                continue
            kind = by_kind["robots" if name in self.robots else "nodes"]
            for thread, s in thread_cpu_s(pid).items():
                kind[thread] = kind.get(thread, 0.0) + s
        return by_kind

    def __call__(self, step: int, fleet) -> None:
        if step == 0:
            self.ready_s = time.monotonic() - self.t0
        if step == 1:
            self.cpu[1], self.t_first = self.snapshot(fleet), time.monotonic()
            self.threads[1] = self.thread_snapshot(fleet)
        if step == max(1, self.steps // 2):
            self.pss_mb = {name: (smaps_mb(pid) or {}).get("Pss", 0.0)
                           for name, pid in self.pids(fleet).items()}
        if step == self.steps:
            self.cpu[self.steps], self.t_last = self.snapshot(fleet), time.monotonic()
            self.threads[self.steps] = self.thread_snapshot(fleet)


def thread_split(probe: Probe, sc: Scenario, ticks: int) -> dict[str, dict[str, float]]:
    """CPU ms per tick over the stepped ticks, per robot and per node, by thread name."""
    a, b = probe.threads.get(1), probe.threads.get(sc.steps)
    if not a or not b or ticks <= 0:
        return {}
    out: dict[str, dict[str, float]] = {}
    for kind, count in (("robots", sc.robots), ("nodes", sc.nodes)):
        per = {t: (v - a[kind].get(t, 0.0)) / ticks / count * 1e3 for t, v in b[kind].items()}
        out[kind] = dict(sorted(((t, round(v, 3)) for t, v in per.items() if v > 0.001),
                                key=lambda kv: -kv[1]))
    return out


def batch_coverage(sc: Scenario, reps: int) -> dict:
    """The batch simulator's coverage over ``reps`` worlds of the mission's setting."""
    from sim.batch import Setting
    from sim.sweep import run_sweep

    setting = Setting(law=sc.law, robots=sc.robots, t_back=sc.t_back, width=sc.width_cells,
                      height=sc.height_cells, nodes=sc.nodes, steps=sc.steps,
                      t_back0=sc.t_back0, delta_t=sc.delta_t)
    cov = sorted(r.coverage for r in run_sweep([setting], reps, seed=0))
    return {"reps": reps, "min": cov[0], "max": cov[-1], "mean": sum(cov) / len(cov)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name, value in PAPER_SCALE.items():
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=value, dest=name)
    p.add_argument("--batch-reps", type=int, default=10,
                   help="worlds of the batch simulator for the coverage spread (0: none)")
    p.add_argument("--no-prefork", action="store_true",
                   help="exec every process afresh instead of forking it from a warmed parent")
    p.add_argument("--durable-writes", action="store_true",
                   help="sync ledgers, stores and recordings at every write, as on a vehicle")
    p.add_argument("--lockstep", action="store_true",
                   help="grant one tick at a time, not up to the next possible exchange")
    p.add_argument("--out", type=Path, help="mission directory (default: a temporary one)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    fields: dict[str, object] = {k: getattr(args, k) for k in PAPER_SCALE}
    if args.durable_writes:  # a tree without the setting always syncs
        fields["durable_writes"] = True
    sc = Scenario.model_validate(fields)
    with tempfile.TemporaryDirectory(prefix="bench-mission-") as tmp:
        out = args.out or Path(tmp)
        probe = Probe(sc.steps, sc.robot_ids)
        # a tree without the setting always ran in lockstep
        runner = MissionRunner(sc, out, on_step=probe, quiet=True,
                               **({"lockstep": True} if args.lockstep else {}))
        procs = runner.fleet.procs
        prefork = hasattr(procs, "prefork") and not args.no_prefork  # a tree without: exec
        if hasattr(procs, "prefork"):
            procs.prefork = prefork
        s = runner.run()
    ticks = sc.steps - 1
    a, b = probe.cpu.get(1), probe.cpu.get(sc.steps)
    per_tick = ({k: (b[k] - a[k]) / ticks for k in a} if a and b and ticks > 0 else {})
    doc = {
        "scenario": {k: getattr(sc, k) for k in PAPER_SCALE},
        "prefork": prefork, "lockstep": args.lockstep or not hasattr(runner, "lockstep"),
        "durable_writes": getattr(sc, "durable_writes", True),
        "tree": str(Path(sim.mission.__file__).parents[1]),
        "wall_s": s["wall_s"], "run_s": s["run_s"], "ready_s": probe.ready_s,
        "exchanges": s["exchanges"], "exchanges_ok": s["exchanges_ok"],
        "latency_p50_ms": s["latency_p50_s"] * 1e3, "latency_p99_ms": s["latency_p99_s"] * 1e3,
        "coverage": s["coverage"], "lost": len(s["lost"]),
        "cpu_ms_per_robot_tick": per_tick.get("robots", float("nan")) / sc.robots * 1e3,
        "cpu_ms_per_tick": {k: v * 1e3 for k, v in per_tick.items()},
        "tick_ms": (probe.t_last - probe.t_first) / ticks * 1e3 if ticks > 0 else float("nan"),
        "cpu_ms_per_tick_by_thread": thread_split(probe, sc, ticks),
        "pss_mb_total": sum(probe.pss_mb.values()),
        "pss_mb_by_kind": {
            "robots": sum(v for k, v in probe.pss_mb.items() if k in sc.robot_ids),
            "nodes": sum(v for k, v in probe.pss_mb.items() if k in sc.node_ids),
            "runner+prefork": probe.pss_mb.get("runner", 0) + probe.pss_mb.get("prefork", 0)},
        "load_avg_1m": os.getloadavg()[0],
    }
    if args.batch_reps > 0:
        doc["batch_coverage"] = batch_coverage(sc, args.batch_reps)
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    sc_ = doc["scenario"]
    print(f"mission: {sc_['robots']} robots, {sc_['nodes']} nodes, {sc_['width_cells']} x "
          f"{sc_['height_cells']} cells, {sc_['steps']} stepped ticks; prefork {doc['prefork']}; "
          f"load average {doc['load_avg_1m']:.1f}; tree {doc['tree']}")
    print(f"  wall {doc['wall_s']:.1f} s (stepping {doc['run_s']:.1f} s, {doc['tick_ms']:.1f} ms "
          f"a tick); every process READY by {doc['ready_s']:.1f} s")
    print(f"  exchanges {doc['exchanges_ok']} ok of {doc['exchanges']}; latency p50 "
          f"{doc['latency_p50_ms']:.0f} ms, p99 {doc['latency_p99_ms']:.0f} ms; lost {doc['lost']}")
    line = f"  coverage {doc['coverage']:.3f}"
    if "batch_coverage" in doc:
        bc = doc["batch_coverage"]
        line += (f" (batch simulator, {bc['reps']} worlds: {bc['min']:.3f}-{bc['max']:.3f}, "
                 f"mean {bc['mean']:.3f})")
    print(line)
    ct = doc["cpu_ms_per_tick"]
    print(f"  CPU {doc['cpu_ms_per_robot_tick']:.2f} ms per robot per tick; per tick: robots "
          f"{ct.get('robots', float('nan')):.0f} ms, nodes {ct.get('nodes', float('nan')):.0f} ms, "
          f"runner {ct.get('runner', float('nan')):.0f} ms")
    for kind, split in doc["cpu_ms_per_tick_by_thread"].items():
        print(f"  CPU ms per tick, one of the {kind}, by thread: " + ", ".join(
            f"{t} {v:.2f}" for t, v in split.items()))
    pk = doc["pss_mb_by_kind"]
    print(f"  summed PSS {doc['pss_mb_total']:.0f} MB (robots {pk['robots']:.0f}, nodes "
          f"{pk['nodes']:.0f}, runner and prefork {pk['runner+prefork']:.0f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
