"""A producer that holds its bursts (a robot's step) wakes each sink's writer once a burst."""

from __future__ import annotations

import threading
import time

from protocol.records import DepositRecord
from runtime.sinks import HELD_ITEMS, Entry, SinkWorker


class _Collect:
    name = "collect"
    tick_s = None

    def __init__(self) -> None:
        self.written: list[Entry] = []
        self.event = threading.Event()

    def write(self, entry: Entry) -> None:
        self.written.append(entry)
        self.event.set()

    def tick(self) -> None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


def _entry(step: int) -> Entry:
    m = DepositRecord(robot_id="r01", step=step, cell_i=1, cell_j=2, k=1.0)
    return Entry("robot/r01/deposit", m, m.model_dump_json().encode(), time.time_ns())


def _wait_for(sink: _Collect, n: int, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while len(sink.written) < n and time.monotonic() < deadline:
        time.sleep(0.005)
    return len(sink.written) >= n


def test_held_records_wait_for_the_burst_end_and_keep_their_order():
    sink = _Collect()
    worker = SinkWorker(sink, linger_s=0.05)
    try:
        worker.hold()
        for step in range(3):
            worker.offer(_entry(step))
        time.sleep(0.2)  # four lingers: a record alone does not wake the held writer
        assert sink.written == []
        worker.burst_done()
        assert _wait_for(sink, 3)
        assert [e.message.step for e in sink.written] == [0, 1, 2]
        for step in range(3, 3 + HELD_ITEMS):  # a long burst wakes it anyway
            worker.offer(_entry(step))
        assert _wait_for(sink, 3 + HELD_ITEMS)
        worker.offer(_entry(100))
        worker.hold(False)  # released: what is queued is written at once
        assert _wait_for(sink, 4 + HELD_ITEMS)
        worker.offer(_entry(101))  # and a record wakes it again, as before
        assert _wait_for(sink, 5 + HELD_ITEMS)
        assert [e.message.step for e in sink.written] == [*range(3 + HELD_ITEMS), 100, 101]
    finally:
        worker.stop()
