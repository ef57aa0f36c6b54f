"""Recorder: every record kind reads back, files survive SIGKILL, rotation, naming, threads."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers_review import grid_of_each, killed_recording, one_of_each
from helpers_synthetic import EPOCH_NS
from mcap.reader import make_reader

from protocol.foxglove_records import grid_values
from protocol.records import FixRecord, topic
from review.reader import open_log
from runtime.recording import Entry, Recorder, RecordingError, json_schema, process_file_name
from runtime.sinks import BURST_ITEMS, DEFAULT_QUEUE_ITEMS, SinkWorker


def _each() -> list[tuple[str, Any]]:
    """Every record kind, typed for the tests (the helper's records are plain objects)."""
    return one_of_each()


def test_every_kind_reads_back_equal(tmp_path: Path) -> None:
    records = _each()
    with Recorder(tmp_path / "r1.mcap") as rec:
        for n, (kind, msg) in enumerate(records):
            rec.record(topic("robot", "r1", kind), msg, log_time_ns=EPOCH_NS + n)
    log = open_log(tmp_path / "r1.mcap")
    back: list[Any] = [m for m in log.messages()  # less what the Map panel gets beside them
                       if m.schema not in ("foxglove.LocationFix", "foxglove.GeoJSON")]
    assert not log.truncated
    assert [m.decode() for m in back] == [msg for _, msg in records]
    assert [m.log_time_ns for m in back] == [EPOCH_NS + n for n in range(len(records))]
    assert back[6].decode().t_back == float("inf")
    grid = back[-1].decode()
    np.testing.assert_array_equal(grid_values(grid), grid_of_each())


def test_foxglove_schemas_and_location_fix(tmp_path: Path) -> None:
    with Recorder(tmp_path / "r1.mcap") as rec:
        for kind, msg in _each():
            rec.record(topic("robot", "r1", kind), msg)
    with open(tmp_path / "r1.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert reader.get_header().profile == "pheronet"
        schemas = {s.name: s for s in summary.schemas.values()}
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert json.loads(schemas["foxglove.Grid"].data)["title"] == "foxglove.Grid"
        fixes = [(c.topic, json.loads(m.data)) for s, c, m in reader.iter_messages()
                 if s is not None and s.name == "foxglove.LocationFix"]
        charts = [json.loads(json.loads(m.data)["geojson"]) for s, c, m in reader.iter_messages()
                  if s is not None and s.name == "foxglove.GeoJSON"]
    topics = {c.topic for c in summary.channels.values()}
    assert {"/robot/r1/location", "/robot/r1/map", "/robot/r1/exchange"} <= topics
    # The mission is georeferenced: one LocationFix per FixRecord, one per TargetRecord
    (fix,) = [f for t, f in fixes if t == "/robot/r1/location"]
    assert fix["latitude"] == pytest.approx(41.9349, abs=1e-3)
    assert fix["altitude"] == -3.0 and fix["position_covariance"][0] == 25.0
    assert [t for t, _ in fixes].count("/robot/r1/target_location") == 1
    (chart,) = charts  # beside the MissionRecord: the AOI and the nodes
    kinds = [f["geometry"]["type"] for f in chart["features"]]
    assert kinds[0] == "Polygon" and kinds.count("Point") == 4, kinds


def test_process_file_naming_and_rotation_by_size(tmp_path: Path) -> None:
    records = _each()
    rec = Recorder.for_process(
        tmp_path,
        "lake-trial",
        "robot",
        "r1",
        start_unix_s=EPOCH_NS / 1e9,
        rotate_bytes=4000,
        flush_bytes=500,
    )
    rec.record("/robot/r1/mission", records[0][1], log_time_ns=EPOCH_NS)
    fix = records[1][1]
    for n in range(400):
        rec.record("/robot/r1/fix", fix, log_time_ns=EPOCH_NS + n + 1)
    rec.close()
    assert rec.paths[0].name == process_file_name("lake-trial", "robot", "r1", EPOCH_NS / 1e9)
    assert rec.paths[0].name == "lake-trial_robot-r1_20251009T085320Z_000.mcap"
    assert len(rec.paths) > 2 and rec.paths[1].name.endswith("_001.mcap")
    total = 0
    for path in rec.paths:
        log = open_log(path)  # each segment starts with the MissionRecord
        assert log.mission == records[0][1]
        total += sum(1 for m in log.messages() if m.schema == "FixRecord")
    assert total == 400


def test_rotation_by_duration(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.mcap", rotate_s=0.0)
    records = _each()
    rec.record("/robot/r1/mission", records[0][1])
    rec.record("/robot/r1/fix", records[1][1])
    rec.record("/robot/r1/fix", records[1][1])
    rec.close()
    assert [p.name for p in rec.paths] == ["r.mcap", "r.001.mcap", "r.002.mcap"]


def test_record_is_thread_safe(tmp_path: Path) -> None:
    records = _each()
    rec = Recorder(tmp_path / "r.mcap", flush_bytes=2000, flush_interval_s=0.01)
    rec.record("/robot/r1/mission", records[0][1])

    def worker(k: int) -> None:
        fix = FixRecord(
            robot_id=f"r{k}",
            x_m=k,
            y_m=0,
            depth_m=0,
            accuracy_m=1,
            age_s=0,
            source="t",
            trusted=True,
        )
        for _ in range(500):
            rec.record(f"/robot/r{k}/fix", fix)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    counts: dict[str, int] = {}
    for m in open_log(tmp_path / "r.mcap").messages():
        counts[m.topic] = counts.get(m.topic, 0) + 1
        m.decode()
    assert all(counts[f"/robot/r{k}/fix"] == 500 for k in range(8))


def test_record_after_close_raises(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.mcap")
    rec.close()
    rec.close()
    with pytest.raises(RecordingError, match="after close"):
        rec.record("/robot/r1/fix", _each()[1][1])


def test_unwritable_directory_is_a_recording_error(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(RecordingError, match="cannot open"):
        Recorder(tmp_path / "file" / "r.mcap")


def _fixes_on_disk(path: Path) -> int:
    return sum(1 for m in open_log(path).messages() if m.schema == "FixRecord")


@pytest.mark.parametrize("timer", [True, False])
def test_idle_process_is_flushed_by_the_timer(tmp_path: Path, timer: bool) -> None:
    """An idle recorder still flushes within flush_interval_s (no further record() call);
    without the timer (flush_interval_s=None) the same record stays in memory until close."""
    path = tmp_path / "r.mcap"
    rec = Recorder(path, flush_interval_s=0.05 if timer else None, flush_bytes=None)
    records = _each()
    rec.record("/robot/r1/mission", records[0][1])
    rec.record("/robot/r1/fix", records[1][1])
    deadline = threading.Event()
    for _ in range(100):  # bounded wait (1 s) for the background flush, not a fixed sleep
        if _fixes_on_disk(path):
            break
        deadline.wait(0.01)
    assert _fixes_on_disk(path) == (1 if timer else 0)
    rec.close()
    assert _fixes_on_disk(path) == 1


def test_mission_record_is_flushed_at_once(tmp_path: Path) -> None:
    """A process killed right after it started recording (a node in a crash loop) leaves a
    log that names its process: the MissionRecord does not wait for the flush timer."""
    rec = Recorder(tmp_path / "r.mcap", flush_interval_s=None, flush_bytes=None)
    rec.record("/robot/r1/mission", _each()[0][1])
    assert open_log(tmp_path / "r.mcap").mission.process_id == "r1"  # before any close
    rec.close()


def test_file_of_a_sigkilled_process_is_readable(tmp_path: Path) -> None:
    path, flushed = killed_recording(tmp_path)
    log = open_log(Path(str(path)))
    deposits: list[Any] = [m.decode() for m in log.messages() if m.schema == "DepositRecord"]
    assert log.truncated and "truncated" in log.truncation
    assert len(deposits) >= flushed
    assert [d.step for d in deposits] == list(range(1, len(deposits) + 1))


class _StuckSink:
    """A live sink whose writes hang (a vanished client, a stuck network)."""

    name = "stuck"
    tick_s: float | None = None

    def __init__(self) -> None:
        self.release = threading.Event()
        self.written = 0

    def write(self, entry: Entry) -> None:
        self.release.wait(10)
        self.written += 1

    def tick(self) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


def test_a_stuck_sink_never_blocks_record_and_counts_drops(tmp_path: Path) -> None:
    records = _each()
    rec = Recorder(tmp_path / "r.mcap")
    stuck = _StuckSink()
    worker = rec.add_sink(stuck, max_items=10)
    rec.record("/robot/r1/mission", records[0][1])
    t0 = time.monotonic()
    for _ in range(1000):
        rec.record("/robot/r1/fix", records[1][1])
    elapsed_s = time.monotonic() - t0
    assert elapsed_s < 5.0  # generous: 1000 records behind a sink that never returns
    health = worker.health()
    assert health.dropped >= 1000 - 10 - 1 and health.name == "stuck"
    assert rec.health()[0].dropped == 0  # the MCAP file got everything
    stuck.release.set()
    rec.close()
    assert _fixes_on_disk(tmp_path / "r.mcap") == 1000
    assert stuck.written >= 1


EXCHANGES = 3000
_FULL_DISK_CHILD = f"EXCHANGES = {EXCHANGES}" + """
import resource, signal, sys
from pathlib import Path
sys.path[:0] = [sys.argv[2]]
from helpers_review import one_of_each
from runtime.recording import Recorder
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG as an OSError, as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))
records = one_of_each()
rec = Recorder(Path(sys.argv[1]), flush_bytes=4096, retry_s=60.0)
rec.record("/robot/r1/mission", records[0][1])
for n in range(EXCHANGES):  # about 2 MB of records into 64 kB of disk
    rec.record("/robot/r1/exchange", dict(records)["exchange"])
rec.flush()
print("healthy", rec.healthy, "dropped", rec.dropped,
      "error", rec.health()[0].error.replace(" ", "_"), flush=True)
rec.close()
print("closed", flush=True)
"""


def test_full_disk_is_a_health_flag_not_an_exception(tmp_path: Path) -> None:
    """A file-size limit (RLIMIT_FSIZE: writes fail with EFBIG, as a full SD card fails with
    ENOSPC) in a child process: record() never raises, the recorder reports unhealthy and
    counts what it dropped, the process ends normally, and the file reads up to the limit."""
    tests_dir = str(Path(__file__).parent)
    root = str(Path(__file__).parent.parent)
    proc = subprocess.run(
        [sys.executable, "-c", _FULL_DISK_CHILD, str(tmp_path / "r.mcap"), tests_dir],
        capture_output=True, text=True, timeout=120, cwd=root)
    assert proc.returncode == 0, proc.stderr
    words = proc.stdout.split()
    assert words[:2] == ["healthy", "False"], proc.stdout
    assert int(words[3]) > 0 and words[-1] == "closed"
    assert "File_too_large" in words[5] or "suspended" in words[5], proc.stdout
    assert "failing" in proc.stderr  # one warning, not a traceback
    assert "Traceback" not in proc.stderr
    log = open_log(tmp_path / "r.mcap")
    assert log.mission.process_id == "r1"
    kept = sum(1 for m in log.messages() if m.schema == "ExchangeRecord")
    assert kept > 0
    # Every record is on disk or counted as dropped: a full disk loses none unaccounted (the
    # records of the chunk whose write failed are counted, though some may reach the disk).
    assert kept + int(words[3]) >= EXCHANGES, (kept, proc.stdout)


def test_foxglove_schemas_come_from_the_sdk_and_validate(tmp_path: Path) -> None:
    """The recorded foxglove.* schemas are the SDK's fields (derived from its descriptors),
    and our messages are valid instances of them."""
    import jsonschema

    records = dict(_each())
    grid = records["map"]
    schema = json_schema(type(grid))
    assert schema["title"] == "foxglove.Grid"
    assert set(schema["properties"]) == {"timestamp", "frame_id", "pose", "column_count",
                                         "cell_size", "row_stride", "cell_stride", "fields",
                                         "data"}
    jsonschema.validate(json.loads(grid.model_dump_json()), schema)
    with Recorder(tmp_path / "r1.mcap") as rec:
        rec.record("/robot/r1/mission", records["mission"])
        rec.record("/robot/r1/fix", records["fix"])
    for m in open_log(tmp_path / "r1.mcap").messages():
        if m.schema == "foxglove.LocationFix":
            fix_schema = json_schema(type(m.decode()))
            jsonschema.validate(json.loads(m.decode().model_dump_json()), fix_schema)
            assert "heading" in fix_schema["properties"]  # a field only the SDK's schema has


def test_schemas_are_derived_several_in_one_child_and_an_unknown_one_is_named() -> None:
    root = Path(__file__).resolve().parents[1]

    def derive(*names: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "protocol.foxglove_schemas", *names],
                              cwd=root, capture_output=True, text=True, timeout=120)

    both = derive("Grid", "foxglove.Log")
    assert both.returncode == 0, both.stderr
    doc = json.loads(both.stdout)
    assert set(doc) == {"foxglove.Grid", "foxglove.Log"}
    assert doc["foxglove.Grid"]["title"] == "foxglove.Grid"
    bad = derive("Grid", "NoSuchMessage")
    assert bad.returncode == 2 and not bad.stdout
    assert "ships no foxglove.NoSuchMessage" in bad.stderr


class _ListSink:
    """A live sink that keeps what it was given."""

    name = "list"

    def __init__(self, tick_s: float | None) -> None:
        self.tick_s = tick_s
        self.written: list[Entry] = []
        self.ticks = 0

    def write(self, entry: Entry) -> None:
        self.written.append(entry)

    def tick(self) -> None:
        self.ticks += 1

    def flush(self) -> None: ...

    def close(self) -> None: ...


def _entry(n: int) -> Entry:
    return Entry("/t", _each()[1][1], b"x" * 10, n)


def _wait_for(done, what: str, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


@pytest.mark.parametrize(("tick_s", "linger_s"), [(None, 0.05), (0.05, 3600.0)],
                         ids=["no-tick-short-linger", "tick-before-a-long-linger"])
def test_a_writer_takes_a_record_at_its_linger_or_its_tick_whichever_comes_first(
        tick_s, linger_s):
    """A record that wakes no one (the writer would wake in time by itself) is still taken:
    at the linger's end (a tick-less sink), or at the sink's next tick (a linger far away)."""
    sink = _ListSink(tick_s)
    worker = SinkWorker(sink, linger_s=linger_s)
    try:
        worker.offer(_entry(1))
        _wait_for(lambda: len(sink.written) == 1, "the record was never taken")
    finally:
        worker.stop()


@pytest.mark.parametrize(("max_items", "wakes_at"), [(10, 5), (DEFAULT_QUEUE_ITEMS, BURST_ITEMS)],
                         ids=["half-full", "a-burst"])
def test_a_queue_half_full_or_a_burst_wakes_the_writer_at_once(max_items, wakes_at):
    """A linger of an hour and no tick: only a queue half full, or a burst (a process that
    records in bulk), can wake the writer before the linger ends."""
    sink = _ListSink(None)
    worker = SinkWorker(sink, max_items=max_items, linger_s=3600.0)
    try:
        for n in range(wakes_at - 1):
            worker.offer(_entry(n))
        time.sleep(0.2)  # the control: one record short wakes no one
        assert sink.written == []
        worker.offer(_entry(wakes_at - 1))
        _wait_for(lambda: len(sink.written) == wakes_at, "the queue did not wake the writer")
        assert worker.health().dropped == 0
    finally:
        worker.stop()
    assert [e.log_time_ns for e in sink.written] == list(range(wakes_at))
