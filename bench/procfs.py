"""What the benchmarks read of a process in /proc (Linux): CPU time, per thread too, memory
from ``status`` and ``smaps_rollup``, the start time. Every reader returns None (or an empty
mapping) once the process is gone, so a sampler can race a process's exit."""

from __future__ import annotations

import os
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")


def _stat_fields(path: Path) -> list[str] | None:
    """The fields of a ``stat`` file after the command name (field 3 is index 0)."""
    try:
        return path.read_text().rpartition(")")[2].split()
    except OSError:
        return None


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of ``pid`` so far, all its threads (fields 14-15 of stat)."""
    fields = _stat_fields(Path(f"/proc/{pid}/stat"))
    return None if fields is None else (int(fields[11]) + int(fields[12])) / CLK_TCK


def started_s(pid: int) -> float | None:
    """When ``pid`` started, seconds since boot (field 22 of stat)."""
    fields = _stat_fields(Path(f"/proc/{pid}/stat"))
    return None if fields is None else int(fields[19]) / CLK_TCK


def thread_cpu_s(pid: int) -> dict[str, float]:
    """User + system CPU seconds of each thread of ``pid`` so far, summed by thread name
    (digits dropped: ``rx-3`` counts as ``rx-``)."""
    out: dict[str, float] = {}
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            raw = (task / "stat").read_text()
        except OSError:
            continue
        name = raw[raw.index("(") + 1:raw.rindex(")")].rstrip("0123456789")
        fields = raw.rpartition(")")[2].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


def _kb_fields(path: Path) -> dict[str, int] | None:
    try:
        text = path.read_text()
    except OSError:
        return None
    out = {}
    for line in text.splitlines():
        name, _, value = line.partition(":")
        parts = value.split()
        if len(parts) == 2 and parts[1] == "kB":
            out[name] = int(parts[0])
    return out


def status_mb(pid: int) -> dict[str, float] | None:
    """The memory lines of ``/proc/PID/status`` in MB (``VmRSS``, ``VmHWM``, ``RssAnon``,
    ``RssFile``, ``RssShmem``, ...)."""
    kb = _kb_fields(Path(f"/proc/{pid}/status"))
    return None if kb is None else {k: v / 1024 for k, v in kb.items()}


def smaps_mb(pid: int) -> dict[str, float] | None:
    """``/proc/PID/smaps_rollup`` in MB (``Pss``: private pages and a share of the shared
    ones, ``Pss_Shmem``, ...)."""
    kb = _kb_fields(Path(f"/proc/{pid}/smaps_rollup"))
    return None if kb is None else {k: v / 1024 for k, v in kb.items()}

