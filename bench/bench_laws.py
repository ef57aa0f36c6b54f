"""Laws and t_back schemes beyond the paper, measured by a study file (default
deploy/studies/laws.toml): not a test; prints the comparison and writes the runs as JSON.

    .venv/bin/python bench/bench_laws.py [STUDY.toml] [--workers N] [--out runs.json]

For each law against f_global at every (robots, t_back): the coverage difference and its
standard error (a law "beats" f_global there if the difference exceeds 3 standard errors), and
the density MSE of both. For each law and adaptive t_back scheme, coverage against the best
fixed t_back of that law at every swarm size, with the standard error of the difference
(``deploy/studies/tback.toml`` compares the schemes alone). Reads the agreed study format
itself (the settings go through ``sim.sweep.run_sweep``, seeded as any sweep).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
import tomllib
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pheromone.tback import ADAPTIVE, STALE_SHARE  # noqa: E402
from sim.batch import Setting  # noqa: E402
from sim.sweep import run_sweep  # noqa: E402


def study_settings(doc: dict) -> list[Setting]:
    """The settings of a study document: each group's cartesian product over ``base``."""
    base = dict(doc.get("base", {}))
    out: list[Setting] = []
    for group in doc["group"]:
        names = list(group)
        for values in itertools.product(*(group[k] for k in names)):
            fields = {**base, **dict(zip(names, values, strict=True))}
            if fields.get("t_back") == "inf":
                fields["t_back"] = math.inf
            out.append(Setting(**fields))
    return out


def _label(tb, stale_share: float = STALE_SHARE) -> str:
    if tb == "stale" and stale_share != STALE_SHARE:  # a p* other than the tuned one
        return f"stale p*={stale_share:g}"
    return tb if isinstance(tb, str) else ("inf" if math.isinf(tb) else f"{tb:g}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study", nargs="?", default="deploy/studies/laws.toml")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", default="out/laws/runs.json")
    args = p.parse_args()
    doc = tomllib.loads(Path(args.study).read_text())
    settings = study_settings(doc)
    t0 = time.perf_counter()
    results = run_sweep(settings, doc["reps"], seed=doc.get("seed", 0), workers=args.workers)
    wall = time.perf_counter() - t0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps([r.row() for r in results]))
    cov: dict[tuple, list[float]] = defaultdict(list)
    mse: dict[tuple, list[float]] = defaultdict(list)
    for r in results:
        k = (r.setting.law, r.setting.robots, _label(r.setting.t_back, r.setting.stale_share))
        cov[k].append(r.coverage)
        mse[k].append(r.mse)
    print(f"{len(results)} runs of {len(settings)} settings in {wall:.0f} s ({args.study})")
    laws = sorted({k[0] for k in cov} - {"global"})
    robots = sorted({k[1] for k in cov})
    t_backs = list(dict.fromkeys(k[2] for k in cov if k[0] == "global"))
    for law in laws:
        rows, beats, lower_mse, n = [], 0, 0, 0
        for nr, tb in itertools.product(robots, t_backs):
            a, b = np.array(cov.get((law, nr, tb), [])), np.array(cov.get(("global", nr, tb), []))
            if a.size < 2 or b.size < 2:
                continue
            d = a.mean() - b.mean()
            se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
            ma, mb = np.mean(mse[(law, nr, tb)]), np.mean(mse[("global", nr, tb)])
            n += 1
            beats += d > 3 * se
            lower_mse += ma < mb
            rows.append(f"  N={nr:2} t_back={tb:>7}: {a.mean():.3f} vs {b.mean():.3f}  "
                        f"diff {d:+.3f} = {d / se if se else math.inf:+5.1f} SE  "
                        f"mse {ma:.2f} vs {mb:.2f}")
        if n:
            print(f"\n{law} vs global: beats by 3 SE in {beats}/{n} settings, lower MSE in "
                  f"{lower_mse}/{n}")
            print("\n".join(rows))
    print("\nadaptive t_back against the best fixed t_back of the same law:")
    for law in sorted({k[0] for k in cov}):
        schemes = [tb for tb in t_backs if tb.split()[0] in ADAPTIVE]
        fixed = [tb for tb in t_backs if tb not in schemes]
        for scheme in schemes:
            cells = []
            ok = 0
            for nr in robots:
                s = cov.get((law, nr, scheme))
                means = {tb: np.mean(cov[(law, nr, tb)]) for tb in fixed if (law, nr, tb) in cov}
                if not s or not means:
                    continue
                best = max(means, key=means.__getitem__)
                fx = cov[(law, nr, best)]
                se = math.sqrt(np.var(s, ddof=1) / len(s) + np.var(fx, ddof=1) / len(fx))
                d = float(np.mean(s) - means[best])
                ok += d >= 0
                cells.append(f"N={nr}: {np.mean(s):.3f} vs {means[best]:.3f} (t_back {best}, "
                             f"{d:+.3f} = {d / se if se else math.inf:+.1f} SE)")
            if cells:
                print(f"  {law:13} {scheme:11} at least the best fixed for {ok}/{len(cells)}:\n    "
                      + "\n    ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
