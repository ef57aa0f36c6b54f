"""What a node's version vector costs as a mission's deltas pile up (protocol/versions.py).

Fifty robots, each with N deltas in order (N = 14, 200, 2000: about the paper-scale
rehearsal, then a long field mission's history), and a peer that lacks the last three of one
robot. Times what every sync answer and every exchange's download ask of the version: what
the peer lacks (``missing_from``) and the version's wire form (``to_wire``), median of 7 rounds
of 50 calls. ``--base TREE`` loads another tree's ``protocol/versions.py`` and times it the
same way, round by round in turn, for a side-by-side ratio.

    .venv/bin/python bench/bench_versions.py
    .venv/bin/python bench/bench_versions.py --base /tmp/perf-base
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType

ROBOTS = 50
CALLS = 50
ROUNDS = 7


def _load(tree: Path, name: str) -> ModuleType:
    path = tree / "protocol" / "versions.py"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"bench_versions: no {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _round_ms(versions: ModuleType, per_robot: int) -> float:
    v = versions.Version()
    for seq in range(1, per_robot + 1):
        for r in range(ROBOTS):
            v.add(f"r{r:02d}", seq)
    peer = v.to_wire()
    peer["r07"] = [(1, per_robot - 3)]
    t0 = time.perf_counter()
    for _ in range(CALLS):
        v.missing_from(peer)
        v.to_wire()
    return (time.perf_counter() - t0) / CALLS * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, help="another tree, timed side by side")
    args = ap.parse_args()
    here = _load(Path(__file__).resolve().parent.parent, "versions_here")
    base = _load(args.base, "versions_base") if args.base else None
    for per_robot in (14, 200, 2000):
        ours, theirs = [], []
        for _ in range(ROUNDS):
            ours.append(_round_ms(here, per_robot))
            if base is not None:
                theirs.append(_round_ms(base, per_robot))
        line = (f"{ROBOTS * per_robot:7d} deltas: missing_from + to_wire "
                f"{statistics.median(ours):8.3f} ms ({min(ours):.3f}-{max(ours):.3f})")
        if base is not None:
            line += (f"  base {statistics.median(theirs):8.3f} ms  ratio "
                     f"{statistics.median(o / t for o, t in zip(ours, theirs, strict=True)):.3f}")
        print(line)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
