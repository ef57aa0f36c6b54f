"""``swarm-review plot``: coverage, MSE, idleness and t_back against time, one line per run
(a run is labelled by mission, law and t_back), from :func:`review.analysis.analyse`.

The x axis is mission time by default: the mission step (the stepped clock's tick in a
simulated mission, :mod:`review.analysis`), so a simulated mission's plots start at step 0
whatever its processes spent starting and compiling; ``time_axis="log"`` plots against log
time (seconds since the first process started), the wall clock of a field mission.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from review.errors import ReviewError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from review.results import CoverageMetrics, RunSummary, TBackPoint

TimeAxis = Literal["mission", "log"]
X_LABEL = {
    "mission": "mission step (one cell per step; a simulation's stepped clock tick)",
    "log": "log time since the first process started (s)",
}
#: The idleness's unit on each axis: in steps against steps, seconds against seconds
IDLE_UNIT = {"mission": "steps", "log": "s"}


def _x(point: CoverageMetrics | TBackPoint, time_axis: TimeAxis) -> float:
    return point.step if time_axis == "mission" else point.t_s


def _idleness(s: CoverageMetrics, time_axis: TimeAxis) -> tuple[float, float, float]:
    """(mean, max, mean averaged since the start) in the axis's unit."""
    if time_axis == "mission":
        return s.idleness_mean_steps, s.idleness_max_steps, s.idleness_average_steps
    return s.idleness_mean_s, s.idleness_max_s, s.idleness_average_s


def plot_runs(results: list[RunSummary], out_dir: Path, time_axis: TimeAxis = "mission") -> list[Path]:
    """Write ``coverage.png``, ``mse.png``, ``idleness.png`` and ``t_back.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReviewError(f"{out_dir}: cannot create the output directory: {exc.strerror}") from None
    unit = IDLE_UNIT[time_axis]
    written: list[Path] = []
    for name, ylabel in (
        ("coverage", "coverage (share of AOI cells visited)"),
        ("mse", "MSE of pheromone density (Section 6.2)"),
    ):
        fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
        try:
            for res in results:
                series = res.series
                ys = [s.coverage if name == "coverage" else s.mse for s in series]
                ax.plot([_x(s, time_axis) for s in series], ys, label=res.label)
            if name == "coverage":
                ax.set_ylim(0, 1.02)
            written.append(_finish(fig, ax, time_axis, ylabel, out_dir / f"{name}.png"))
        finally:
            plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    try:
        for res in results:
            xs = [_x(s, time_axis) for s in res.series]
            idle = [_idleness(s, time_axis) for s in res.series]
            (line,) = ax.plot(xs, [i[0] for i in idle], label=f"{res.label} mean")
            colour = line.get_color()
            ax.plot(xs, [i[1] for i in idle], ls=":", color=colour, label=f"{res.label} max")
            ax.plot(
                xs,
                [i[2] for i in idle],
                ls="--",
                lw=0.8,
                color=colour,
                label=f"{res.label} mean, averaged since the start",
            )
        title = "idleness: how long AOI cells have waited for a visit (never visited: since the start)"
        ax.set_title(title, fontsize=8)
        written.append(_finish(fig, ax, time_axis, f"idleness ({unit})", out_dir / "idleness.png"))
    finally:
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    try:
        for res in results:
            prefix = f"{res.label} " if len(results) > 1 else ""
            for robot, points in res.t_back.items():
                ax.step(
                    [_x(p, time_axis) for p in points],
                    [p.t_back for p in points],
                    where="post",
                    label=f"{prefix}{robot}",
                )
        written.append(
            _finish(fig, ax, time_axis, "t_back (steps)", out_dir / "t_back.png", legend=len(ax.lines) <= 16)
        )
    finally:
        plt.close(fig)
    return written


def _finish(fig: Figure, ax: Any, time_axis: TimeAxis, ylabel: str, path: Path, legend: bool = True) -> Path:
    ax.set_xlabel(X_LABEL[time_axis])
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend and ax.lines:
        ax.legend(fontsize=7)
    fig.tight_layout()
    try:
        fig.savefig(path)
    except OSError as exc:
        raise ReviewError(f"{path}: cannot write the PNG: {exc.strerror}") from None
    return path
