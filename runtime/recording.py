"""Recording of a process's messages as sinks that never block: the MCAP file of the process
(JSON-encoded pydantic models with their JSON Schema, so that Foxglove and ``swarm-review``
read them without plugins) and any live sink (the robot's and node's telemetry publishers,
the station's Foxglove server) receive the same records.

:meth:`Recorder.record` serialises the message on the caller's thread and offers it to each
sink's bounded queue; one writer thread per sink does all its I/O (writes, flushes, fsync).
``record`` never blocks and never raises an I/O error into the control loop: a full queue
drops the record and counts it, a failing disk (full SD card, yanked stick) is a warning, a
health flag and more drops, and the MCAP sink tries again on a new file every ``retry_s``.

The MCAP sink is safe for the field: messages go into compressed chunks that are closed and
flushed to the OS at least every ``flush_interval_s`` (by the writer thread's timer even when
the process is idle) and whenever ``flush_bytes`` of messages have accumulated, so a process
killed at any moment, even by SIGKILL, leaves a file that ``swarm-review`` reads up to its
last flush. Long missions rotate to a new file by size or duration; every file starts with
the process's :class:`~protocol.records.MissionRecord` so that each one is reviewable alone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from mcap.writer import CompressionType
from pydantic import BaseModel

from protocol.foxglove_records import map_panel_records
from protocol.records import FixRecord, MissionRecord, TargetRecord
from runtime.mcap_sink import (
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FLUSH_BYTES,
    DEFAULT_FLUSH_INTERVAL_S,
    DEFAULT_RETRY_S,
    PROFILE,
    McapSink,
    json_schema,
    process_file_name,
    schema_name,
)
from runtime.sinks import (
    BATCH_LINGER_S,
    DEFAULT_LINGER_S,
    DEFAULT_QUEUE_BYTES,
    DEFAULT_QUEUE_ITEMS,
    Entry,
    RecordingError,
    Sink,
    SinkHealth,
    SinkWorker,
)

__all__ = ["PROFILE", "Entry", "Recorder", "RecordingError", "Sink", "SinkHealth", "SinkWorker",
           "json_schema", "process_file_name", "schema_name"]

if TYPE_CHECKING:
    from protocol.config import MissionConfig

log = logging.getLogger(__name__)

MISSION_WAIT_S = 2.0
"""How long recording the first MissionRecord waits for it to reach the OS (process start)."""


MAP_PANEL_SOURCES = (FixRecord, TargetRecord, MissionRecord)
"""The records ``map_panel_records`` adds to (checked before calling it: the hot path)."""


class Recorder:
    """Writes ``(topic, pydantic message)`` pairs to MCAP and to any added live sink; close it
    in ``finally:``.

    Thread-safe, and :meth:`record` never blocks on I/O: it may be called from any thread,
    including a control loop.

    :param path: the first file; later rotation segments come from ``namer`` (default:
        ``<stem>.001.mcap``, ``<stem>.002.mcap`` ... next to it).
    :param chunk_size_bytes: a chunk is closed when its uncompressed size exceeds this.
    :param flush_interval_s: the longest time a recorded message stays only in memory.
    :param flush_bytes: flush once this many message bytes are unflushed.
    :param fsync: also ``os.fsync`` at each flush (survives power loss, not only SIGKILL).
    :param rotate_bytes: start a new file once the current one exceeds this size.
    :param rotate_s: start a new file once the current one is this old (monotonic clock).
    :param foxglove: in a georeferenced mission, also record what Foxglove's Map panel shows
        (``protocol.foxglove_records.map_panel_records``): a ``foxglove.LocationFix`` beside each
        fix and target, the mission's chart (``foxglove.GeoJSON``) and a node's own position
        beside the MissionRecord.
    :param retry_s: after a write failure (disk full), records are dropped for this long,
        then a new file is tried.
    :param queue_items, queue_bytes: the bound of the MCAP sink's queue.
    """

    def __init__(
        self,
        path: Path,
        profile: str = PROFILE,
        *,
        chunk_size_bytes: int = DEFAULT_CHUNK_BYTES,
        flush_interval_s: float | None = DEFAULT_FLUSH_INTERVAL_S,
        flush_bytes: int | None = DEFAULT_FLUSH_BYTES,
        fsync: bool = False,
        rotate_bytes: int | None = None,
        rotate_s: float | None = None,
        compression: CompressionType = CompressionType.ZSTD,
        namer: Callable[[int], Path] | None = None,
        foxglove: bool = True,
        retry_s: float = DEFAULT_RETRY_S,
        queue_items: int = DEFAULT_QUEUE_ITEMS,
        queue_bytes: int = DEFAULT_QUEUE_BYTES,
        linger_s: float = BATCH_LINGER_S,
    ) -> None:
        self.path = Path(path)
        self.profile = profile
        self._foxglove = foxglove
        self._lock = threading.Lock()
        self._closed = False
        self._mission: MissionRecord | None = None
        self._geo: MissionConfig | None = None
        """The mission, once its MissionRecord is recorded, if it is georeferenced."""
        self._mcap = McapSink(
            self.path, profile=profile, chunk_size_bytes=chunk_size_bytes,
            flush_interval_s=flush_interval_s, flush_bytes=flush_bytes, fsync=fsync,
            rotate_bytes=rotate_bytes, rotate_s=rotate_s, compression=compression,
            namer=namer or self._default_namer, retry_s=retry_s)
        self._workers = [SinkWorker(self._mcap, max_items=queue_items, max_bytes=queue_bytes,
                                    linger_s=linger_s)]

    @classmethod
    def for_process(
        cls,
        directory: Path,
        mission: str,
        process_kind: Literal["robot", "node", "station"],
        process_id: str,
        *,
        start_unix_s: float | None = None,
        **kwargs,
    ) -> Recorder:
        """The recorder of one process: files ``<dir>/<mission>_<kind>-<id>_<start>_<seg>.mcap``
        (see :func:`process_file_name`); rotation segments keep the process's start time.

        Field defaults (override by keyword): ``fsync=True``, a new file every hour
        (``rotate_s=3600``) or 512 MiB (``rotate_bytes``), whichever comes first."""
        kwargs.setdefault("fsync", True)
        kwargs.setdefault("rotate_s", 3600.0)
        kwargs.setdefault("rotate_bytes", 512 * 2**20)
        start = time.time() if start_unix_s is None else start_unix_s
        directory = Path(directory)

        def namer(segment: int) -> Path:
            return directory / process_file_name(mission, process_kind, process_id, start, segment)

        return cls(namer(0), namer=namer, **kwargs)

    def add_sink(self, sink: Sink, *, max_items: int = 10_000, max_bytes: int = 16 * 2**20,
                 linger_s: float = DEFAULT_LINGER_S) -> SinkWorker:
        """Also send every record from now on to ``sink`` (a live publisher), behind its own
        bounded queue and writer thread (``linger_s``: :class:`runtime.sinks.SinkWorker`)."""
        worker = SinkWorker(sink, max_items=max_items, max_bytes=max_bytes, linger_s=linger_s)
        with self._lock:
            if self._closed:
                worker.stop()
                raise RecordingError(f"{self.path}: add_sink({sink.name!r}) after close()")
            self._workers = [*self._workers, worker]
        return worker

    def remove_sink(self, worker: SinkWorker) -> None:
        """Stop sending records to ``worker``'s sink: drain its queue and close it (an owner
        closes a live sink before the session it publishes on)."""
        with self._lock:
            self._workers = [w for w in self._workers if w is not worker]
        worker.stop()

    # -- writing ---------------------------------------------------------------------------

    def record(self, topic: str, message: BaseModel, log_time_ns: int | None = None) -> None:
        """Append ``message`` on ``topic`` at ``log_time_ns`` (default: now, wall clock).
        Never blocks on I/O and never raises one (see :meth:`health`); only recording after
        :meth:`close` is an error."""
        now = time.time_ns() if log_time_ns is None else log_time_ns
        entry = Entry(topic, message, message.model_dump_json().encode(), now)
        first = False
        with self._lock:
            if self._closed:
                raise RecordingError(f"{self.path}: record({topic!r}) after close()")
            if isinstance(message, MissionRecord) and self._mission is None:
                first = True
                self._remember_mission(message)
            workers, geo = self._workers, self._geo
        entries = [entry]
        if self._foxglove and geo is not None and isinstance(message, MAP_PANEL_SOURCES):
            entries += [Entry(t, m, m.model_dump_json().encode(), now, derived=True)
                        for t, m in map_panel_records(topic, message, geo, now)]
        for worker in workers:
            for e in entries:
                worker.offer(e)
        if first:  # process start: a process killed from now on leaves a log naming it
            workers[0].barrier(MISSION_WAIT_S)

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait (at most ``timeout_s``) until every record so far is flushed to the OS (and the
        disk with ``fsync``). Blocks: for tests and tools, not for control loops."""
        with self._lock:
            workers = self._workers if not self._closed else []
        deadline = time.monotonic() + timeout_s
        return all(w.barrier(max(0.0, deadline - time.monotonic())) for w in workers)

    def close(self) -> None:
        """Drain every sink and finish the file (summary, indexes, footer); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            workers = self._workers
        for w in workers:
            w.stop()

    @property
    def workers(self) -> list[SinkWorker]:
        """Each sink behind its queue and writer thread, the MCAP file first."""
        with self._lock:
            return list(self._workers)

    def health(self) -> list[SinkHealth]:
        """Each sink's health, the MCAP file first."""
        return [w.health() for w in self._workers]

    def file_health(self) -> dict[str, Any]:
        """The MCAP file's health as telemetry carries it (the station shows a failing disk)."""
        mcap = self.health()[0]
        return {"recording_ok": mcap.healthy, "recording_dropped": mcap.dropped}

    @property
    def healthy(self) -> bool:
        return all(w.healthy for w in self._workers)

    @property
    def dropped(self) -> int:
        return sum(w.dropped for w in self._workers)

    @property
    def paths(self) -> list[Path]:
        """Every file written so far, in order."""
        return list(self._mcap.paths)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- internals -------------------------------------------------------------------------

    def _default_namer(self, segment: int) -> Path:
        if segment == 0:
            return self.path
        return self.path.with_name(f"{self.path.stem}.{segment:03d}{self.path.suffix}")

    def _remember_mission(self, message: MissionRecord) -> None:
        self._mission = message
        if not self._foxglove:
            return
        try:  # imported here: protocol.config pulls in shapely and pyproj
            from protocol.config import ConfigError, load_mission

            mission = load_mission(message.mission_config)
            self._geo = mission if mission.frame is not None else None
        except ConfigError as exc:
            log.warning("mission config not usable for foxglove.LocationFix: %s", exc)
