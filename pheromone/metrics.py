"""Mission metrics over the AOI cells: coverage (Section 5.2), MSE of pheromone density
(Section 6.2, defined here), idleness and visits per cell."""

from __future__ import annotations

import numpy as np


def coverage(visited: np.ndarray, accessible: np.ndarray) -> float:
    """``P_c = c_visited / c_total`` (Section 5.2): share of AOI cells visited at least once."""
    return float(np.count_nonzero(visited & accessible)) / float(np.count_nonzero(accessible))


def density_mse(pheromone: np.ndarray, accessible: np.ndarray) -> float:
    """The "mean square error of the density of pheromone" of Section 6.2, which the paper does
    not define: the mean over AOI cells of ``(p / mean(p) - 1) ** 2`` (0 for a uniform map,
    docs/SPEC.md). Returns NaN for a map with no pheromone."""
    p = pheromone[accessible].astype(np.float64)
    mean = p.mean()
    if mean <= 0:
        return float("nan")
    return float(np.mean((p / mean - 1.0) ** 2))


def idleness(last_visit: np.ndarray, accessible: np.ndarray, now: float) -> tuple[float, float]:
    """Average and worst time since each AOI cell's last visit at time ``now``.

    ``last_visit`` holds the time of the last visit, or a negative value for never; a cell
    never visited counts as idle since time 0.
    """
    last = last_visit[accessible].astype(np.float64)
    idle = now - np.where(last < 0, 0.0, last)
    return float(idle.mean()), float(idle.max())


def visits_summary(visits: np.ndarray, accessible: np.ndarray) -> dict[str, float]:
    """Visits per AOI cell: mean, max, and the share of cells visited more than once."""
    v = visits[accessible]
    return {
        "mean": float(v.mean()),
        "max": float(v.max()),
        "revisited_share": float(np.count_nonzero(v > 1)) / float(v.size),
    }


def density_mse_from_sums(total: float, sum_sq: float, cells: int) -> float:
    """:func:`density_mse` from the map's running sums over the AOI's ``cells``: with
    ``mean = total / cells``, the mean of ``(p / mean - 1) ** 2`` is
    ``cells * sum_sq / total ** 2 - 1``. Integral sums are computed exactly (Python ints),
    so the result is the correctly rounded value. NaN for a map with no pheromone."""
    if total <= 0:
        return float("nan")
    if float(total).is_integer() and float(sum_sq).is_integer():
        t, q = int(total), int(sum_sq)
        return (cells * q - t * t) / (t * t)
    return cells * sum_sq / (total * total) - 1.0


def idleness_from_sums(covered: int, last_sum: int, last_least: int, cells: int,
                       now: int) -> tuple[float, float]:
    """:func:`idleness` from the ``covered`` cells' sum and least of their last-visit times;
    the ``cells - covered`` never visited count as idle since time 0 (closed form)."""
    mean = (cells * now - last_sum) / cells
    worst = now - (last_least if covered == cells else 0)
    return float(mean), float(worst)


def mission_idleness_from_sums(last_sums: int, cells: int, steps: int) -> float:
    """The mean idleness averaged over the mission, steps 1 to ``steps``: the mean over the
    steps of :func:`idleness`'s mean, from ``last_sums``, the sum over the steps of the cells'
    last-visit sum after each (a cell never visited counts 0: idle since time 0). Closed form
    of ``sum over t of (cells * t - last_sum(t)) / (cells * steps)``. Where every placement
    or law covers the whole area, this still tells how soon and how often the cells are seen
    again; the idleness at the last step is a snapshot, and noisier."""
    return float((cells * steps * (steps + 1) // 2 - last_sums) / (cells * steps))
