"""``swarm-review plot``: coverage, MSE, idleness and t_back against time, one line per run
(a run is labelled by mission, law and t_back), from :func:`review.analysis.analyse`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from review.errors import ReviewError

PLOTS = {
    "coverage": ("coverage", "coverage (share of AOI cells visited)"),
    "mse": ("mse", "MSE of pheromone density (Section 6.2)"),
    "idleness": ("idleness_mean_s", "mean idleness (s)"),
}


def plot_runs(results: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Write ``coverage.png``, ``mse.png``, ``idleness.png`` and ``t_back.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReviewError(f"{out_dir}: cannot create the output directory: {exc.strerror}") from None
    written: list[Path] = []
    for name, (key, ylabel) in PLOTS.items():
        fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
        try:
            for res in results:
                series = res["series"]
                ax.plot([s["t_s"] for s in series], [s[key] for s in series], label=res["label"])
                if name == "idleness":
                    ax.plot(
                        [s["t_s"] for s in series],
                        [s["idleness_max_s"] for s in series],
                        ls=":",
                        lw=0.8,
                        color=ax.lines[-1].get_color(),
                        label=f"{res['label']} (max)",
                    )
            ax.set_xlabel("time since mission start (s)")
            ax.set_ylabel(ylabel)
            if name == "coverage":
                ax.set_ylim(0, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
            fig.tight_layout()
            written.append(_save(fig, out_dir / f"{name}.png"))
        finally:
            plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    try:
        for res in results:
            prefix = f"{res['label']} " if len(results) > 1 else ""
            for robot, points in res["t_back"].items():
                ax.step(
                    [p["t_s"] for p in points],
                    [p["t_back"] for p in points],
                    where="post",
                    label=f"{prefix}{robot}",
                )
        ax.set_xlabel("time since mission start (s)")
        ax.set_ylabel("t_back (steps)")
        ax.grid(alpha=0.3)
        if ax.lines and len(ax.lines) <= 16:
            ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(_save(fig, out_dir / "t_back.png"))
    finally:
        plt.close(fig)
    return written


def _save(fig, path: Path) -> Path:
    try:
        fig.savefig(path)
    except OSError as exc:
        raise ReviewError(f"{path}: cannot write the PNG: {exc.strerror}") from None
    return path
