"""Streaming reader of pheronet MCAP logs: one file at a time, one chunk in memory, files merged
onto one timeline by log time with :func:`heapq.merge`.

A file whose writer was killed has no summary and may end in a partial record: it is read up
to its last complete chunk and :attr:`LogFile.truncated` says so (the reader logs a warning
naming the file). Memory is bounded by the chunk size and the reorder window, not the log.
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import struct
import zlib
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import IO, Any, TypeVar, overload

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Schema
from mcap.stream_reader import get_chunk_data_stream
from pydantic import BaseModel, ValidationError

from protocol import foxglove_records, records
from protocol.config import ConfigError, MissionConfig, load_mission
from protocol.records import MissionRecord, Record
from review.errors import EmptyLog, ReviewError
from runtime.recording import PROFILE

log = logging.getLogger(__name__)

#: Every record kind by MCAP schema name, for readers.
RECORD_KINDS: dict[str, type[Record]] = {
    getattr(k, "mcap_schema_name", k.__name__): k
    for k in (
        records.MissionRecord, records.FixRecord, records.WaypointRecord,
        records.DecisionRecord, records.StateRecord, records.DepositRecord,
        records.TBackRecord, records.DetectionRecord, records.ExchangeRecord,
        records.ReplicationRecord, records.MapVersionRecord, records.TargetRecord,
        foxglove_records.FoxgloveGrid, foxglove_records.FoxgloveLocationFix,
        foxglove_records.FoxgloveGeoJSON, foxglove_records.FoxgloveLog,
        foxglove_records.FoxgloveSceneUpdate,
        records.RobotTelemetry, records.NodeTelemetry, records.StationStatus,
    )
}

#: A record longer than this is corruption, not data (our chunks are ~256 KiB).
MAX_RECORD_BYTES = 1 << 30
#: Messages of one file may be recorded slightly out of log-time order (several threads);
#: each file is re-sorted within a window of this many messages before the merge.
REORDER_WINDOW = 4096
REORDER_WINDOW_BYTES = 1 << 20
MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CRC = struct.Struct("<I")

View = TypeVar("View", bound=BaseModel)


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One message as read: raw JSON ``data`` and where it came from; decode on demand."""

    log_time_ns: int
    topic: str
    schema: str
    data: bytes
    file: LogFile

    @overload
    def decode(self, view: None = None) -> Record: ...

    @overload
    def decode(self, view: type[View]) -> View: ...

    def decode(self, view: type[BaseModel] | None = None) -> BaseModel:
        """The record model of this message; :class:`ReviewError` if it does not validate.

        :param view: decode into this model instead, e.g. one with only the fields a
            computation needs (``extra="ignore"``): much faster for large messages.
        """
        kind: type[BaseModel] | None = view or RECORD_KINDS.get(self.schema)
        if kind is None:
            raise ReviewError(f"{self.file.path}: unknown schema {self.schema!r} on {self.topic}")
        try:
            return kind.model_validate_json(self.data)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"]) or "message"
            raise ReviewError(
                f"{self.file.path}: a {self.schema} on {self.topic} does not match its schema "
                f"({where}: {err['msg']}); wrong schema or not a pheronet log"
            ) from None


@dataclass(eq=False)
class LogFile:
    """One MCAP file of one process; :func:`open_log` checks it is a pheronet log."""

    path: Path
    mission: MissionRecord
    first_log_time_ns: int
    size_bytes: int
    truncated: bool = False
    """Set once a full read found no end of data section (the writer did not close it)."""
    truncation: str = ""

    @cached_property
    def process(self) -> str:
        """``robot/r1`` or ``node/n2``."""
        return f"{self.mission.process}/{self.mission.process_id}"

    def messages(self) -> Iterator[LogMessage]:
        """Every message of the file in file order; marks and logs a truncation at the end."""
        with _open(self.path) as f:
            yield from _iter_messages(f, self)


def _open(path: Path) -> IO[bytes]:
    try:
        return open(path, "rb")  # noqa: SIM115 - callers close it
    except FileNotFoundError:
        raise ReviewError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ReviewError(f"{path}: is a directory") from None
    except OSError as exc:
        raise ReviewError(f"{path}: cannot read: {exc.strerror}") from None


def expand_paths(paths: Iterable[str | Path]) -> list[Path]:
    """FILES arguments: files as given, directories as the ``*.mcap`` files inside, sorted."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.rglob("*.mcap"))
            if not found:
                raise ReviewError(f"{p}: directory holds no .mcap file")
            out.extend(found)
        else:
            out.append(p)
    if not out:
        raise ReviewError("no log files given")
    return out


def open_log(path: Path) -> LogFile:
    """Check that ``path`` is a pheronet MCAP log and read its :class:`MissionRecord`."""
    path = Path(path)
    with _open(path) as f:
        size = f.seek(0, io.SEEK_END)
        f.seek(0)
        if size == 0:
            raise EmptyLog(f"{path}: empty file (0 bytes)")
        stub = LogFile(path=path, mission=None, first_log_time_ns=0, size_bytes=size)  # type: ignore[arg-type]
        first = next(_iter_messages(f, stub, quiet=True), None)
    if first is None:
        raise EmptyLog(f"{path}: holds no message (the process stopped before its first flush)")
    if first.schema != "MissionRecord":
        raise ReviewError(
            f"{path}: not a pheronet log: first message is a {first.schema or 'schemaless'} "
            f"on {first.topic}, not a MissionRecord"
        )
    mission = first.decode()
    assert isinstance(mission, MissionRecord)
    return LogFile(path=path, mission=mission, first_log_time_ns=first.log_time_ns, size_bytes=size)


def _iter_messages(f: IO[bytes], file: LogFile, quiet: bool = False) -> Iterator[LogMessage]:
    """The messages of an open MCAP stream, CRCs checked (each chunk's, and the data
    section's at its end), tolerating a truncated or corrupt tail.

    The file's records are read here, and mcap parses the few that are not messages (the
    header, schemas, channels, chunk heads) and decompresses the chunks. mcap's
    ``StreamReader`` also builds an object, field by field, for every message and for every
    entry of the message index that follows each chunk (one per message); a recording is
    mostly those. Reading a message's fixed head with one ``struct`` call and skipping the
    index made a mission's summary about 40 % faster (docs/PERFORMANCE.md, "Reading the
    recordings")."""
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}  # id -> (topic, schema name)
    count = 0
    ended = False
    problem = ""
    try:
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise InvalidMagic(magic)
        crc = zlib.crc32(magic)  # of the data section, up to its DataEnd record
        while True:
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                raise EndOfFile()
            opcode, length = _RECORD_HEAD.unpack(head)
            if length > MAX_RECORD_BYTES:
                raise RecordLengthLimitExceeded(opcode, length, MAX_RECORD_BYTES)
            body = f.read(length)
            if len(body) < length:
                raise EndOfFile()
            if opcode == Opcode.DATA_END:
                (expected,) = _CRC.unpack_from(body)
                if expected not in (0, crc):
                    raise ValueError(f"data section CRC {crc:#010x}, recorded {expected:#010x}")
                ended = True
                break
            crc = zlib.crc32(body, zlib.crc32(head, crc))
            if opcode == Opcode.CHUNK:
                chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                for log_time, channel_id, data in _chunk_records(chunk, schemas, channels):
                    topic, schema = channels.get(channel_id, (f"<channel {channel_id}>", ""))
                    count += 1
                    yield LogMessage(log_time, topic, schema, data, file)
            elif opcode == Opcode.MESSAGE:
                channel_id, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(body)
                topic, schema = channels.get(channel_id, (f"<channel {channel_id}>", ""))
                count += 1
                yield LogMessage(log_time, topic, schema, body[_MESSAGE_HEAD.size:], file)
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                _take_definition(opcode, body, schemas, channels)
            elif opcode == Opcode.HEADER:
                header = Header.read(ReadDataStream(io.BytesIO(body)))
                if header.profile != PROFILE:
                    raise ReviewError(f"{file.path}: not a pheronet log (MCAP profile "
                                      f"{header.profile!r}, expected {PROFILE!r})")
    except InvalidMagic:
        raise ReviewError(f"{file.path}: not an MCAP file (bad magic bytes)") from None
    except EndOfFile:
        problem = "ends before its summary"
    except RecordLengthLimitExceeded:
        problem = f"has a corrupt record before byte {f.tell()}"
    except ReviewError:
        raise
    except Exception as exc:  # noqa: BLE001 - mcap's, zstandard's, lz4's, struct's on bad bytes
        problem = f"has a corrupt chunk before byte {f.tell()} ({type(exc).__name__}: {exc})"
    if not ended and not quiet and not file.truncated:  # say it once per file
        file.truncated = True
        file.truncation = (
            f"{file.path}: truncated (the file {problem}; its process was killed or is still "
            f"recording): read {count} messages up to its last complete chunk"
        )
        log.warning("%s", file.truncation)


def _chunk_records(chunk: Chunk, schemas: dict[int, str], channels: dict[int, tuple[str, str]]
                   ) -> list[tuple[int, int, bytes]]:
    """``(log_time, channel_id, data)`` of each message in ``chunk`` (decompressed and its CRC
    checked by mcap), all or none: a record running past the chunk's end raises ValueError.
    Its schemas and channels go into ``schemas`` and ``channels``."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    raw = stream.read(size)
    out: list[tuple[int, int, bytes]] = []
    pos = 0
    while pos < size:
        opcode, length = _RECORD_HEAD.unpack_from(raw, pos)
        body = pos + _RECORD_HEAD.size
        pos = body + length
        if pos > size:
            raise ValueError(f"a record of {length} bytes runs past its chunk")
        if opcode == Opcode.MESSAGE:
            channel_id, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(raw, body)
            out.append((log_time, channel_id, raw[body + _MESSAGE_HEAD.size:pos]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            _take_definition(opcode, raw[body:pos], schemas, channels)
    return out


def _take_definition(opcode: int, body: bytes, schemas: dict[int, str],
                     channels: dict[int, tuple[str, str]]) -> None:
    """A Schema or Channel record's body, parsed by mcap, into ``schemas`` or ``channels``."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.SCHEMA:
        schema = Schema.read(stream)
        schemas[schema.id] = schema.name
    else:
        channel = Channel.read(stream)
        channels[channel.id] = (channel.topic, schemas.get(channel.schema_id, ""))


def _reordered(
    messages: Iterator[LogMessage], window: int, window_bytes: int = REORDER_WINDOW_BYTES
) -> Iterator[LogMessage]:
    """``messages`` sorted by log time (stable), assuming none is more than ``window`` places
    (or ``window_bytes`` of messages) late. Held in order as they come: nearly all come in
    order and are appended; a late one is put in its place, found from the newest end."""
    held: deque[LogMessage] = deque()
    size = 0
    for msg in messages:
        t = msg.log_time_ns
        if not held or held[-1].log_time_ns <= t:
            held.append(msg)
        else:
            k = len(held) - 1
            while k > 0 and held[k - 1].log_time_ns > t:
                k -= 1
            held.insert(k, msg)
        size += len(msg.data)
        while len(held) > window or size > window_bytes:
            out = held.popleft()
            size -= len(out.data)
            yield out
    yield from held


def merged(files: Iterable[LogFile], window: int = REORDER_WINDOW) -> Iterator[LogMessage]:
    """The messages of all ``files`` on one timeline, by log time (streaming)."""
    streams = [_reordered(f.messages(), window) for f in files]
    return heapq.merge(*streams, key=lambda m: m.log_time_ns)


@dataclass(eq=False)
class Run:
    """One mission run: the files whose processes ran the same mission document."""

    mission: str
    config_doc: dict[str, Any]
    files: list[LogFile] = field(default_factory=list)

    @cached_property
    def start_ns(self) -> int:
        """Mission start: the earliest first message (a MissionRecord) of the run's files."""
        return min(f.first_log_time_ns for f in self.files)

    @cached_property
    def config(self) -> MissionConfig:
        try:
            return load_mission(self.config_doc)
        except ConfigError as exc:
            raise ReviewError(f"{self.files[0].path}: mission config unusable: {exc}") from None

    @property
    def label(self) -> str:
        c = self.config
        t_back = c.t_back if isinstance(c.t_back, str) else f"{c.t_back:g}"
        return f"{self.mission} ({c.law}, t_back={t_back})"

    @property
    def processes(self) -> list[str]:
        return sorted({f.process for f in self.files})

    def messages(self) -> Iterator[LogMessage]:
        return merged(self.files)

    def seconds(self, log_time_ns: int) -> float:
        """Seconds since the mission start."""
        return (log_time_ns - self.start_ns) / 1e9


def open_runs(paths: Iterable[str | Path]) -> list[Run]:
    """Open and check every file, grouped into runs (by mission name and document)."""
    runs: dict[tuple[str, str], Run] = {}
    for path in expand_paths(paths):
        lf = open_log(path)
        doc = lf.mission.mission_config
        key = (lf.mission.mission, json.dumps(doc, sort_keys=True, default=str))
        runs.setdefault(key, Run(mission=lf.mission.mission, config_doc=doc)).files.append(lf)
    out = sorted(runs.values(), key=lambda r: r.start_ns)
    for run in out:
        _ = run.config  # fail early on an unusable mission document
    return out
