"""Text and JSON renderings of :func:`review.analysis.analyse` results."""

from __future__ import annotations

import json
import math
from typing import Any

from review.results import RunSummary


def jsonable(value: Any) -> Any:
    """Standard JSON: +inf/-inf become ``"inf"``/``"-inf"``, NaN becomes null."""
    if isinstance(value, float):
        if math.isnan(value):
            return None
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    return value


def to_json(results: list[RunSummary]) -> str:
    """``swarm-review summary --json``: the runs' models field by field, in their order."""
    return json.dumps({"runs": jsonable([r.model_dump() for r in results])}, indent=2, allow_nan=False)


def _f(v: float | None, fmt: str = ".3f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:{fmt}}{unit}"


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v * 1000:.1f}"


def format_summary(result: RunSummary) -> str:
    """The text ``swarm-review summary`` prints for one run."""
    out = [
        f"mission {result.label}: {len(result.robots)} robot(s), "
        f"{len(result.nodes)} node(s), {result.steps} steps in {result.duration_s:.1f} s of "
        f"log time, {len(result.files)} file(s)"
    ]
    for line in result.truncated_files:
        out.append(f"  warning: {line}")
    final, idle = result.final, result.idleness
    if final is not None and idle is not None:  # both, from the first visit on
        out.append(
            f"coverage {final.coverage:.1%}   MSE {_f(final.mse, '.4f')}   "
            f"(from {result.metrics_source})"
        )
        out.append(
            f"idleness at the end: mean {final.idleness_mean_steps:.1f} steps, "
            f"max {final.idleness_max_steps:.0f} steps; over the mission: average "
            f"{idle.mean_steps:.1f} steps, worst {idle.max_steps:.0f} steps "
            f"(log time: average {idle.mean_s:.1f} s, worst {idle.max_s:.1f} s)"
        )
    else:
        out.append("coverage -   (no DepositRecord or WaypointRecord in the logs)")
    if result.cells_off_grid:
        out.append(f"  warning: {result.cells_off_grid} visits outside the mission grid ignored")
    header = (
        f"  {'process':<12} {'exch':>6} {'ok':>6} {'refused':>7} {'errors':>6} {'timeout':>7} "
        f"{'up B':>10} {'down B':>10} {'p50 ms':>8} {'p99 ms':>8}  other"
    )
    for title, rows in (("robots", result.robots), ("nodes", result.nodes)):
        if not rows:
            continue
        out.append(f"{title}:")
        out.append(header)
        for p in rows:
            name = p.process.split("/", 1)[1]
            other = []
            if title == "robots":
                other.append(f"{p.messages_by_kind.get('DepositRecord', 0)} deposits")
                other.append(f"{p.state_changes} state changes")
            else:
                rep = p.replication
                other.append(
                    f"map v{_f(p.map_version, 'd')}, replicated {rep.get('sent', 0)} sent / "
                    f"{rep.get('received', 0)} received"
                )
            if p.truncated_files:
                other.append(f"{p.truncated_files} truncated file(s)")
            out.append(
                f"  {name:<12} {p.exchanges:>6} {p.ok:>6} {p.refused:>7} "
                f"{p.errors:>6} {p.timeouts:>7} {p.bytes_up:>10} {p.bytes_down:>10} "
                f"{_ms(p.latency_p50_s):>8} {_ms(p.latency_p99_s):>8}  {', '.join(other)}"
            )
            for reason, n in p.reasons.items():
                out.append(f"      {n:>5} x {reason}")
    sw = result.swarm
    if sw.exchanges:
        out.append(
            f"swarm: {sw.exchanges} exchanges (ok {sw.ok}, refused {sw.refused}, errors "
            f"{sw.errors}, timeouts {sw.timeouts}); per ok exchange up {sw.bytes_up_mean:.0f} B, "
            f"down {sw.bytes_down_mean:.0f} B, latency p50 {_ms(sw.latency_p50_s)} ms, "
            f"p99 {_ms(sw.latency_p99_s)} ms"
        )
    series = result.series
    if series:
        out.append("over mission time (idleness in steps):")
        out.append(
            f"  {'step':>7} {'log t s':>9} {'coverage':>9} {'MSE':>8} {'idle mean':>10} {'idle max':>9}"
        )
        step = max(1, len(series) // 10)
        shown = series[::step]
        if shown[-1] is not series[-1]:
            shown.append(series[-1])
        for s in shown:
            out.append(
                f"  {s.step:>7} {s.t_s:>9.1f} {s.coverage:>9.1%} {_f(s.mse, '.4f'):>8} "
                f"{s.idleness_mean_steps:>10.1f} {s.idleness_max_steps:>9.0f}"
            )
    if result.targets:
        out.append("targets:")
        for t in result.targets:
            det = (
                f"detected by {t.detected_by} at step {t.detected_step} ({t.detected_s:.1f} s)"
                if t.detected_s is not None
                else "no detection recorded"
            )
            reg = (
                f"registered at {t.registered_at} at step {t.registered_step} ({t.registered_s:.1f} s)"
                if t.registered_s is not None
                else "never registered at a node"
            )
            lag_steps, lag_s = t.detection_to_registry_steps, t.detection_to_registry_s
            out.append(
                f"  {t.target_id}: {det}; {reg}"
                + (f", {lag_steps} steps ({lag_s:.1f} s) after detection" if lag_s is not None else "")
            )
    if result.t_back:
        out.append("t_back (at each report):")
        for robot, points in result.t_back.items():
            values = " ".join(_f(p.t_back, "g") for p in points[:12])
            more = f" ... ({len(points)} reports)" if len(points) > 12 else ""
            out.append(f"  {robot:<10} {values}{more}")
    return "\n".join(out)
