"""Cost of paths by water (pheromone.waterpaths; a benchmark, not a test).

Builds the water field of 16 lattice nodes on a W x H grid with islands (seeded rectangles
and a headland: no open water, so the field is built) and prints:

  - the field's build time (plain numpy, the same code in the robot agent and the batch
    simulator), median over ``--repeat`` builds, and its peak traced memory (tracemalloc:
    numpy's allocations) against the result's own bytes and the 16 per-node float64 fields
    it replaces;
  - the cost of one decision from the field (``nearest_by_water`` then ``visit_step`` from
    random water cells toward their nearest node), plain Python (the agent, one per
    waypoint) and compiled by numba (the batch kernel), median per decision;
  - the open rectangle of the same size: no field at all.

With ``--kernel`` it times batch worlds on the paper's rectangle instead (20 robots,
200 x 200, 2000 steps, median of 5 worlds after one to compile), where the field is never
read: run it from this tree and from a base tree (``PYTHONPATH=BASE``) in turn.

    .venv/bin/python bench/bench_waterpaths.py                 # 2000 x 2000, 16 nodes
    .venv/bin/python bench/bench_waterpaths.py --size 200 --repeat 5
    .venv/bin/python bench/bench_waterpaths.py --kernel
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pheromone.grid import lattice_nodes  # noqa: E402
from pheromone.waterpaths import nearest_by_water, visit_step, water_paths  # noqa: E402


def island_grid(size: int, nodes: np.ndarray, seed: int) -> np.ndarray:
    """``size`` x ``size`` interior cells and a border, 40 rectangular islands (each up to a
    tenth of the side) and a headland from the west shore, none on a node."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size + 2, size + 2), dtype=bool)
    acc[1:-1, 1:-1] = True
    for _ in range(40):
        a, b = rng.integers(2, size - size // 10, size=2)
        acc[a:a + rng.integers(2, size // 10), b:b + rng.integers(2, size // 10)] = False
    acc[1:size // 2, size // 3:size // 3 + max(1, size // 50)] = False  # the headland
    for i, j in nodes:
        acc[i - 1:i + 2, j - 1:j + 2] = True
    return acc


def decisions(acc, nodes, water, cells, fn):
    """Median seconds of ``fn`` (nearest then one step) over ``cells``."""
    times = []
    for i, j in cells:
        t0 = time.perf_counter()
        fn(int(i), int(j), nodes, acc, *water.kernel_args())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def decide(i, j, nodes, acc, open_water, dist, label):
    t = nearest_by_water(i, j, nodes, acc, open_water, dist, label)
    return visit_step(i, j, t, nodes, acc, open_water, dist, label)


def kernel_worlds() -> str:
    """Median ms a world of three rectangle settings in the batch simulator."""
    from pheromone.tback import AdaptiveKind
    from sim.batch import Setting, simulate

    out = []
    cases: tuple[tuple[str, float | AdaptiveKind, str], ...] = (
        ("local", 250.0, "normative"), ("global", "dynamic", "normative"),
        ("local", 100.0, "t_back-cycle"))
    for law, t_back, name in cases:
        setting = Setting(law=law, robots=20, t_back=t_back, steps=2000, reading=name)
        simulate(setting, reps=1, seed=0)  # compiles
        times = []
        for rep in range(5):
            t0 = time.perf_counter()
            simulate(setting, reps=1, seed=rep)
            times.append(time.perf_counter() - t0)
        out.append(f"{law}/t_back={t_back}/{name} {statistics.median(times) * 1e3:.1f} ms")
    return "; ".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=2000, help="interior cells per side")
    p.add_argument("--nodes", type=int, default=16)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--decisions", type=int, default=200)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--kernel", action="store_true", help="time rectangle worlds instead")
    args = p.parse_args(argv)
    if args.kernel:
        print(kernel_worlds())
        return 0
    nodes = lattice_nodes(args.size, args.size, args.nodes)
    acc = island_grid(args.size, nodes, args.seed)
    m = acc.shape[0]
    print(f"grid {m} x {m} ({int(acc.sum()):,} water cells), {args.nodes} nodes, 40 islands")

    builds, peaks = [], []
    for _ in range(args.repeat):
        tracemalloc.start()
        t0 = time.perf_counter()
        water = water_paths(acc, nodes)
        builds.append(time.perf_counter() - t0)
        peaks.append(tracemalloc.get_traced_memory()[1] / 1e6)
        tracemalloc.stop()
    assert not water.open_water
    kept = (water.dist.nbytes + water.label.nbytes) / 1e6
    per_node = args.nodes * acc.size * 8 / 1e6
    print(f"field build (numpy): median {statistics.median(builds):.2f} s of {args.repeat} "
          f"({', '.join(f'{b:.2f}' for b in builds)}); peak traced {max(peaks):.1f} MB; "
          f"kept {kept:.1f} MB (int32 length + int16 label a cell); "
          f"{args.nodes} per-node float64 fields would be {per_node:.0f} MB")

    rng = np.random.default_rng(args.seed)
    water_cells = np.argwhere(acc)
    cells = water_cells[rng.choice(len(water_cells), size=args.decisions, replace=False)]
    plain = decisions(acc, nodes, water, cells, decide)
    from numba import njit

    from pheromone._jit import compile_kernels

    compile_kernels()
    decide_c = njit(decide)
    decide_c(int(cells[0][0]), int(cells[0][1]), nodes, acc, *water.kernel_args())  # compile
    fast = decisions(acc, nodes, water, cells, decide_c)
    print(f"one decision (nearest by water + one step), median of {args.decisions}: plain "
          f"Python {plain * 1e6:.0f} us, compiled {fast * 1e6:.1f} us")

    rect = np.zeros_like(acc)
    rect[1:-1, 1:-1] = True
    t0 = time.perf_counter()
    open_water = water_paths(rect, nodes)
    print(f"open rectangle: open_water={open_water.open_water}, "
          f"{(time.perf_counter() - t0) * 1e3:.0f} ms, no field")
    return 0


if __name__ == "__main__":
    sys.exit(main())
