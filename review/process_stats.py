"""What each process (a robot agent or a node server) did over a mission, counted message by
message: messages, exchanges and their outcomes, bytes, latency, state changes, replication
and map version; and the robots' exchanges over the whole swarm."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel, ConfigDict

from review.quantiles import QuantileSketch
from review.reader import Run
from review.results import ProcessSummary, SwarmExchanges

MAX_REASONS = 20
"""Distinct reasons kept per process: a reason is free text, and a faulty peer could fill
memory with a new one per exchange."""


class ExchangeView(BaseModel):
    """The fields of an :class:`ExchangeRecord` that statistics need; decoding skips the
    request and reply (the bulk of the bytes), which ``export`` decodes in full."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    side: Literal["robot", "node"]
    robot_id: str
    node_id: str
    outcome: Literal["ok", "refused", "error", "timeout"]
    reason: str = ""
    bytes_up: int
    bytes_down: int
    latency_s: float | None = None


@dataclass
class ProcessStats:
    """One robot agent or node server, over all its files."""

    process: str
    files: int = 0
    truncated_files: int = 0
    messages: Counter[str] = field(default_factory=Counter)
    first_ns: int | None = None
    last_ns: int | None = None
    outcomes: Counter[str] = field(default_factory=Counter)
    reasons: Counter[str] = field(default_factory=Counter)
    bytes_up: int = 0
    bytes_down: int = 0
    bytes_up_ok: int = 0
    bytes_down_ok: int = 0
    latency_s: QuantileSketch = field(default_factory=QuantileSketch)
    """Latency of the ``ok`` exchanges (a refusal or an error is answered before the work)."""
    peers: Counter[str] = field(default_factory=Counter)
    state_changes: int = 0
    replication: Counter[str] = field(default_factory=Counter)
    replication_bytes: int = 0
    map_version: int | None = None
    deltas_applied: int | None = None

    def count_exchange(self, rec: ExchangeView) -> None:
        self.outcomes[rec.outcome] += 1
        if (
            rec.outcome != "ok"
            and rec.reason
            and (rec.reason in self.reasons or len(self.reasons) < MAX_REASONS)
        ):
            self.reasons[rec.reason] += 1
        self.bytes_up += rec.bytes_up
        self.bytes_down += rec.bytes_down
        self.peers[rec.node_id if rec.side == "robot" else rec.robot_id] += 1
        if rec.outcome == "ok":
            self.bytes_up_ok += rec.bytes_up
            self.bytes_down_ok += rec.bytes_down
            if rec.latency_s is not None:
                self.latency_s.add(rec.latency_s)

    def summary(self, run: Run) -> ProcessSummary:
        lat = self.latency_s
        return ProcessSummary(
            process=self.process,
            files=self.files,
            truncated_files=self.truncated_files,
            messages=sum(self.messages.values()),
            messages_by_kind=dict(sorted(self.messages.items())),
            first_s=None if self.first_ns is None else run.seconds(self.first_ns),
            last_s=None if self.last_ns is None else run.seconds(self.last_ns),
            exchanges=sum(self.outcomes.values()),
            ok=self.outcomes["ok"],
            refused=self.outcomes["refused"],
            errors=self.outcomes["error"],
            timeouts=self.outcomes["timeout"],
            reasons=dict(self.reasons.most_common()),
            bytes_up=self.bytes_up,
            bytes_down=self.bytes_down,
            latency_p50_s=lat.quantile(0.5),
            latency_p99_s=lat.quantile(0.99),
            latency_max_s=lat.max if lat.count else None,
            exchanges_by_peer=dict(sorted(self.peers.items())),
            state_changes=self.state_changes,
            replication=dict(self.replication),
            replication_bytes=self.replication_bytes,
            map_version=self.map_version,
            deltas_applied=self.deltas_applied,
        )


def swarm_exchanges(processes: dict[str, ProcessStats]) -> SwarmExchanges:
    """The robots' side of every exchange, over the swarm (what ``swarm-sim mission``
    prints): outcomes, mean bytes and latency quantiles of the ``ok`` ones. The robots'
    side alone: a node's record of the same exchange would count it twice."""
    robots = [p for name, p in processes.items() if name.startswith("robot/")]
    outcomes: Counter[str] = Counter()
    latency = QuantileSketch()
    for p in robots:
        outcomes.update(p.outcomes)
        latency.merge(p.latency_s)
    ok = outcomes["ok"]
    return SwarmExchanges(
        exchanges=sum(outcomes.values()),
        ok=ok,
        refused=outcomes["refused"],
        errors=outcomes["error"],
        timeouts=outcomes["timeout"],
        bytes_up_mean=sum(p.bytes_up_ok for p in robots) / ok if ok else 0.0,
        bytes_down_mean=sum(p.bytes_down_ok for p in robots) / ok if ok else 0.0,
        latency_p50_s=latency.quantile(0.5),
        latency_p99_s=latency.quantile(0.99),
    )
