"""Persistent monitoring by law: idleness over a long run and the time to detect a target
that appears at a random cell and time. Not a test; prints a table.

    .venv/bin/python bench/bench_persistence.py [--steps 20000] [--robots 20] [--t-back 250]
        [--reps 3] [--targets 2000] [--laws local,global,global-finite,frontier,sector,random]

Each run records the cell every robot enters at every step (``sim.kernel.run_world``'s
visit log); from it, per AOI cell, the gaps between visits:

- idle mean: the time-average over the run of the mean idleness (time since the last visit,
  since t = 0 for a cell not yet visited) over the AOI's cells, the kernel's own count
  (``RunResult.idle_mission``);
- idle max: the longest any cell waited (between visits, before the first, or at the end);
- detection: targets appear at uniformly random (AOI cell, step); the delay to the first
  visit at or after that step; ``missed`` is the share not found by the last step.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pheromone.metrics import mission_idleness_from_sums  # noqa: E402
from sim.batch import Setting, kernel_args, world_seed  # noqa: E402
from sim.kernel import run_world  # noqa: E402


def long_run_metrics(log: np.ndarray, robots: int, steps: int, accessible: np.ndarray,
                     targets: int, rng: np.random.Generator) -> dict[str, float]:
    cells = log.astype(np.int64)
    times = np.arange(cells.size, dtype=np.int64) // robots + 1
    span = steps + 2
    keys = np.unique(cells * span + times)  # one key per (cell, step) visited, sorted
    c, t = keys // span, keys % span
    first = np.ones(keys.size, dtype=bool)
    first[1:] = c[1:] != c[:-1]
    prev = np.where(first, 0, np.concatenate([[0], t[:-1]]))
    gaps = t - prev
    last_of = np.ones(keys.size, dtype=bool)
    last_of[:-1] = c[:-1] != c[1:]
    acc_flat = np.flatnonzero(accessible.ravel())
    last = np.zeros(accessible.size, dtype=np.int64)
    last[c[last_of]] = t[last_of]
    open_gaps = steps - last[acc_flat]
    idle_max = max(int(gaps.max(initial=0)), int(open_gaps.max(initial=0)))
    tc = rng.choice(acc_flat, size=targets)
    tt = rng.integers(0, steps, size=targets)
    idx = np.searchsorted(keys, tc * span + tt)
    hit = idx < keys.size
    hit[hit] = c[idx[hit]] == tc[hit]
    delay = np.where(hit, t[np.minimum(idx, keys.size - 1)] - tt, steps - tt)
    return {
        "idle_max": float(idle_max),
        "detect_mean": float(delay[hit].mean()) if hit.any() else math.nan,
        "detect_median": float(np.median(np.where(hit, delay, np.inf))),
        "missed": float(1 - hit.mean()),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--t-back", default="250")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--targets", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--laws", default="local,global,global-finite,frontier,sector,random")
    args = p.parse_args()
    tb = args.t_back if args.t_back in ("dynamic", "swarm") else float(args.t_back)
    print(f"{args.robots} robots, t_back {args.t_back}, {args.steps} steps, 200 x 200, 16 nodes, "
          f"{args.reps} reps, {args.targets} targets per run (medians over reps)")
    print(f"{'law':14} {'idle mean':>9} {'idle max':>9} {'detect mean':>11} {'median':>7} "
          f"{'missed':>7} {'coverage':>8} {'s/run':>6}")
    for law in args.laws.split(","):
        setting = Setting(law=law, robots=args.robots, t_back=math.inf if law == "random" else tb,
                          steps=args.steps)
        world = setting.world()
        rows, walls = [], []
        for rep in range(args.reps):
            seed = world_seed(args.seed, setting.key(), rep)
            log = np.zeros(args.steps * args.robots, dtype=np.int32)
            t0 = time.perf_counter()
            _, _, counts, _, _ = run_world(kernel_args(setting, world, seed, visit_log=log))
            walls.append(time.perf_counter() - t0)
            m = long_run_metrics(log, args.robots, args.steps, world.grid.accessible,
                                 args.targets, np.random.default_rng(seed))
            cells = world.grid.interior_cells
            m["coverage"] = float(counts[0] / cells)
            m["idle_mean"] = mission_idleness_from_sums(int(counts[6]), cells, args.steps)
            rows.append(m)
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        print(f"{law:14} {med['idle_mean']:9.0f} {med['idle_max']:9.0f} {med['detect_mean']:11.0f} "
              f"{med['detect_median']:7.0f} {med['missed']:7.1%} {med['coverage']:8.1%} "
              f"{statistics.median(walls):6.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
