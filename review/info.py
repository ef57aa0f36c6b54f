"""``swarm-review info``: what is in each file (channels, message counts, time span, chunks)
and per process, like ``mcap info`` and ``ros2 bag info``. A closed file is described from its
summary section without reading its messages; a truncated one is scanned."""

from __future__ import annotations

import io
import struct
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from review.reader import LogFile, open_log

MAGIC = b"\x89MCAP0\r\n"
"""The MCAP format's magic bytes: a closed file ends with them, after its summary."""


@dataclass
class ChannelInfo:
    topic: str
    schema: str
    messages: int


@dataclass
class FileInfo:
    log: LogFile
    messages: int
    start_ns: int | None
    end_ns: int | None
    channels: list[ChannelInfo] = field(default_factory=list)
    chunks: int | None = None
    compression: str = ""
    from_summary: bool = False

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def file_info(path: Path) -> FileInfo:
    """Describe one log; raises :class:`~review.errors.ReviewError` for a bad file."""
    return describe(open_log(path))


def describe(log: LogFile) -> FileInfo:
    """Describe an opened log: from its summary section, or by reading it."""
    info = summary_info(log)
    return info if info is not None else _from_scan(log)


def summary_info(log: LogFile) -> FileInfo | None:
    """Describe a closed log from its summary section alone; None if it has none."""
    with open(log.path, "rb") as f:
        f.seek(-len(MAGIC), io.SEEK_END)
        if f.read() != MAGIC:
            return None
        f.seek(0)
        try:
            summary = make_reader(f).get_summary()
        except (McapError, struct.error, ValueError, EOFError):
            return None
    if summary is None or summary.statistics is None:
        return None
    stats = summary.statistics
    channels = [
        ChannelInfo(
            topic=c.topic,
            schema=summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "",
            messages=stats.channel_message_counts.get(cid, 0),
        )
        for cid, c in summary.channels.items()
    ]
    compression = sorted({c.compression or "none" for c in summary.chunk_indexes})
    return FileInfo(
        log=log,
        messages=stats.message_count,
        start_ns=stats.message_start_time if stats.message_count else None,
        end_ns=stats.message_end_time if stats.message_count else None,
        channels=sorted(channels, key=lambda c: c.topic),
        chunks=stats.chunk_count,
        compression=",".join(compression),
        from_summary=True,
    )


def _from_scan(log: LogFile) -> FileInfo:
    counts: Counter[tuple[str, str]] = Counter()
    start = end = None
    for msg in log.messages():
        counts[(msg.topic, msg.schema)] += 1
        start = msg.log_time_ns if start is None else min(start, msg.log_time_ns)
        end = msg.log_time_ns if end is None else max(end, msg.log_time_ns)
    return FileInfo(
        log=log,
        messages=sum(counts.values()),
        start_ns=start,
        end_ns=end,
        channels=[ChannelInfo(t, s, n) for (t, s), n in sorted(counts.items())],
    )


def _iso(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).isoformat(timespec="milliseconds")


def _size(n_bytes: int) -> str:
    n = float(n_bytes)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n_bytes} B"


def format_info(infos: list[FileInfo]) -> str:
    """The text ``swarm-review info`` prints."""
    lines: list[str] = []
    for info in infos:
        lf = info.log
        state = "TRUNCATED (read up to its last complete chunk)" if lf.truncated else "complete"
        lines += [
            f"file:       {lf.path}",
            f"size:       {_size(lf.size_bytes)}  ({state})",
            f"process:    {lf.process}   mission: {lf.mission.mission}",
            f"messages:   {info.messages}"
            + (f" in {info.chunks} chunks ({info.compression})" if info.chunks is not None else ""),
            f"start:      {_iso(info.start_ns)}",
            f"end:        {_iso(info.end_ns)}",
            f"duration:   {info.duration_s:.3f} s",
            "channels:",
        ]
        width = max((len(c.topic) for c in info.channels), default=0)
        for c in info.channels:
            lines.append(f"  {c.topic:<{width}}  {c.messages:>9} msgs  {c.schema}")
        lines.append("")
    procs: dict[str, list[FileInfo]] = {}
    for info in infos:
        procs.setdefault(f"{info.log.mission.mission} {info.log.process}", []).append(info)
    lines.append("processes:")
    for name in sorted(procs):
        group = procs[name]
        starts = [i.start_ns for i in group if i.start_ns is not None]
        ends = [i.end_ns for i in group if i.end_ns is not None]
        span = (max(ends) - min(starts)) / 1e9 if starts and ends else 0.0
        truncated = sum(i.log.truncated for i in group)
        lines.append(
            f"  {name:<28} {len(group):>3} file(s) {sum(i.messages for i in group):>10} msgs "
            f"{span:>10.1f} s  {_iso(min(starts) if starts else None)}"
            + (f"  {truncated} truncated" if truncated else "")
        )
    return "\n".join(lines)
