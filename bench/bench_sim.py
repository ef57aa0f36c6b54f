"""Benchmark of the batch simulator (issue: performance targets; a benchmark, not a test).

Prints, as a table and with --json as JSON:
  1. robot-steps per second per law (one world, one core, median of --repeat runs);
  2. the wall time of the full default sweep (swarm-sim sweep's defaults, all cores);
  3. the time per robot-step at 200, 632 and 2000 cells a side, same robots and steps, and
     its ratio to 200 (target: at most 2 at 2000), end to end (which includes the O(cells)
     allocation and the metrics over every cell) and for the kernel's stepping alone.

    .venv/bin/python bench/bench_sim.py            # everything (about two minutes)
    .venv/bin/python bench/bench_sim.py --no-sweep # skip the full sweep
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time

from sim.batch import Setting, kernel_args, run_one, world_seed
from sim.kernel import run_world
from sim.sweep import paper_settings, run_sweep


def _median_run_s(setting: Setting, repeat: int, kernel_only: bool = False) -> float:
    """Median seconds of one world: end to end (set-up, kernel, metrics), or the kernel's
    stepping alone (its arguments prepared outside the timing)."""
    world = setting.world()
    times = []
    for r in range(repeat):
        seed = world_seed(0, setting.key(), r)
        if kernel_only:
            args = kernel_args(setting, world, seed)
            t0 = time.perf_counter()
            run_world(*args)
        else:
            t0 = time.perf_counter()
            run_one(setting, world, r, seed)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--no-sweep", action="store_true")
    p.add_argument("--scaling-robots", type=int, default=20)
    p.add_argument("--scaling-steps", type=int, default=2000)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)

    # Compile (or load from the cache) outside the timings.
    run_one(Setting(law="global", robots=2, t_back="dynamic", width=8, height=8, nodes=1, steps=20),
            Setting(law="global", robots=2, t_back="dynamic", width=8, height=8, nodes=1).world(), 0, 0)
    out: dict = {"throughput": [], "scaling": []}

    for law, t_back in (("local", 250), ("global", 250), ("local", "dynamic"), ("global", "dynamic"),
                        ("random", math.inf)):
        s = Setting(law=law, robots=50, t_back=t_back)
        sec = _median_run_s(s, args.repeat)
        out["throughput"].append({"setting": s.label, "seconds": sec,
                                  "robot_steps_per_s": s.robots * s.steps / sec})

    if not args.no_sweep:
        settings = paper_settings()
        t0 = time.perf_counter()
        results = run_sweep(settings, reps=10)
        out["sweep"] = {"runs": len(results), "wall_s": time.perf_counter() - t0}

    for law in ("local", "global"):
        base: dict[str, float] = {}
        for side in (200, 632, 2000):
            s = Setting(law=law, robots=args.scaling_robots, t_back="dynamic", width=side, height=side,
                        steps=args.scaling_steps)
            row = {"law": law, "side": side}
            for what, kernel_only in (("run", False), ("kernel", True)):
                per_step = _median_run_s(s, args.repeat, kernel_only) / (s.robots * s.steps)
                base.setdefault(what, per_step)
                row[f"{what}_us_per_robot_step"] = per_step * 1e6
                row[f"{what}_ratio_to_200"] = per_step / base[what]
            out["scaling"].append(row)

    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print("robot-steps per second (50 robots, 200 x 200, 2000 steps, one core, median):")
    for row in out["throughput"]:
        print(f"  {row['setting']:32} {row['robot_steps_per_s'] / 1e6:6.2f} M/s  ({row['seconds']:.2f} s)")
    if "sweep" in out:
        print(f"full default sweep: {out['sweep']['runs']} runs in {out['sweep']['wall_s']:.1f} s")
    print(f"time per robot-step by grid side ({args.scaling_robots} robots, {args.scaling_steps} steps, "
          "dynamic t_back), end to end and kernel only:")
    for row in out["scaling"]:
        print(f"  f_{row['law']:6} {row['side']:5} cells: run {row['run_us_per_robot_step']:7.3f} us"
              f" x{row['run_ratio_to_200']:.2f}   kernel {row['kernel_us_per_robot_step']:7.3f} us"
              f" x{row['kernel_ratio_to_200']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
