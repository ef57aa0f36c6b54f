"""Benchmark of the analysis of recordings (a benchmark, not a test): this tree's
``review.analysis.analyse`` and ``sim.mission_summary.summarize`` against another commit's,
side by side in one run on the same logs (median of --repeat runs, the four timed in turn
within each run).

    .venv/bin/python bench/bench_review.py runs/mission/<time>        # a mission's recordings
    .venv/bin/python bench/bench_review.py --synthetic                # tests/helpers_synthetic
    .venv/bin/python bench/bench_review.py DIR --rev 596c3f7 --json

``--rev`` (default ``HEAD~1``) is the commit to compare with; its ``review`` package (the
analysis spans several modules) and ``sim/mission_summary.py`` are loaded from ``git archive``
beside this tree's, all but the reader: both sides read the logs with this tree's.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import io
import json
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import review
import sim
from review.reader import Run, open_runs

ROOT = Path(__file__).resolve().parents[1]
#: This tree's on both sides: what reads the logs, and the errors it raises.
SHARED = {"review.reader", "review.errors"}


def _swapped(name: str) -> bool:
    return (name.startswith("review.") and name not in SHARED) or name == "sim.mission_summary"


def _modules_at(rev: str, tmp: Path) -> tuple[ModuleType, ModuleType] | None:
    """``review.analysis`` and ``sim.mission_summary`` as of commit ``rev``, with the modules
    they import from ``review`` as of ``rev`` too; None if ``rev`` has no such analysis. This
    tree's modules are back in place afterwards (the old ones keep what they imported)."""
    proc = subprocess.run(
        ["git", "archive", rev, "review", "sim/mission_summary.py"], cwd=ROOT, capture_output=True
    )
    if proc.returncode != 0:
        return None
    tree = tmp / "rev"
    with tarfile.open(fileobj=io.BytesIO(proc.stdout)) as archive:
        archive.extractall(tree, filter="data")
    ours = {name: module for name, module in sys.modules.items() if _swapped(name)}
    packages = {pkg: dict(vars(pkg)) for pkg in (review, sim)}  # submodules are attributes
    for name in ours:
        del sys.modules[name]
    review.__path__, sim.__path__ = [str(tree / "review")], [str(tree / "sim")]
    try:
        return importlib.import_module("review.analysis"), importlib.import_module("sim.mission_summary")
    finally:
        for name in [n for n in sys.modules if _swapped(n)]:
            del sys.modules[name]
        sys.modules.update(ours)
        for pkg, before in packages.items():
            for name in set(vars(pkg)) - set(before):
                delattr(pkg, name)
            for name, value in before.items():
                setattr(pkg, name, value)


def _interleaved_medians(jobs: dict[str, Callable[[], Any]], repeat: int) -> dict[str, float]:
    """Median seconds of each job, the jobs run in turn within each repetition (so a change in
    the machine's load during the run weighs on all of them alike)."""
    times: dict[str, list[float]] = {name: [] for name in jobs}
    for _ in range(repeat):
        for name, fn in jobs.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def _synthetic(directory: Path) -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from helpers_synthetic import generate, mission_doc

    generate(directory, robots=10, steps=2000, doc=mission_doc(width_cells=100, height_cells=100))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("directory", nargs="?", type=Path, help="a mission's recordings")
    parser.add_argument("--synthetic", action="store_true", help="10 robots, 2000 steps, 100 x 100")
    parser.add_argument("--rev", default="HEAD~1", help="the commit to compare with")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        directory = args.directory
        if directory is None:
            if not args.synthetic:
                parser.error("give a directory of recordings or --synthetic")
            directory = tmp / "logs"
            _synthetic(directory)
        (run,) = open_runs([directory])
        files = [f.path for f in run.files]
        grid = run.config.grid
        start = (grid.shape[0] // 2, grid.shape[1] // 2)  # the runner's start cell
        messages = sum(1 for _ in Run(run.mission, run.config_doc, run.files).messages())
        import review.analysis
        import sim.mission_summary

        sides = [("this tree", (review.analysis, sim.mission_summary))]
        at_rev = _modules_at(args.rev, tmp)
        if at_rev is not None:
            sides.insert(0, (args.rev, at_rev))
        jobs: dict[str, Callable[[], Any]] = {}
        for label, (analysis, summary) in sides:
            jobs[f"analyse|{label}"] = functools.partial(analysis.analyse, run)
            jobs[f"summarize|{label}"] = functools.partial(summary.summarize, files, grid, start)
        medians = _interleaved_medians(jobs, args.repeat)
        rows: dict[str, dict[str, float]] = {"analyse": {}, "summarize": {}}
        for key, seconds in medians.items():
            name, label = key.split("|")
            rows[name][label] = seconds
    out = {"logs": str(directory), "files": len(files), "messages": messages, "median_s": rows}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{directory}: {len(files)} files, {messages} messages; median of {args.repeat} runs")
    print(f"  {'':<10} {args.rev:>12} {'this tree':>12} {'ratio':>7} {'msgs/s':>10}")
    for name, row in rows.items():
        old, new = row.get(args.rev), row.get("this tree")
        ratio = f"{new / old:.2f}" if old and new else "-"
        old_text = f"{old:.3f} s" if old is not None else "-"
        new_text = f"{new:.3f} s" if new is not None else "-"
        rate = f"{messages / new:,.0f}" if new else "-"
        print(f"  {name:<10} {old_text:>12} {new_text:>12} {ratio:>7} {rate:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
