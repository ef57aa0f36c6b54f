"""Sweep outputs: every run as CSV and JSON, a table per metric over the study's axes (mean and
standard error), plots that follow the axes, and, for a study over the paper's axes (law,
robots, t_back), plots in the style of Figures 6, 8 and 9 and a check of each claim of the
paper's Section 6.1 against our numbers, one column per reading when readings are an axis."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.batch import RunResult, Setting
from sim.figures import Figure, draw_all, pyplot, save_png, set_margins

if TYPE_CHECKING:
    from sim.study import Study

#: The axes of the paper's Section 6.1 study; a study over these (and readings) gets the claims.
PAPER_AXES = frozenset({"law", "robots", "t_back"})
#: The axis whose values each get their own column of claims (the named readings, pheromone.readings).
READING_AXIS = "reading"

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


def run_row(result: RunResult) -> dict:
    """``RunResult.row()`` and every Setting field it leaves out (t_back0, delta_t, ...)."""
    row = result.row()
    for f in dataclasses.fields(Setting):
        if f.name not in row:
            row[f.name] = getattr(result.setting, f.name)
    return row


def write_runs(results: list[RunResult], out_dir: Path) -> tuple[Path, Path]:
    """``runs.csv`` and ``runs.json``: one row per run."""
    rows = [run_row(r) for r in results]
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
    plt = pyplot()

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
    set_margins(fig, left=0.6, right=0.1, bottom=0.5, top=0.8, wgap=0.2, hgap=0.75)
    return save_png(fig, path)


def plot_t_back(table: Table, results: list[RunResult], law: str, path: Path, figure: int) -> Path:
    """Figures 8 and 9: coverage against t_back per swarm size, with dynamic t_back beside
    (red box), the black line linking the means of the fixed values."""
    plt = pyplot()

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
    set_margins(fig, left=0.65, right=0.1, bottom=0.75, top=0.65, wgap=0.55)
    return save_png(fig, path)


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
        pairs: list[tuple[float, float]] = []
        worst: tuple[float, int, float] | None = None
        for n_r in table.robots:
            for tb in fixed:
                a, b = table.get(better, n_r, tb), table.get(worse, n_r, tb)
                if a and b:
                    pairs.append((a.mean, b.mean))
                    gap = a.mean - b.mean
                    if worst is None or gap < worst[0]:
                        worst = (gap, n_r, tb)
        if not pairs or worst is None:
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
            cells = [table.get(law, n_r, tb) for n_r in table.robots]
            means = [c.mean for c in cells if c is not None]
            if len(means) == len(cells):
                rising.append(all(b >= a for a, b in zip(means, means[1:], strict=False)))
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
            by_tb = [(tb, c.mean) for tb in fixed if (c := table.get(law, n_r, tb)) is not None]
            if not by_tb:
                continue
            best = int(np.argmax([m for _, m in by_tb]))
            shapes.append((n_r, by_tb[best][0], 0 < best < len(by_tb) - 1))
        ok = sum(s[2] for s in shapes)
        ev = "; ".join(f"{n_r} robots: best t_back {_label(tb)}" for n_r, tb, _ in shapes)
        claims.append(Claim(
            f"coverage of f_{law} first rises then falls as t_back grows (Figures 8, 9)",
            ok == len(shapes) if len(finite) >= 2 else None,
            f"the best fixed t_back lies strictly inside the range for {ok} of {len(shapes)} "
            f"swarm sizes ({ev})"))

    for law, paper in (("local", "better than any fixed t_back (Figure 8)"),
                       ("global", "a bit below the best fixed t_back but acceptable (Figure 9)")):
        rows: list[tuple[int, float, float, float, int, int]] = []
        for n_r in table.robots:
            dyn = table.get(law, n_r, "dynamic")
            fixed_cells = [c for tb in fixed if (c := table.get(law, n_r, tb)) is not None]
            if dyn and fixed_cells:
                best_mean = max(c.mean for c in fixed_cells)
                median = float(np.median([c.mean for c in fixed_cells]))
                rank = 1 + sum(c.mean > dyn.mean for c in fixed_cells)
                rows.append((n_r, dyn.mean, best_mean, median, rank, len(fixed_cells)))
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
    if g20 and all(c is not None for c in (*g20, *l50)):
        diffs = [a.mean - b.mean for a, b in zip(g20, l50, strict=True) if a and b]
        claims.append(Claim(
            "f_global with 20 robots is similar to f_local with 50 robots, except t_back = 50 (Section 6.1)",
            bool(max(abs(d) for d in diffs) <= 0.05),
            "global-20 minus local-50 over finite t_back > 50: " + ", ".join(f"{d:+.3f}" for d in diffs)
            + " (similar: within 0.05)"))
    return claims


def axis_value(setting: Setting, axis: str) -> Any:
    return getattr(setting, axis)


def value_label(value: Any) -> str:
    """How a Setting value is shown in tables (t_back: 50, inf, dynamic)."""
    if value == "dynamic":
        return "dynamic"
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:g}"
    return str(value)


def fixed_fields(settings: Sequence[Setting]) -> dict[str, str]:
    """The Setting fields with one value over the whole study (the study's fixed world)."""
    out = {}
    for f in dataclasses.fields(Setting):
        values = {value_label(getattr(s, f.name)) for s in settings}
        if len(values) == 1:
            out[f.name] = values.pop()
    return out


def is_paper_study(study: Study) -> bool:
    """A study over the paper's axes (law, robots and t_back, with readings or not), whose
    numbers the claims of Section 6.1 can be judged on."""
    axes = set(study.axes) - {READING_AXIS}
    return {"law", "robots"} <= axes <= PAPER_AXES


def by_reading(study: Study, results: list[RunResult]) -> dict[Any, list[RunResult]]:
    """Results grouped by the value of the reading axis (one group, key None, without one)."""
    if READING_AXIS not in study.axes:
        return {None: results}
    groups: dict[Any, list[RunResult]] = defaultdict(list)
    for r in results:
        groups[axis_value(r.setting, READING_AXIS)].append(r)
    return dict(groups)


@dataclass(frozen=True)
class MetricCell:
    """One metric of one setting over its repetitions: mean and standard error."""

    values: tuple[float, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.values))

    @property
    def sem(self) -> float:
        v = np.asarray(self.values, dtype=float)
        return float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else 0.0


def metric_table(study: Study, results: list[RunResult], metric: str
                 ) -> tuple[list[str], list[tuple[str, ...]], list[str], dict]:
    """A metric over the study's axes: rows are the combinations of every axis but the last
    (in study order), columns the last axis's values; cells :class:`MetricCell`.

    Returns (row axes, row keys, column labels, {(row key, column label): cell})."""
    axes = list(study.axes)
    col_axis, row_axes = axes[-1], axes[:-1]
    values: dict[tuple[tuple[str, ...], str], list[float]] = defaultdict(list)
    rows: dict[tuple[str, ...], None] = {}
    cols: dict[str, None] = {}
    for r in results:
        row = tuple(value_label(axis_value(r.setting, a)) for a in row_axes)
        col = value_label(axis_value(r.setting, col_axis))
        rows.setdefault(row)
        cols.setdefault(col)
        values[(row, col)].append(float(getattr(r, metric)))
    cells = {k: MetricCell(tuple(v)) for k, v in values.items()}
    return row_axes, list(rows), list(cols), cells


def _metric_lines(study: Study, results: list[RunResult], metric: str) -> list[str]:
    row_axes, rows, cols, cells = metric_table(study, results, metric)
    header = [*row_axes, *(f"{study.axes[-1]}={c}" for c in cols)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        txt = [f"{c.mean:.4g} ({c.sem:.2g})" if (c := cells.get((row, col))) else "" for col in cols]
        lines.append("| " + " | ".join([*row, *txt]) + " |")
    return lines


def plot_metric(study: Study, results: list[RunResult], metric: str, path: Path) -> Path:
    """A metric against the study's first numeric axis (or its first axis), one line (mean,
    standard-error bars) per combination of the other axes."""
    plt = pyplot()

    axes = list(study.axes)

    def numeric(a: str) -> bool:
        return all(isinstance(axis_value(r.setting, a), int | float) for r in results)

    x_axis = next((a for a in axes if numeric(a) and len({axis_value(r.setting, a) for r in results}) > 1),
                  axes[0])
    others = [a for a in axes if a != x_axis]
    series: dict[tuple[str, ...], dict[Any, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in results:
        key = tuple(f"{a}={value_label(axis_value(r.setting, a))}" for a in others)
        series[key][axis_value(r.setting, x_axis)].append(float(getattr(r, metric)))
    is_num = numeric(x_axis)
    xs_all = sorted({x for s in series.values() for x in s}, key=lambda v: v if is_num else str(v))
    pos = {x: (x if is_num and math.isfinite(x) else i) for i, x in enumerate(xs_all)}
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for key, points in series.items():
        xs = [x for x in xs_all if x in points]
        cells = [MetricCell(tuple(points[x])) for x in xs]
        ax.errorbar([pos[x] for x in xs], [c.mean for c in cells], yerr=[c.sem for c in cells],
                    marker="o", capsize=3, label=", ".join(key) or metric)
    if not is_num or any(not math.isfinite(x) for x in xs_all):
        ax.set_xticks([pos[x] for x in xs_all], [value_label(x) for x in xs_all])
    ax.set_xlabel(x_axis)
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.01, 0.5), ncol=1 + len(series) // 24)
    ax.set_title(f"{study.name}: {metric} (mean, standard error)")
    # Its legend and labels vary with the study: the saved area is fitted to them instead.
    return save_png(fig, path, bbox_inches="tight")


def write_outputs(study: Study, results: list[RunResult], meta: dict, out_dir: Path,
                  workers: int = 1) -> tuple[list[Path], list[tuple[Any, Claim]]]:
    """Every output of a sweep: runs (CSV, JSON), the plots (drawn in ``workers`` processes,
    :func:`sim.figures.draw_all`), ``report.md``.

    Returns the files and the claims as (reading or None, claim)."""
    files: list[Path] = list(write_runs(results, out_dir))
    figures: list[Figure] = []
    claims: dict[Any, list[Claim]] = {}
    if is_paper_study(study):
        groups = by_reading(study, results)
        for reading, rs in groups.items():
            table = Table(rs)
            suffix = "" if reading is None else f"_{reading}"
            figures.append((plot_figure6, (table, out_dir / f"figure6_coverage_vs_robots{suffix}.png")))
            for law, fig in (("local", 8), ("global", 9)):
                if law in table.laws:
                    png = out_dir / f"figure{fig}_{law}_t_back{suffix}.png"
                    figures.append((plot_t_back, (table, rs, law, png, fig)))
            claims[reading] = check_claims(table)
    figures += [(plot_metric, (study, results, metric, out_dir / f"{metric}.png"))
                for metric in study.metrics]
    files += draw_all(figures, workers)
    files.append(write_report(study, results, claims, meta, out_dir / "report.md"))
    return files, [(reading, c) for reading, cs in claims.items() for c in cs]


def _claim_lines(claims: dict[Any, list[Claim]]) -> list[str]:
    """The claims table: verdict and evidence, one column per reading when there are several."""
    if list(claims) == [None]:
        lines = ["| claim | verdict | evidence |", "|---|---|---|"]
        return lines + [f"| {c.text} | **{c.verdict()}** | {c.evidence} |" for c in claims[None]]
    texts = list(dict.fromkeys(c.text for cs in claims.values() for c in cs))
    lines = ["| claim | " + " | ".join(f"reading {r}" for r in claims) + " |",
             "|---|" + "---|" * len(claims)]
    for text in texts:
        cells = []
        for cs in claims.values():
            c = next((c for c in cs if c.text == text), None)
            cells.append(f"**{c.verdict()}**: {c.evidence}" if c else "")
        lines.append(f"| {text} | " + " | ".join(cells) + " |")
    return lines


def write_report(study: Study, results: list[RunResult], claims: dict[Any, list[Claim]], meta: dict,
                 path: Path) -> Path:
    """The markdown report: what was run, the paper's claims and verdicts (for a study over
    the paper's axes), and a table of each metric over the study's axes."""
    title = ("the claims of Section 6.1 against our numbers" if claims else "")
    lines = [f"# Sweep report: study {study.name}" + (f", {title}" if title else ""), ""]
    if study.description:
        lines += [study.description, ""]
    lines += [f"- {k}: {v}" for k, v in meta.items()]
    lines += ["", "Semantics: docs/SPEC.md, \"Simulation semantics (normative)\"; nothing was tuned to",
              "match the paper. Coverage is the share of AOI cells any robot visited by the last step;",
              "MSE the density MSE of the deposits (docs/SPEC.md).", ""]
    if claims:
        lines += ["## Claims", "", *_claim_lines(claims)]
        lines += ["", "## Where we disagree with the paper", ""]
        disagree = [(r, c) for r, cs in claims.items() for c in cs if c.supported is False]
        lines += ([f"- {c.text}" + ("" if r is None else f" (reading {r})")
                   + f": our numbers do not support it ({c.evidence})." for r, c in disagree]
                  or ["- Nowhere: every claim tested is supported by these numbers."])
        lines.append("")
    for metric in study.metrics:
        lines += [f"## {metric}: mean (standard error) over {study.reps} repetitions", ""]
        lines += [*_metric_lines(study, results, metric), ""]
    path.write_text("\n".join(lines))
    return path
