"""The MCAP sink of a process's recorder: chunked, flushed by bytes and by time, rotated,
fsynced on request, retried on a new file after a failing disk (``runtime.recording``)."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from protocol.records import MissionRecord
from runtime.sinks import Entry, RecordingError, RecordsLost

log = logging.getLogger("runtime.recording")

PROFILE = "pheronet"
LIBRARY = "pheronet"
DEFAULT_CHUNK_BYTES = 256 * 1024
DEFAULT_FLUSH_INTERVAL_S = 1.0
DEFAULT_FLUSH_BYTES = 64 * 1024
DEFAULT_RETRY_S = 10.0

_NAME_PART = re.compile(r"[^A-Za-z0-9_-]")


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
        self._unflushed_records = 0
        """Records taken since the last flush reached the OS (lost with a failing write)."""
        self._entry_taken = False
        """The record being written is among them (the worker counts that one itself)."""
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
        self._entry_taken = False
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
        self._entry_taken = True
        if first or (self._flush_bytes is not None and self._unflushed >= self._flush_bytes):
            self._guard(self._flush)  # first: a file killed from now on is a reviewable log

    def tick(self) -> None:
        self._entry_taken = False
        self._check()
        if (self._unflushed and self._flush_interval_s is not None
                and time.monotonic() - self._last_flush >= self._flush_interval_s):
            self._guard(self._flush)

    def flush(self) -> None:
        self._entry_taken = False
        self._check()
        self._guard(self._flush)

    def close(self) -> None:
        if self._broken is None:
            self._guard(self._finish)
        self._close_file()

    # -- internals -------------------------------------------------------------------------

    def _guard(self, fn: Callable[..., None], *args: Any) -> None:
        """Run an I/O step; an OSError breaks the file (it is abandoned, its readable part
        kept) and is raised for the worker to count, with the records taken since the last
        flush, lost with it (:class:`RecordsLost`); the next write after ``retry_s`` tries a
        new file."""
        try:
            fn(*args)
        except OSError as exc:
            self._broken, self._broken_at = exc, time.monotonic()
            self._close_file()
            others = self._unflushed_records - (1 if self._entry_taken else 0)
            self._unflushed_records = 0
            raise RecordsLost(others, exc) from exc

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
        self._unflushed_records = 0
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
        self._unflushed_records += 1

    def _flush(self) -> None:
        assert self._file is not None
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._unflushed = 0
        self._unflushed_records = 0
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
