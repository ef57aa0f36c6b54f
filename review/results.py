"""What the analysis of a mission's recordings finds (:func:`review.analysis.analyse`), one
pydantic model per part of the summary.

These models are the format of ``swarm-review summary --json``, which other tools read: a
field's name is its key in the JSON and the fields' order is the keys' order, so a renamed or
moved field is a change of that format (:func:`review.summary.to_json` writes them). Times
are in mission steps (``step``, ``*_steps``) and in log seconds (``t_s``, ``*_s``), as
:mod:`review.analysis` counts them.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

from pheromone.tback import AdaptiveKind


class Result(BaseModel):
    # Results are read, never edited; a misspelt field is an error, not a silent extra key.
    model_config = ConfigDict(extra="forbid", frozen=True)


class CoverageMetrics(Result):
    """The state of the visits at one mission step: one point of the series over time."""

    step: int
    t_s: float
    coverage: float
    """Share of the AOI's cells visited at least once."""
    mse: float
    """Of the pheromone density (NaN for a map with no pheromone)."""
    idleness_mean_steps: float
    idleness_max_steps: float
    idleness_mean_s: float
    idleness_max_s: float
    idleness_average_steps: float
    """The mean idleness averaged over the mission so far (:mod:`review.idleness`)."""
    idleness_average_s: float


class MissionIdleness(Result):
    """Over the whole mission: the average idleness and the worst (the longest any cell
    waited for a visit), in steps and in log seconds."""

    mean_steps: float
    max_steps: float
    mean_s: float
    max_s: float


class ProcessSummary(Result):
    """One robot agent or node server, over all its files."""

    process: str
    """``robot/<id>`` or ``node/<id>``."""
    files: int
    truncated_files: int
    messages: int
    messages_by_kind: dict[str, int]
    first_s: float | None
    last_s: float | None
    exchanges: int
    ok: int
    refused: int
    errors: int
    timeouts: int
    reasons: dict[str, int]
    """Why exchanges were not ``ok``, most frequent first (a bounded number of reasons)."""
    bytes_up: int
    bytes_down: int
    latency_p50_s: float | None
    """Of the ``ok`` exchanges (a refusal or an error is answered before the work)."""
    latency_p99_s: float | None
    latency_max_s: float | None
    exchanges_by_peer: dict[str, int]
    state_changes: int
    replication: dict[str, int]
    """Replication messages by direction (``sent``, ``received``)."""
    replication_bytes: int
    map_version: int | None
    deltas_applied: int | None


class SwarmExchanges(Result):
    """The robots' side of every exchange, over the swarm: what ``swarm-sim mission`` prints."""

    exchanges: int
    ok: int
    refused: int
    errors: int
    timeouts: int
    bytes_up_mean: float
    """Per ``ok`` exchange (0 without one)."""
    bytes_down_mean: float
    latency_p50_s: float | None
    latency_p99_s: float | None


class TargetTimeline(Result):
    """A target from its first detection by a robot to its entry in a node's registry; the
    side that was not recorded is None."""

    target_id: str
    detected_step: int | None
    detected_s: float | None
    detected_by: str | None
    x_m: float | None
    y_m: float | None
    registered_step: int | None
    registered_s: float | None
    registered_at: str | None
    detection_to_registry_steps: int | None
    detection_to_registry_s: float | None


class TBackPoint(Result):
    """A robot's t_back at one of its reports."""

    step: int
    t_s: float
    report: int
    p_back: float
    k: int
    t_back: float


class RunSummary(Result):
    """One mission's recordings, summarised."""

    mission: str
    label: str
    law: str
    t_back_setting: float | AdaptiveKind
    start_unix_s: float
    duration_s: float
    """Log time from the first process's start to the last message."""
    steps: int
    """The mission step at the end."""
    files: list[str]
    truncated_files: list[str]
    """What the reader said of each file cut short."""
    robots: list[ProcessSummary]
    nodes: list[ProcessSummary]
    swarm: SwarmExchanges
    metrics_source: Literal["deposits", "waypoints"]
    """What coverage is computed from: the deposits, else (none recorded) the waypoints."""
    cells_off_grid: int
    final: CoverageMetrics | None
    """At the end; None without a visit."""
    idleness: MissionIdleness | None
    series: list[CoverageMetrics]
    targets: list[TargetTimeline]
    t_back: dict[str, list[TBackPoint]]
