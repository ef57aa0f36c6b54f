"""review.reader on mcap's own StreamReader: every compression the writer offers reads back,
the messages are mcap's own reader's, and a chunk whose bytes were damaged ends the read
there, reported, with what came before."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers_review import one_of_each
from mcap.reader import make_reader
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


def test_the_messages_are_those_mcaps_own_reader_reads(tmp_path: Path) -> None:
    """Topics that first appear in later chunks (their schema and channel records inside
    those chunks), every kind of record, several chunks: the same messages, in file order,
    with the same topics, schemas, times and bytes as mcap's reader gives."""
    path = tmp_path / "r.mcap"
    records = dict(one_of_each())
    with Recorder(path, chunk_size_bytes=2048, foxglove=False) as rec:
        rec.record("/robot/r1/mission", records.pop("mission"))
        for k in range(30):
            for n, (kind, record) in enumerate(records.items()):
                if n <= k:  # one more topic in each round
                    rec.record(f"/robot/r1/{kind}", record)
    with open(path, "rb") as f:
        theirs = [(ch.topic, sch.name if sch else "", m.log_time, m.data)
                  for sch, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    ours = [(m.topic, m.schema, m.log_time_ns, m.data) for m in open_log(path).messages()]
    assert len(ours) > 100 and len({t for t, *_ in ours}) == len(records) + 1
    assert ours == theirs


def test_messages_late_by_less_than_the_window_come_out_in_log_time_order() -> None:
    """Each file's messages are put back in log-time order (equal times as they came) when
    none is more than the window's places late: seeded arrivals, each overtaken by at most
    ``window - 1`` later ones, many with equal times."""
    import random

    from review.reader import LogMessage, _reordered

    rng = random.Random(7)
    window = 16
    times = sorted(rng.randrange(400) for _ in range(2000))
    keyed = sorted(range(len(times)), key=lambda i: i + rng.uniform(0, window))
    arrived = [LogMessage(times[i], "/t", "S", b"%d" % n, None)  # type: ignore[arg-type]
               for n, i in enumerate(keyed)]
    assert [m.log_time_ns for m in arrived] != times  # some do come late
    out = list(_reordered(iter(arrived), window))
    assert out == sorted(arrived, key=lambda m: m.log_time_ns)


def test_a_damaged_byte_outside_the_chunks_is_caught_by_the_data_sections_crc(
        tmp_path: Path) -> None:
    """The message index after a chunk is not read, but its bytes count in the CRC of the
    data section, where a writer records one (mcap's ``enable_data_crcs``; pheronet's own
    recorder does not): a flipped byte there is reported, and every message still read."""
    from mcap.writer import Writer

    from runtime.recording import PROFILE

    path = tmp_path / "r.mcap"
    records = dict(one_of_each())
    with open(path, "wb") as out:
        writer = Writer(out, chunk_size=4096, enable_data_crcs=True)
        writer.start(profile=PROFILE)
        ids = {kind: writer.register_channel(
            f"/robot/r1/{kind}", "json",
            writer.register_schema(type(records[kind]).__name__, "jsonschema", b"{}"))
            for kind in ("mission", "exchange")}
        for n in range(EXCHANGES + 1):
            kind = "mission" if n == 0 else "exchange"
            writer.add_message(ids[kind], n, records[kind].model_dump_json().encode(), n)
        writer.finish()
    assert sum(1 for _ in open_log(path).messages()) == EXCHANGES + 1
    assert not open_log(path).truncated
    raw = bytearray(path.read_bytes())
    with open(path, "rb") as f:  # the first message index: walk the records to it
        f.seek(8)
        while True:
            head = f.read(9)
            opcode, length = head[0], int.from_bytes(head[1:], "little")
            if opcode == 0x07:
                at = f.tell() + 2  # inside the index's body
                break
            f.seek(length, 1)
    raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))
    log = open_log(path)
    assert sum(1 for _ in log.messages()) == EXCHANGES + 1
    assert log.truncated and "CRC" in log.truncation, log.truncation
