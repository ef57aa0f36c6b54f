"""``swarm-review map``: a pheromone map at a time, drawn like the paper's Figures 7 and 11.

Which map (``--source``):

- ``network`` (default): the network map P_net the nodes held at T, reconstructed from the
  robots' DepositRecords: a robot's deposits join P_net at its next successful exchange
  (an ``ok`` ExchangeRecord from either side), as the delta it uploads (docs/SPEC.md, the
  exchange). Needs only robot logs (node logs add nothing but are accepted).
- ``deposits``: every deposit made up to T (what P_net will be once every robot reports).
- ``node``: the last ``foxglove.Grid`` a node server recorded on ``/node/<id>/map`` at or
  before T (``--node`` picks the node; default the latest of any node).
- ``--robot ID``: that robot's own map P_i at T: P_net as of its last successful exchange
  (it downloads P_net there) plus its own deposits since.

The title states which coverage it shows and sets it beside the mission's ground truth, so
the two do not read as a contradiction: the *map coverage* is the share of AOI cells with
pheromone in the map drawn (for the network map: the cells some robot has reported at a node
by T), the *ground-truth coverage* the share any robot has visited by T (its deposits and
start, :mod:`review.analysis`, what ``swarm-review summary`` and ``swarm-sim mission`` print).

Tracks come from FixRecords (WaypointRecords where a robot recorded no fix), decimated to a
bounded number of points per robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pheromone.metrics import coverage, density_mse
from protocol.foxglove_records import FoxgloveGrid, grid_values
from protocol.records import DepositRecord, DetectionRecord, FixRecord, WaypointRecord
from review.analysis import RunAnalysis, step_of
from review.errors import ReviewError
from review.process_stats import ExchangeView
from review.reader import Run

SOURCES = ("network", "deposits", "node")
MAX_TRACK_POINTS = 5000


@dataclass
class Track:
    """One robot's positions, keeping every ``stride``-th point to stay under a bound."""

    xs: list[float] = field(default_factory=list)
    ys: list[float] = field(default_factory=list)
    stride: int = 1
    seen: int = 0

    def add(self, x: float, y: float) -> None:
        if self.seen % self.stride == 0:
            self.xs.append(x)
            self.ys.append(y)
            if len(self.xs) > MAX_TRACK_POINTS:
                self.xs, self.ys = self.xs[::2], self.ys[::2]
                self.stride *= 2
        self.seen += 1


@dataclass
class MapAt:
    values: np.ndarray
    t_s: float
    step: int
    """The mission step at T (:mod:`review.analysis`)."""
    map_coverage: float
    """Share of AOI cells with pheromone in ``values``."""
    truth_coverage: float
    """Share of AOI cells any robot visited by T: the mission's ground truth."""
    title: str
    tracks: dict[str, Track]
    detections: list[tuple[str, float, float]]


def map_at(
    run: Run,
    at_ns: int,
    source: str = "network",
    robot: str | None = None,
    node: str | None = None,
    at_step: int | None = None,
) -> MapAt:
    """Replay ``run`` up to ``at_ns`` (and, with ``at_step``, no further than the end of that
    mission step) and return the requested map with tracks."""
    grid = run.config.grid
    m, n = grid.shape
    net = grid.initial_map()
    everything = grid.initial_map()
    pending: dict[str, list[tuple[int, int, float]]] = {}
    robot_base: np.ndarray | None = None
    snapshot: tuple[int, str, FoxgloveGrid] | None = None
    fix_tracks: dict[str, Track] = {}
    waypoint_tracks: dict[str, Track] = {}
    detections: list[tuple[str, float, float]] = []
    robots: set[str] = set()
    truth = RunAnalysis(run, max_samples=2)  # ground truth and mission step at T; no series
    for msg in run.messages():
        if msg.log_time_ns > at_ns:
            break
        schema = msg.schema
        if schema == "foxglove.Grid":
            if source == "node" and msg.topic.startswith("/node/"):
                nid = msg.topic.split("/")[2]
                if node is None or nid == node:
                    grid_rec = msg.decode()
                    assert isinstance(grid_rec, FoxgloveGrid)
                    snapshot = (msg.log_time_ns, nid, grid_rec)
            truth.add(msg)
            continue
        if schema not in (
            "DepositRecord",
            "ExchangeRecord",
            "FixRecord",
            "WaypointRecord",
            "DetectionRecord",
            "StateRecord",
        ):
            truth.add(msg)
            continue
        rec = msg.decode(ExchangeView if schema == "ExchangeRecord" else None)
        if at_step is not None and (step_of(rec) or 0) > at_step:
            break
        truth.add(msg, rec)
        if isinstance(rec, DepositRecord):
            robots.add(rec.robot_id)
            if 0 <= rec.cell_i < m and 0 <= rec.cell_j < n:
                pending.setdefault(rec.robot_id, []).append((rec.cell_i, rec.cell_j, rec.k))
                everything[rec.cell_i, rec.cell_j] += rec.k
        elif isinstance(rec, ExchangeView) and rec.outcome == "ok":
            for i, j, k in pending.pop(rec.robot_id, []):
                net[i, j] += k
            if rec.robot_id == robot:
                robot_base = net.copy()
        elif isinstance(rec, FixRecord):
            fix_tracks.setdefault(rec.robot_id, Track()).add(rec.x_m, rec.y_m)
        elif isinstance(rec, WaypointRecord):
            waypoint_tracks.setdefault(rec.robot_id, Track()).add(rec.x_m, rec.y_m)
        elif isinstance(rec, DetectionRecord):
            detections.append((rec.target_id, rec.x_m, rec.y_m))
    t_s = run.seconds(at_ns if at_step is None else truth.last_ns)
    if robot is not None:
        if robot not in robots and robot not in fix_tracks and robot not in waypoint_tracks:
            raise ReviewError(f"robot {robot!r} recorded nothing before t={t_s:.1f} s")
        values = grid.initial_map() if robot_base is None else robot_base
        for i, j, k in pending.get(robot, []):
            values[i, j] += k
        what = f"map of robot {robot}"
    elif source == "network":
        values, what = net, "network map (reconstructed)"
    elif source == "deposits":
        values, what = everything, "all deposits"
    elif source == "node":
        if snapshot is None:
            where = f"/node/{node}/map" if node else "/node/*/map"
            raise ReviewError(f"no foxglove.Grid on {where} at or before t={t_s:.1f} s")
        values = grid_values(snapshot[2])
        if values.shape != grid.shape:
            raise ReviewError(f"the grid on /node/{snapshot[1]}/map does not match the mission")
        values = np.where(grid.accessible, values, np.inf)
        what = f"network map at node {snapshot[1]} (t={run.seconds(snapshot[0]):.1f} s)"
    else:
        raise ReviewError(f"unknown map source {source!r}; use one of {', '.join(SOURCES)}")
    tracks = dict(waypoint_tracks) | fix_tracks
    if robot is not None:  # a robot's map: its own track only
        tracks = {robot: tracks[robot]} if robot in tracks else {}
    acc = grid.accessible
    map_coverage = coverage((values > 0) & acc, acc)
    truth_coverage = truth.source[1].coverage()
    title = (
        f"{run.label}: {what} at step {truth.step} (t={t_s:.1f} s)\n"
        f"map coverage {map_coverage:.1%} (cells with pheromone in this map), "
        f"MSE {_mse_text(density_mse(values, acc))}\n"
        f"mission ground-truth coverage {truth_coverage:.1%} (cells visited by any robot)"
    )
    return MapAt(
        values=values,
        t_s=t_s,
        step=truth.step,
        map_coverage=map_coverage,
        truth_coverage=truth_coverage,
        title=title,
        tracks=tracks,
        detections=detections,
    )


def _mse_text(mse: float) -> str:
    return "-" if math.isnan(mse) else f"{mse:.4f}"


def render(run: Run, result: MapAt, out: Path, style: str = "fig11", tracks: bool = True) -> Path:
    """Write the PNG: grayscale density (``fig11``: darker is denser; ``fig7``: lighter is
    denser), the +inf border black, nodes as red stars, tracks and detections on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = run.config.grid
    m, n = grid.shape
    values = result.values
    finite = np.isfinite(values)
    cmap = plt.get_cmap("gray_r" if style == "fig11" else "gray").with_extremes(bad="black")
    vmax = float(values[finite].max()) if finite.any() else 0.0
    vmax = vmax if vmax > 0 else 1.0
    x0, y0, c = grid.origin_x_m, grid.origin_y_m, grid.cell_m
    extent = (x0, x0 + m * c, y0, y0 + n * c)
    fig, ax = plt.subplots(figsize=(7, 7 * n / m + 0.6), dpi=120)
    try:
        image = ax.imshow(
            np.ma.masked_invalid(np.where(finite, values, np.nan)).T,
            origin="lower",
            extent=extent,
            cmap=cmap,
            vmin=0.0,
            vmax=vmax,
            interpolation="nearest",
        )
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="pheromone density")
        if tracks:
            colours = plt.get_cmap("tab10")
            for k, (rid, tr) in enumerate(sorted(result.tracks.items())):
                ax.plot(tr.xs, tr.ys, "-", lw=0.8, alpha=0.8, color=colours(k % 10), label=rid)
                if tr.xs:
                    ax.plot(tr.xs[-1:], tr.ys[-1:], "o", ms=4, color=colours(k % 10))
            if result.tracks and len(result.tracks) <= 12:
                ax.legend(loc="upper right", fontsize=7, framealpha=0.6)
        for tid, x, y in result.detections:
            ax.plot([x], [y], "D", ms=6, mfc="none", mec="tab:orange")
            ax.annotate(
                tid,
                (x, y),
                fontsize=7,
                color="tab:orange",
                xytext=(3, 3),
                textcoords="offset points",
            )
        nodes = run.config.nodes
        ax.plot(
            [nd.x_m for nd in nodes],
            [nd.y_m for nd in nodes],
            "*",
            ms=14,
            color="red",
            mec="darkred",
            label="nodes",
        )
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_title(result.title, fontsize=9)
        ax.set_aspect("equal")
        fig.tight_layout()
        try:
            fig.savefig(out)
        except OSError as exc:
            raise ReviewError(f"{out}: cannot write the PNG: {exc.strerror}") from None
    finally:
        plt.close(fig)
    return out
