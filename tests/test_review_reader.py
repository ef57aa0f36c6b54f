"""review.reader on mcap's own StreamReader: every compression the writer offers reads back,
and a chunk whose bytes were damaged ends the read there, reported, with what came before."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers_review import one_of_each
from mcap.writer import CompressionType

from review.reader import open_log
from runtime.recording import Recorder

EXCHANGES = 400


def _write(path: Path, compression: CompressionType) -> None:
    records = dict(one_of_each())
    # foxglove=False: the records as written, without the Map panel's (the mission has an origin)
    with Recorder(path, compression=compression, chunk_size_bytes=4096, foxglove=False) as rec:
        rec.record("/robot/r1/mission", records["mission"])
        for _ in range(EXCHANGES):
            rec.record("/robot/r1/exchange", records["exchange"])


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4,
                                         CompressionType.NONE])
def test_every_compression_reads_back(tmp_path: Path, compression: CompressionType) -> None:
    _write(tmp_path / "r.mcap", compression)
    log = open_log(tmp_path / "r.mcap")
    schemas = [m.schema for m in log.messages()]
    assert schemas == ["MissionRecord"] + ["ExchangeRecord"] * EXCHANGES
    assert not log.truncated
    assert log.mission.process_id == "r1"


def test_a_damaged_chunk_ends_the_read_there_and_is_reported(tmp_path: Path, caplog) -> None:
    path = tmp_path / "r.mcap"
    _write(path, CompressionType.NONE)  # uncompressed: a flipped byte is caught by the CRC
    raw = bytearray(path.read_bytes())
    at = raw.rfind(b'"busy_replies":0')  # in the last chunk's messages, not a schema
    raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))
    log = open_log(path)
    n = sum(1 for _ in log.messages())
    assert 1 <= n < EXCHANGES + 1
    assert log.truncated and "corrupt chunk" in log.truncation, log.truncation
    assert str(path) in caplog.text
