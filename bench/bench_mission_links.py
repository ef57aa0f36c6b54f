"""Links as at sea, measured: one ``--network netns`` mission and, for the same
scenario and seed, the loopback mission and the batch simulator. Prints the share of node
visits that end in an acknowledged exchange, the time from arrival at the node (the robot's
trusted fix there) to the acknowledgement (p50, p99), a table of the visits by how they
ended (the robots' exchange records say why: ``protocol.records.ExchangeEnd``), the load
average during the mission, reconnections per robot-hour (simulated), and the three
coverages.

    .venv/bin/python bench/bench_mission_links.py                 # the default scenario
    .venv/bin/python bench/bench_mission_links.py --paper-scale   # 50 robots x 16 nodes
    .venv/bin/python bench/bench_mission_links.py --no-loopback   # the netns mission only

Root on Linux (network namespaces). A paper-scale mission uses about 7 GB.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import threading
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from protocol.config import load_mission  # noqa: E402
from robot_agent.process import step_s  # noqa: E402
from sim.batch import Setting, simulate  # noqa: E402
from sim.mission import PAPER_SCALE, MissionRunner  # noqa: E402
from sim.mission_scenario import Scenario  # noqa: E402
from sim.mission_summary import robot_records  # noqa: E402


def link_up_since(events: list[list], robot: str, node: str, t_ns: int) -> int | None:
    """When the link (robot, node) last came up before ``t_ns`` if it was still up then, from
    the link driver's events; None: it was down at ``t_ns``."""
    since = None
    for r, n, up, e_ns in events:
        if r == robot and n == node and e_ns <= t_ns:
            since = e_ns if up else None
    return since


def visits(recordings: list[Path], link_events: list[list] | None = None) -> dict:
    """Node visits (a REPORT that ended: acknowledged, or no exchange) and, for each
    acknowledged one, the time from the robot's trusted fix at the node to the ack; every
    visit's end reason (the ``ended`` of its last exchange, the refusal's code; "outside
    gate": no exchange tried), with the netns link driver's ``link_events`` whether the link
    to the node was up at arrival and at the end of the visit."""
    ok = failed = 0
    to_ack_s: list[float] = []
    reasons: Counter[str] = Counter()
    attempts: Counter[str] = Counter()
    failures: list[dict] = []
    for path in recordings:
        last_fix_ns = None
        tries: list[tuple[dict, int]] = []
        for kind, rec, t_ns in robot_records(path, {"fix", "exchange", "state"}):
            if kind == "fix" and rec["trusted"]:
                last_fix_ns = t_ns
            elif kind == "exchange":
                tries.append((rec, t_ns))
                attempts[rec.get("ended") or rec["outcome"]] += 1
                if rec["outcome"] == "ok" and last_fix_ns is not None:
                    to_ack_s.append((t_ns - last_fix_ns) / 1e9)
            elif kind == "state" and rec["state_to"] == "search" and rec["state_from"] == "report":
                why = rec["reason"]
                if why.startswith("reported to"):
                    ok += 1
                    reasons["acked"] += 1
                elif why.startswith(("no exchange with", "outside the gate")):
                    failed += 1
                    reason = _end_reason(tries[-1][0]) if tries else "outside gate"
                    robot = rec["robot_id"]
                    node = tries[-1][0]["node_id"] if tries else why.split()[-2]
                    visit = {"robot": robot, "node": node, "reason": reason,
                             "tries": [_try_summary(x) for x, _ in tries],
                             "arrival_to_end_s": None if last_fix_ns is None
                             else round((t_ns - last_fix_ns) / 1e9, 3)}
                    if link_events is not None and last_fix_ns is not None:
                        since = link_up_since(link_events, robot, node, last_fix_ns)
                        visit["link_up_s_before_arrival"] = (
                            None if since is None else round((last_fix_ns - since) / 1e9, 3))
                        visit["link_up_at_end"] = link_up_since(
                            link_events, robot, node, t_ns) is not None
                        if since is None:
                            reason = f"{reason} (link down at arrival)"
                    reasons[reason] += 1
                    failures.append(visit)
                tries = []
    arr = np.asarray(to_ack_s) if to_ack_s else np.full(1, np.nan)
    return {"visits": ok + failed, "acked": ok, "acked_share": ok / max(1, ok + failed),
            "arrival_to_ack_p50_s": float(np.percentile(arr, 50)),
            "arrival_to_ack_p99_s": float(np.percentile(arr, 99)),
            "visit_ends": dict(reasons.most_common()),
            "exchange_ends": dict(attempts.most_common()), "failed_visits": failures}


def _end_reason(rec: dict) -> str:
    ended = rec.get("ended") or rec["outcome"]  # a log from before ``ended``: the outcome
    if ended in ("refused", "error") and rec.get("reply"):
        return f"{ended} {rec['reply'].get('code') or ''}".strip()
    return ended


def _try_summary(rec: dict) -> dict:
    return {k: rec.get(k) for k in ("ended", "latency_s", "route_wait_s", "token_wait_s",
                                    "probes", "in_flight_s", "busy_replies")}


def visit_table(v: dict) -> str:
    """The visits by end reason, as a table."""
    lines = [f"{'visit end':<44} {'visits':>6} {'share':>6}"]
    for reason, n in v["visit_ends"].items():
        lines.append(f"{reason:<44} {n:>6} {n / max(1, v['visits']):>6.1%}")
    lines.append(f"{'all':<44} {v['visits']:>6}")
    return "\n".join(lines)


class LoadSampler:
    """The 1-minute load average every ``period_s`` while a mission runs (this machine is
    shared: the numbers are read against it)."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.samples: list[float] = [os.getloadavg()[0]]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period_s,), daemon=True)
        self._thread.start()

    def _run(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join()
        self.samples.append(os.getloadavg()[0])
        return {"load_min": min(self.samples), "load_median": float(np.median(self.samples)),
                "load_max": max(self.samples)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--paper-scale", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-loopback", action="store_true")
    p.add_argument("--batch-reps", type=int, default=20)
    for name in ("robots", "nodes", "width_cells", "height_cells", "steps"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, dest=name,
                       help="override the scenario's (or paper scale's)")
    p.add_argument("--link-range-m", type=float, dest="link_range_m",
                   help="how far a robot's link to a node reaches (5: an AUV's, the gate)")
    p.add_argument("--keep", type=Path, metavar="DIR",
                   help="run the missions in DIR and keep their recordings and logs")
    p.add_argument("--failures", type=Path, metavar="JSON",
                   help="write every failed netns visit (its tries, the link's state) here")
    args = p.parse_args(argv)
    fields: dict = dict(PAPER_SCALE) if args.paper_scale else {}
    fields.update({k: v for k in ("robots", "nodes", "width_cells", "height_cells", "steps",
                                  "link_range_m") if (v := getattr(args, k)) is not None})
    base = Scenario.model_validate({**fields, "seed": args.seed, "record_decisions": False})
    out: dict = {"scenario": {k: getattr(base, k) for k in
                              ("robots", "nodes", "width_cells", "height_cells", "steps",
                               "law", "t_back", "seed", "link_range_m", "gate_radius_m")}}
    with contextlib.ExitStack() as stack:
        tmp = str(args.keep) if args.keep else stack.enter_context(tempfile.TemporaryDirectory())
        ns = base.model_copy(update={"network": "netns"})
        runner = MissionRunner(ns, Path(tmp) / "netns")
        load = LoadSampler()
        try:
            s = runner.run()
        finally:
            loads = load.stop()
        hours = s["steps"] * step_s(load_mission(ns.mission_document()), ns.speed_m_s) / 3600
        reconnects = sum(s["network"]["reconnects"].values())
        out["netns"] = {
            "coverage": s["coverage"], "wall_s": s["wall_s"], "run_s": s["run_s"],
            "exchanges": s["exchanges"], "exchanges_ok": s["exchanges_ok"],
            "timeouts": s["timeouts"], "converged": s["converged"],
            "reconnects": reconnects, "simulated_h": hours,
            "reconnects_per_robot_h": reconnects / (ns.robots * hours), **loads,
            **visits(runner.fleet.recordings(), s["network"]["link_events"])}
        if args.failures is not None:
            args.failures.write_text(json.dumps(out["netns"].pop("failed_visits"), indent=1))
        else:
            out["netns"].pop("failed_visits")
        print(json.dumps(out, indent=1), flush=True)
        print(visit_table(out["netns"]), flush=True)
        if not args.no_loopback:
            lo = MissionRunner(base, Path(tmp) / "loopback")
            ls = lo.run()
            out["loopback"] = {"coverage": ls["coverage"], "wall_s": ls["wall_s"],
                               "exchanges_ok": ls["exchanges_ok"],
                               **visits(lo.fleet.recordings())}
            out["loopback"].pop("failed_visits")
    batch = simulate(Setting(law=base.law, robots=base.robots, t_back=base.t_back,
                             width=base.width_cells, height=base.height_cells,
                             nodes=base.nodes, steps=base.steps), reps=args.batch_reps,
                     seed=args.seed)
    cov = np.array([r.coverage for r in batch])
    out["batch"] = {"coverage_mean": float(cov.mean()), "coverage_min": float(cov.min()),
                    "coverage_max": float(cov.max()), "reps": args.batch_reps}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
