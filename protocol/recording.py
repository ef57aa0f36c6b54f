"""MCAP recording of a process's messages: one file per process, JSON-encoded pydantic models
with their JSON Schema, so that Foxglove and ``swarm-review`` read them without plugins."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import IO

from mcap.writer import CompressionType, Writer
from pydantic import BaseModel


class Recorder:
    """Writes ``(topic, pydantic message)`` pairs to an MCAP file; close it in ``finally:``."""

    def __init__(self, path: Path, profile: str = "pheronet") -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile=profile, library="pheronet")
        self._schemas: dict[type[BaseModel], int] = {}
        self._channels: dict[tuple[str, type[BaseModel]], int] = {}
        self._seq = 0
        self._closed = False

    def _channel(self, topic: str, kind: type[BaseModel]) -> int:
        key = (topic, kind)
        if key not in self._channels:
            if kind not in self._schemas:
                self._schemas[kind] = self._writer.register_schema(
                    name=kind.__name__,
                    encoding="jsonschema",
                    data=json.dumps(kind.model_json_schema()).encode(),
                )
            self._channels[key] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[kind]
            )
        return self._channels[key]

    def record(self, topic: str, message: BaseModel, log_time_ns: int | None = None) -> None:
        """Append ``message`` on ``topic`` at ``log_time_ns`` (default: now, wall clock)."""
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._seq += 1
        self._writer.add_message(
            channel_id=self._channel(topic, type(message)),
            log_time=now,
            publish_time=now,
            sequence=self._seq,
            data=message.model_dump_json().encode(),
        )

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._file.close()
