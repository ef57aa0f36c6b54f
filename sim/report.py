"""Sweep outputs: every run as CSV and JSON, plots in the style of Figures 6, 8 and 9, and a
markdown report that checks each claim of the paper's Section 6.1 against our numbers."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.batch import RunResult, Setting

_LAW_STYLE = {"global": ("tab:blue", "f_global"), "local": ("tab:orange", "f_local"),
              "random": ("tab:gray", "f_random")}


@dataclass(frozen=True)
class Cell:
    """Coverage statistics of one setting over its repetitions."""

    setting: Setting
    values: tuple[float, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.values))

    @property
    def sem(self) -> float:
        """Standard error of the mean (0 for one repetition)."""
        v = np.asarray(self.values)
        return float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else 0.0


class Table:
    """Coverage by (law, robots, t_back), t_back being a float, inf, or "dynamic"."""

    def __init__(self, results: list[RunResult]) -> None:
        groups: dict[tuple, list[RunResult]] = defaultdict(list)
        for r in results:
            s = r.setting
            groups[(s.law, s.robots, s.t_back)].append(r)
        self.cells = {k: Cell(v[0].setting, tuple(x.coverage for x in v)) for k, v in groups.items()}
        self.robots = sorted({k[1] for k in self.cells})
        self.t_backs = sorted({k[2] for k in self.cells if k[0] != "random" and k[2] != "dynamic"})
        self.laws = [law for law in ("global", "local", "random") if any(k[0] == law for k in self.cells)]

    def get(self, law: str, robots: int, t_back: float | str) -> Cell | None:
        if law == "random":
            return next((c for k, c in self.cells.items() if k[0] == "random" and k[1] == robots), None)
        return self.cells.get((law, robots, t_back))


def write_runs(results: list[RunResult], out_dir: Path) -> tuple[Path, Path]:
    """``runs.csv`` and ``runs.json``: one row per run."""
    rows = [r.row() for r in results]
    csv_path, json_path = out_dir / "runs.csv", out_dir / "runs.json"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    json_path.write_text(json.dumps(rows, indent=1, allow_nan=True))
    return csv_path, json_path


def _label(t_back: float | str) -> str:
    if t_back == "dynamic":
        return "dyn"
    return "∞" if math.isinf(float(t_back)) else f"{float(t_back):g}"


def plot_figure6(table: Table, path: Path) -> Path:
    """Figure 6: coverage against swarm size, one panel per t_back, one line per law."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(table.t_backs)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False, sharey=True)
    for ax, tb in zip(axes.ravel(), table.t_backs, strict=False):
        for law in table.laws:
            cells = [table.get(law, n_r, tb) for n_r in table.robots]
            xs = [n_r for n_r, c in zip(table.robots, cells, strict=True) if c]
            ys = [c.mean for c in cells if c]
            es = [c.sem for c in cells if c]
            color, name = _LAW_STYLE[law]
            ax.errorbar(xs, ys, yerr=es, marker="o", color=color, label=name, capsize=3)
        ax.set_title(f"t_back = {_label(tb)}")
        ax.set_xlabel("robots")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("coverage")
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.suptitle("Coverage against swarm size (cf. Figure 6)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_t_back(table: Table, results: list[RunResult], law: str, path: Path, figure: int) -> Path:
    """Figures 8 and 9: coverage against t_back per swarm size, with dynamic t_back beside
    (red box), the black line linking the means of the fixed values."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(table.robots), figsize=(3.6 * len(table.robots), 3.4), squeeze=False)
    for ax, n_r in zip(axes[0], table.robots, strict=True):
        data, labels, colors = [], [], []
        for tb in [*table.t_backs, "dynamic"]:
            c = table.get(law, n_r, tb)
            if c:
                data.append(c.values)
                labels.append(_label(tb))
                colors.append("red" if tb == "dynamic" else "black")
        if not data:
            continue
        box = ax.boxplot(data, patch_artist=True, widths=0.6)
        for patch, col in zip(box["boxes"], colors, strict=True):
            patch.set_facecolor("white")
            patch.set_edgecolor(col)
        fixed = [i for i, col in enumerate(colors) if col == "black"]
        ax.plot([i + 1 for i in fixed], [float(np.mean(data[i])) for i in fixed], "k-", lw=1)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=60, fontsize=7)
        ax.set_title(f"{n_r} robots")
        ax.set_xlabel("t_back")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("coverage")
    fig.suptitle(f"Effect of t_back on f_{law} (cf. Figure {figure}); red: dynamic t_back")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class Claim:
    text: str
    supported: bool | None
    evidence: str

    def verdict(self) -> str:
        return {True: "supported", False: "NOT supported", None: "not tested"}[self.supported]


def _share(pairs: list[tuple[float, float]]) -> tuple[int, int]:
    return sum(a > b for a, b in pairs), len(pairs)


def check_claims(table: Table) -> list[Claim]:
    """Each claim of Section 6.1, judged on mean coverage per setting."""
    claims: list[Claim] = []
    fixed = table.t_backs

    def order_claim(better: str, worse: str, text: str) -> None:
        pairs, worst = [], None
        for n_r in table.robots:
            for tb in fixed:
                a, b = table.get(better, n_r, tb), table.get(worse, n_r, tb)
                if a and b:
                    pairs.append((a.mean, b.mean))
                    gap = a.mean - b.mean
                    if worst is None or gap < worst[0]:
                        worst = (gap, n_r, tb)
        if not pairs:
            claims.append(Claim(text, None, f"no {better}/{worse} pairs in this sweep"))
            return
        wins, total = _share(pairs)
        ev = (f"{better} has the higher mean coverage in {wins} of {total} (robots, t_back) settings; "
              f"smallest margin {worst[0]:+.3f} at {worst[1]} robots, t_back {_label(worst[2])}")
        claims.append(Claim(text, wins == total, ev))

    order_claim("global", "local", "f_global beats f_local for every swarm size and t_back (Figure 6)")
    order_claim("local", "random", "f_local beats f_random for every swarm size and t_back (Figure 6)")
    order_claim("global", "random", "f_global beats f_random for every swarm size and t_back (Figure 6)")

    for law in ("local", "global"):
        if law not in table.laws or len(table.robots) < 2:
            continue
        rising = []
        for tb in fixed:
            means = [table.get(law, n_r, tb) for n_r in table.robots]
            if all(means):
                rising.append(all(b.mean >= a.mean for a, b in zip(means, means[1:], strict=False)))
        claims.append(Claim(
            f"coverage of f_{law} grows with swarm size (Figure 6)",
            all(rising) if rising else None,
            f"non-decreasing in swarm size for {sum(rising)} of {len(rising)} t_back values"))

    for law in ("local", "global"):
        finite = [tb for tb in fixed if math.isfinite(tb)]
        if law not in table.laws or len(fixed) < 3:
            continue
        shapes = []
        for n_r in table.robots:
            means = [table.get(law, n_r, tb).mean for tb in fixed if table.get(law, n_r, tb)]
            best = int(np.argmax(means))
            shapes.append((n_r, fixed[best], 0 < best < len(fixed) - 1))
        ok = sum(s[2] for s in shapes)
        ev = "; ".join(f"{n_r} robots: best t_back {_label(tb)}" for n_r, tb, _ in shapes)
        claims.append(Claim(
            f"coverage of f_{law} first rises then falls as t_back grows (Figures 8, 9)",
            ok == len(shapes) if len(finite) >= 2 else None,
            f"the best fixed t_back lies strictly inside the range for {ok} of {len(shapes)} "
            f"swarm sizes ({ev})"))

    for law, paper in (("local", "better than any fixed t_back (Figure 8)"),
                       ("global", "a bit below the best fixed t_back but acceptable (Figure 9)")):
        rows = []
        for n_r in table.robots:
            dyn = table.get(law, n_r, "dynamic")
            fixed_cells = [table.get(law, n_r, tb) for tb in fixed if table.get(law, n_r, tb)]
            if dyn and fixed_cells:
                best = max(c.mean for c in fixed_cells)
                median = float(np.median([c.mean for c in fixed_cells]))
                rank = 1 + sum(c.mean > dyn.mean for c in fixed_cells)
                rows.append((n_r, dyn.mean, best, median, rank, len(fixed_cells)))
        if not rows:
            continue
        bar = 2 if law == "local" else 3  # index of the best (local) or median (global) fixed
        supported = all(r[1] >= r[bar] for r in rows)
        ev = "; ".join(f"{r[0]} robots: dynamic {r[1]:.3f} vs best fixed {r[2]:.3f} "
                       f"(ranks {r[4]} of {r[5] + 1})" for r in rows)
        crit = "at least the best fixed" if law == "local" else "at least the median fixed"
        claims.append(Claim(f"dynamic t_back with f_{law} is {paper}; judged as {crit}", supported, ev))

    g20 = [table.get("global", 20, tb) for tb in fixed if math.isfinite(tb) and tb != 50]
    l50 = [table.get("local", 50, tb) for tb in fixed if math.isfinite(tb) and tb != 50]
    if all(g20) and all(l50) and g20:
        diffs = [a.mean - b.mean for a, b in zip(g20, l50, strict=True)]
        claims.append(Claim(
            "f_global with 20 robots is similar to f_local with 50 robots, except t_back = 50 (Section 6.1)",
            bool(max(abs(d) for d in diffs) <= 0.05),
            "global-20 minus local-50 over finite t_back > 50: " + ", ".join(f"{d:+.3f}" for d in diffs)
            + " (similar: within 0.05)"))
    return claims


def write_report(table: Table, claims: list[Claim], meta: dict, path: Path) -> Path:
    """The markdown report: what was run, the claims and verdicts, the table of means."""
    lines = ["# Sweep report: the claims of Section 6.1 against our numbers", ""]
    lines += [f"- {k}: {v}" for k, v in meta.items()]
    lines += ["", "Semantics: DESIGN.md, \"Simulation semantics (normative)\"; nothing was tuned to",
              "match the paper. Coverage is the share of AOI cells any robot visited by the last step.", "",
              "## Claims", "", "| claim | verdict | evidence |", "|---|---|---|"]
    lines += [f"| {c.text} | **{c.verdict()}** | {c.evidence} |" for c in claims]
    disagree = [c for c in claims if c.supported is False]
    lines += ["", "## Where we disagree with the paper", ""]
    lines += ([f"- {c.text}: our numbers do not support it ({c.evidence})." for c in disagree]
              or ["- Nowhere: every claim tested is supported by these numbers."])
    lines += ["", "## Mean coverage (standard error)", ""]
    header = ["law", "robots", *[_label(tb) for tb in table.t_backs], "dynamic"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for law in table.laws:
        for n_r in table.robots:
            cells = [table.get(law, n_r, tb) for tb in [*table.t_backs, "dynamic"]]
            if law == "random":
                cells = [table.get(law, n_r, 0)] + [None] * len(table.t_backs)
            txt = [f"{c.mean:.3f} ({c.sem:.3f})" if c else "" for c in cells]
            lines.append(f"| {law} | {n_r} | " + " | ".join(txt) + " |")
    lines += ["", "f_random never visits a node; its row is shown under the first t_back column.", ""]
    path.write_text("\n".join(lines))
    return path
