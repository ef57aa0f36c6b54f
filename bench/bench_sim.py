"""Benchmark of the batch simulator (docs/PERFORMANCE.md; a benchmark, not a test).

Prints, as a table and with --json as JSON, medians of --repeat runs:
  1. robot-steps per CPU second per law (one world, one core, 50 robots on 200 x 200, 2000
     steps);
  2. the wall time of the full default sweep (swarm-sim sweep's defaults, all cores);
  3. the CPU time per robot-step end to end (set-up, stepping, metrics) at 200, 632 and 2000
     cells a side, same robots and steps, and its ratio to 200 (target: at most 1.5).

With ``--base REV`` the same measurements run, alternately, in a temporary ``git worktree``
of REV (removed afterwards), and every row shows both and their ratio: this machine is
shared and noisy, so only a comparison in one run means anything. Each tree is measured in
its own worker process (this script's ``--worker``, with the tree first on ``sys.path``),
which compiles or loads its kernels before any timing.

    .venv/bin/python bench/bench_sim.py                        # this tree (a few minutes)
    .venv/bin/python bench/bench_sim.py --base 596c3f7         # against a commit
    .venv/bin/python bench/bench_sim.py --base HEAD~1 --no-sweep
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THROUGHPUT = [("local", 250), ("global", 250), ("local", "dynamic"), ("global", "dynamic"),
              ("random", "inf")]
SIDES = (200, 632, 2000)


# --- the worker: runs in the tree under test, imports only what every commit has ----------

def _t_back(v):
    return math.inf if v == "inf" else v


def measure(job: dict) -> float:
    """Seconds of one job in this process's tree: a world end to end in CPU seconds of this
    process (on a shared machine far steadier than the wall clock, and a world runs on one
    core), or the full sweep's wall time (it runs on all cores)."""
    from sim.batch import Setting, run_one, world_seed

    if job["what"] == "sweep":
        from sim.sweep import paper_settings, run_sweep

        t0 = time.perf_counter()
        run_sweep(paper_settings(), reps=10)
        return time.perf_counter() - t0
    s = Setting(law=job["law"], robots=job["robots"], t_back=_t_back(job["t_back"]),
                width=job["side"], height=job["side"], steps=job["steps"])
    world = s.world()
    seed = world_seed(0, s.key(), job["rep"])
    t0 = time.process_time()
    run_one(s, world, job["rep"], seed)
    return time.process_time() - t0


def worker() -> int:
    """Answer one JSON job per line on stdin with its seconds on stdout."""
    from sim.batch import Setting, run_one

    for law in ("local", "global", "random"):  # compile, or load the cache, before timing
        s = Setting(law=law, robots=2, t_back="dynamic", width=8, height=8, nodes=1, steps=40)
        run_one(s, s.world(), 0, 0)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        print(json.dumps({"seconds": measure(json.loads(line))}), flush=True)
    return 0


# --- the driver ---------------------------------------------------------------------------

class Tree:
    """A worker process whose imports come from ``path``; :meth:`ready` waits until it has
    compiled or loaded its kernels (apart, so that a caller can close a worker still
    compiling when it is interrupted)."""

    def __init__(self, name: str, path: Path) -> None:
        self.name, self.path = name, path
        env = {**os.environ, "PYTHONPATH": str(path), "PYTHONDONTWRITEBYTECODE": "0"}
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker"],
                                     cwd=path, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)

    def ready(self) -> None:
        self._read()

    def _read(self) -> dict:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"bench_sim: the worker in {self.path} died")
        return json.loads(line)

    def run(self, job: dict) -> float:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        return float(self._read()["seconds"])

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def timed(trees: list[Tree], job: dict, repeat: int) -> dict[str, float]:
    """Median seconds of ``job`` per tree, the trees taking turns run by run."""
    times: dict[str, list[float]] = {t.name: [] for t in trees}
    for rep in range(repeat):
        order = trees if rep % 2 == 0 else trees[::-1]
        for t in order:
            times[t.name].append(t.run({**job, "rep": rep}))
    return {name: statistics.median(v) for name, v in times.items()}


def base_worktree(rev: str) -> Path:
    path = Path(tempfile.mkdtemp(prefix="pheronet-bench-base-"))
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--force", str(path),
                    rev], check=True, capture_output=True, text=True)
    return path


def remove_worktree(path: Path) -> None:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)],
                   capture_output=True)
    shutil.rmtree(path, ignore_errors=True)


def run(args: argparse.Namespace) -> dict:
    base_path = base_worktree(args.base) if args.base else None
    trees: list[Tree] = []
    try:
        trees.append(Tree("head", ROOT))
        if base_path is not None:
            trees.append(Tree("base", base_path))
        for t in trees:
            t.ready()
        out: dict = {"base": args.base, "repeat": args.repeat, "throughput": [], "scaling": []}
        for law, t_back in THROUGHPUT:
            job = {"what": "world", "law": law, "t_back": t_back, "robots": 50, "side": 200,
                   "steps": 2000}
            sec = timed(trees, job, args.repeat)
            out["throughput"].append({"law": law, "t_back": t_back, "seconds": sec,
                                      "robot_steps_per_s": {k: 50 * 2000 / v for k, v in sec.items()}})
        if not args.no_sweep:
            out["sweep"] = {"runs": 1050, "wall_s": timed(trees, {"what": "sweep"}, args.repeat)}
        for law in args.scaling_laws:
            per: dict[str, dict[int, float]] = {t.name: {} for t in trees}
            for side in SIDES:
                job = {"what": "world", "law": law, "t_back": "dynamic", "robots": args.scaling_robots,
                       "side": side, "steps": args.scaling_steps}
                sec = timed(trees, job, args.repeat)
                for name, v in sec.items():
                    per[name][side] = v / (args.scaling_robots * args.scaling_steps) * 1e6
            for side in SIDES:
                out["scaling"].append({
                    "law": law, "side": side,
                    "us_per_robot_step": {k: v[side] for k, v in per.items()},
                    "ratio_to_200": {k: v[side] / v[200] for k, v in per.items()},
                })
        return out
    finally:
        for t in trees:
            t.close()
        if base_path is not None:
            remove_worktree(base_path)


def print_table(out: dict) -> None:
    both = out["base"] is not None
    head = "head" + (f" vs base {out['base']} (ratio)" if both else "")
    print(f"medians of {out['repeat']}; {head}")

    def pair(d: dict[str, float], fmt: str, faster_is_larger: bool) -> str:
        s = format(d["head"], fmt)
        if both:
            ratio = d["head"] / d["base"] if faster_is_larger else d["base"] / d["head"]
            s += f"  vs {format(d['base'], fmt)}  (x{ratio:.2f})"
        return s

    print("robot-steps per CPU second, M/s (50 robots, 200 x 200, 2000 steps, one core):")
    for row in out["throughput"]:
        m = {k: v / 1e6 for k, v in row["robot_steps_per_s"].items()}
        print(f"  f_{row['law']:6} t_back={row['t_back']!s:8} {pair(m, '6.2f', True)}")
    if "sweep" in out:
        sweep = pair(out["sweep"]["wall_s"], ".1f", False)
        print(f"full default sweep, {out['sweep']['runs']} runs, wall s: {sweep}")
    if out["scaling"]:
        print("CPU time per robot-step end to end by grid side, us (dynamic t_back), ratio to 200:")
    for row in out["scaling"]:
        r = row["ratio_to_200"]
        ratio = f"x{r['head']:.2f}" + (f" (base x{r['base']:.2f})" if both else "")
        print(f"  f_{row['law']:6} {row['side']:5} cells: {pair(row['us_per_robot_step'], '7.3f', False)}"
              f"   to 200: {ratio}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", metavar="REV", help="also measure this commit, alternately")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--no-sweep", action="store_true")
    p.add_argument("--scaling-robots", type=int, default=20)
    p.add_argument("--scaling-steps", type=int, default=2000)
    p.add_argument("--scaling-laws", nargs="*", default=["local", "global", "random"])
    p.add_argument("--json", action="store_true")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker()
    out = run(args)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print_table(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
