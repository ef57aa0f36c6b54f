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

import contextlib
import json
import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any, Literal, Protocol

from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from protocol.records import FixRecord, MissionRecord, location_fix

log = logging.getLogger(__name__)

PROFILE = "pheronet"
LIBRARY = "pheronet"
DEFAULT_CHUNK_BYTES = 256 * 1024
DEFAULT_FLUSH_INTERVAL_S = 1.0
DEFAULT_FLUSH_BYTES = 64 * 1024
DEFAULT_RETRY_S = 10.0
DEFAULT_QUEUE_ITEMS = 50_000
DEFAULT_QUEUE_BYTES = 64 * 2**20
DEFAULT_LINGER_S = 0.05
"""How long a writer thread, woken by a record, waits for the rest of the burst before it
writes: a robot makes five or six records per step; one wake-up for them all, not one each
(each is a switch of threads and of the GIL, on a machine that runs dozens of processes)."""
MISSION_WAIT_S = 2.0
"""How long recording the first MissionRecord waits for it to reach the OS (process start)."""

_NAME_PART = re.compile(r"[^A-Za-z0-9_-]")


class RecordingError(RuntimeError):
    """The recorder cannot do what was asked (closed, unwritable directory ...)."""


def schema_name(kind: type[BaseModel]) -> str:
    """The MCAP schema name of a model: ``mcap_schema_name`` (``foxglove.Grid`` ...) or the
    class name."""
    return str(getattr(kind, "mcap_schema_name", kind.__name__))


def json_schema(kind: type[BaseModel]) -> dict:
    """The JSON Schema recorded for a model: its ``mcap_json_schema()`` (the Foxglove
    well-known schemas, from foxglove-sdk) or the one pydantic generates."""
    custom = getattr(kind, "mcap_json_schema", None)
    return custom() if custom is not None else kind.model_json_schema()


def process_file_name(
    mission: str, process_kind: str, process_id: str, start_unix_s: float, segment: int = 0
) -> str:
    """``<mission>_<kind>-<id>_<YYYYmmddTHHMMSSZ>_<segment>.mcap``: sorts by mission, process,
    start time and rotation segment."""
    stamp = datetime.fromtimestamp(start_unix_s, tz=UTC).strftime("%Y%m%dT%H%M%SZ")
    parts = [_NAME_PART.sub("_", p) for p in (mission, f"{process_kind}-{process_id}")]
    return f"{parts[0]}_{parts[1]}_{stamp}_{segment:03d}.mcap"


@dataclass(frozen=True, slots=True)
class Entry:
    """One record as every sink receives it: the model and its JSON, serialised once."""

    topic: str
    message: BaseModel
    data: bytes
    log_time_ns: int
    derived: bool = False
    """Made by the recorder from the entry before it (a LocationFix beside a FixRecord):
    written into the same file as that entry."""

    @property
    def kind(self) -> type[BaseModel]:
        return type(self.message)


class Sink(Protocol):
    """Where records go. Every method runs on the sink's own writer thread; an exception is
    counted as a dropped record and makes the sink unhealthy until a call succeeds again."""

    name: str
    tick_s: float | None
    """How often :meth:`tick` runs while no record arrives (None: never)."""

    def write(self, entry: Entry) -> None: ...

    def tick(self) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SinkHealth:
    name: str
    healthy: bool
    dropped: int
    """Records lost: queue full, or the sink failed to take them."""
    error: str
    """The last failure ("" if none)."""
    queued: int


class _Barrier:
    """Queued behind the records it waits for: set once the sink has flushed them."""

    def __init__(self) -> None:
        self.done = threading.Event()


_STOP = object()


class SinkWorker:
    """A sink behind a bounded queue (``max_items`` records or ``max_bytes`` of JSON, whichever
    is reached first) and its one writer thread. :meth:`offer` never blocks; the thread
    takes records in bursts (``linger_s``, :data:`DEFAULT_LINGER_S`), a flush or a stop at
    once."""

    def __init__(self, sink: Sink, *, max_items: int = DEFAULT_QUEUE_ITEMS,
                 max_bytes: int = DEFAULT_QUEUE_BYTES, linger_s: float = DEFAULT_LINGER_S
                 ) -> None:
        self.sink = sink
        self._linger_s = linger_s
        self._urgent = False  # a barrier or the stop is queued: no lingering
        self._max_items = max_items
        self._max_bytes = max_bytes
        self._queue: deque[Any] = deque()
        self._bytes = 0
        self._cond = threading.Condition(threading.Lock())
        self._stopping = False
        self.dropped = 0
        self.healthy = True
        self.error = ""
        self._last_drop_log = 0.0
        self._thread = threading.Thread(target=self._run, name=f"sink-{sink.name}", daemon=True)
        self._thread.start()

    def offer(self, entry: Entry) -> bool:
        """Queue ``entry``; False (and counted) when the queue is full or closed."""
        with self._cond:
            if self._stopping or len(self._queue) >= self._max_items or (
                    self._bytes + len(entry.data) > self._max_bytes and self._queue):
                self.dropped += 1
                self._log_drop("queue full")
                return False
            self._queue.append(entry)
            self._bytes += len(entry.data)
            if len(self._queue) == 1:  # else the thread is awake, or lingering for more
                self._cond.notify()
            return True

    def barrier(self, timeout_s: float) -> bool:
        """Wait until what was queued before is written and flushed; False on timeout."""
        b = _Barrier()
        with self._cond:
            if self._stopping:
                return False
            self._queue.append(b)
            self._urgent = True
            self._cond.notify()
        return b.done.wait(timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Drain the queue, close the sink, join the thread (bounded)."""
        with self._cond:
            if not self._stopping:
                self._stopping = True
                self._queue.append(_STOP)
                self._urgent = True
                self._cond.notify()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("sink %s did not finish within %.0f s", self.sink.name, timeout_s)

    def health(self) -> SinkHealth:
        with self._cond:
            queued = len(self._queue)
        return SinkHealth(self.sink.name, self.healthy, self.dropped, self.error, queued)

    # -- the writer thread -----------------------------------------------------------------

    def _run(self) -> None:
        tick_s = self.sink.tick_s
        next_tick = time.monotonic() + (tick_s or 0.0)
        while True:
            with self._cond:
                while not self._queue:
                    if tick_s is None:
                        self._cond.wait()
                        continue
                    left = next_tick - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                if self._queue and not self._urgent and self._linger_s > 0:
                    self._cond.wait(self._linger_s)  # woken early only by a flush or the stop
                batch = list(self._queue)
                self._queue.clear()
                self._bytes = 0
                self._urgent = False
            for item in batch:
                if item is _STOP:
                    self._call(self.sink.close)
                    return
                if isinstance(item, _Barrier):
                    self._call(self.sink.flush)
                    item.done.set()
                elif not self._call(self.sink.write, item):
                    with self._cond:
                        self.dropped += 1
            if tick_s is not None and time.monotonic() >= next_tick:
                self._call(self.sink.tick)
                next_tick = time.monotonic() + tick_s

    def _call(self, fn: Callable[..., None], *args: Any) -> bool:
        try:
            fn(*args)
        except Exception as exc:  # I/O or a bug in a sink: never the caller's problem
            message = f"{type(exc).__name__}: {exc}"
            if self.healthy or message != self.error:
                log.warning("recording sink %s failing (records are dropped): %s",
                            self.sink.name, message)
            self.healthy, self.error = False, message
            return False
        if not self.healthy:
            log.warning("recording sink %s works again (%d records dropped so far)",
                        self.sink.name, self.dropped)
            self.healthy = True
        return True

    def _log_drop(self, why: str) -> None:
        now = time.monotonic()
        if now - self._last_drop_log >= 10.0:  # a warning per 10 s, not one per record
            self._last_drop_log = now
            log.warning("recording sink %s: %s, %d records dropped so far", self.sink.name, why,
                        self.dropped)


class McapSink:
    """The process's MCAP file(s): chunked, flushed by bytes and by time, rotated, fsynced on
    request. Runs on its writer thread only (see :class:`SinkWorker`)."""

    def __init__(self, path: Path, *, profile: str, chunk_size_bytes: int,
                 flush_interval_s: float | None, flush_bytes: int | None, fsync: bool,
                 rotate_bytes: int | None, rotate_s: float | None, compression: CompressionType,
                 namer: Callable[[int], Path], retry_s: float) -> None:
        self.name = path.name
        self.tick_s = None if flush_interval_s is None else flush_interval_s / 2
        self.profile = profile
        self._chunk_size_bytes = chunk_size_bytes
        self._flush_interval_s = flush_interval_s
        self._flush_bytes = flush_bytes
        self._fsync = fsync
        self._rotate_bytes = rotate_bytes
        self._rotate_s = rotate_s
        self._compression = compression
        self._namer = namer
        self._retry_s = retry_s
        self._segment = 0
        self._seq = 0
        self._mission: Entry | None = None
        self._broken: OSError | None = None
        self._broken_at = 0.0
        self.paths: list[Path] = []
        self._file: IO[bytes] | None = None
        self._open(path)  # on the caller's thread: an unwritable directory fails at once
        try:
            self._guard(self._start_file)
        except OSError as exc:  # a full disk at start: the worker reports it at the first write
            log.warning("%s: cannot write the MCAP header: %s", path, exc)

    # -- Sink ------------------------------------------------------------------------------

    def write(self, entry: Entry) -> None:
        first = isinstance(entry.message, MissionRecord) and self._mission is None
        if first:
            self._mission = entry
        if self._broken is not None:
            self._recover()  # raises while suspended; a new file starts with the mission
            if first:
                return
        elif not first and self._seq == 0:
            log.warning("%s: first message is a %s on %s; swarm-review needs a MissionRecord "
                        "first", self._current, entry.kind.__name__, entry.topic)
        elif not first and not entry.derived and self._should_rotate():
            self._guard(self._rotate)  # the new file starts with the mission
        self._guard(self._add, entry)
        if first or (self._flush_bytes is not None and self._unflushed >= self._flush_bytes):
            self._guard(self._flush)  # first: a file killed from now on is a reviewable log

    def tick(self) -> None:
        self._check()
        if (self._unflushed and self._flush_interval_s is not None
                and time.monotonic() - self._last_flush >= self._flush_interval_s):
            self._guard(self._flush)

    def flush(self) -> None:
        self._check()
        self._guard(self._flush)

    def close(self) -> None:
        if self._broken is None:
            self._guard(self._finish)
        self._close_file()

    # -- internals -------------------------------------------------------------------------

    def _guard(self, fn: Callable[..., None], *args: Any) -> None:
        """Run an I/O step; an OSError breaks the file (it is abandoned, its readable part
        kept) and is re-raised for the worker to count; the next write after ``retry_s``
        tries a new file."""
        try:
            fn(*args)
        except OSError as exc:
            self._broken, self._broken_at = exc, time.monotonic()
            self._close_file()
            raise

    def _check(self) -> None:
        if self._broken is not None:
            raise RecordingError(f"{self._current}: suspended after {self._broken}")

    def _recover(self) -> None:
        if time.monotonic() - self._broken_at < self._retry_s:
            self._check()
        self._broken = None
        self._segment += 1
        path = self._namer(self._segment)
        log.warning("recording to %s after a failure", path)
        try:
            self._open(path)
        except RecordingError:
            self._broken, self._broken_at = OSError(f"cannot open {path}"), time.monotonic()
            raise
        self._guard(self._start_file)

    def _open(self, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(path, "wb")  # noqa: SIM115 - closed in _close_file()
        except OSError as exc:
            raise RecordingError(f"{path}: cannot open for recording: {exc.strerror}") from None
        self.paths.append(path)
        self._current = path
        self._unflushed = 0
        self._last_flush = time.monotonic()
        self._opened_monotonic = time.monotonic()

    def _start_file(self) -> None:
        assert self._file is not None
        self._writer = Writer(self._file, chunk_size=self._chunk_size_bytes,
                              compression=self._compression)
        self._writer.start(profile=self.profile, library=LIBRARY)
        self._schemas: dict[type[BaseModel], int] = {}
        self._channels: dict[tuple[str, type[BaseModel]], int] = {}
        self._flush()  # the header is on disk: the file is an MCAP from now on
        if self._mission is not None:  # a rotated or new file: the mission first
            self._add(self._mission)
            self._flush()

    def _close_file(self) -> None:
        if self._file is not None:
            with contextlib.suppress(OSError):  # the buffered tail is lost, the rest stays
                self._file.close()
            self._file = None

    def _finish(self) -> None:
        assert self._file is not None
        self._writer.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def _channel(self, topic: str, kind: type[BaseModel]) -> int:
        key = (topic, kind)
        if key not in self._channels:
            if kind not in self._schemas:
                self._schemas[kind] = self._writer.register_schema(
                    name=schema_name(kind),
                    encoding="jsonschema",
                    data=json.dumps(json_schema(kind)).encode(),
                )
            self._channels[key] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[kind]
            )
        return self._channels[key]

    def _add(self, entry: Entry) -> None:
        self._seq += 1
        self._writer.add_message(
            channel_id=self._channel(entry.topic, entry.kind),
            log_time=entry.log_time_ns,
            publish_time=entry.log_time_ns,
            sequence=self._seq,
            data=entry.data,
        )
        self._unflushed += len(entry.data)

    def _flush(self) -> None:
        assert self._file is not None
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._unflushed = 0
        self._last_flush = time.monotonic()

    def _should_rotate(self) -> bool:
        assert self._file is not None
        if self._rotate_bytes is not None and self._file.tell() >= self._rotate_bytes:
            return True
        return self._rotate_s is not None and time.monotonic() - self._opened_monotonic >= self._rotate_s

    def _rotate(self) -> None:
        self._finish()
        self._close_file()
        self._segment += 1
        path = self._namer(self._segment)
        log.info("rotating recording to %s", path)
        try:
            self._open(path)
        except RecordingError as exc:
            raise OSError(str(exc)) from None
        self._start_file()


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
    :param foxglove: also record a ``foxglove.LocationFix`` beside each :class:`FixRecord`
        (topic ``.../location``) when the mission is georeferenced.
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
    ) -> None:
        self.path = Path(path)
        self.profile = profile
        self._foxglove = foxglove
        self._lock = threading.Lock()
        self._closed = False
        self._mission: MissionRecord | None = None
        self._frame: Any = None
        self._mcap = McapSink(
            self.path, profile=profile, chunk_size_bytes=chunk_size_bytes,
            flush_interval_s=flush_interval_s, flush_bytes=flush_bytes, fsync=fsync,
            rotate_bytes=rotate_bytes, rotate_s=rotate_s, compression=compression,
            namer=namer or self._default_namer, retry_s=retry_s)
        self._workers = [SinkWorker(self._mcap, max_items=queue_items, max_bytes=queue_bytes)]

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

    def add_sink(self, sink: Sink, *, max_items: int = 10_000,
                 max_bytes: int = 16 * 2**20) -> SinkWorker:
        """Also send every record from now on to ``sink`` (a live publisher), behind its own
        bounded queue and writer thread."""
        worker = SinkWorker(sink, max_items=max_items, max_bytes=max_bytes)
        with self._lock:
            if self._closed:
                worker.stop()
                raise RecordingError(f"{self.path}: add_sink({sink.name!r}) after close()")
            self._workers = [*self._workers, worker]
        return worker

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
            workers, frame = self._workers, self._frame
        entries = [entry]
        if self._foxglove and frame is not None and isinstance(message, FixRecord):
            fix = location_fix(frame, message, now)
            entries.append(Entry(_sibling(topic, "location"), fix, fix.model_dump_json().encode(), now,
                                 derived=True))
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

            self._frame = load_mission(message.mission_config).frame
        except ConfigError as exc:
            log.warning("mission config not usable for foxglove.LocationFix: %s", exc)


def _sibling(topic: str, kind: str) -> str:
    """``/robot/r1/fix`` -> ``/robot/r1/<kind>``."""
    head, _, _ = topic.rpartition("/")
    return f"{head}/{kind}"
