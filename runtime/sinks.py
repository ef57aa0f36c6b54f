"""A sink behind a bounded queue and its one writer thread: what every recording sink of a
process (the MCAP file, a live telemetry publisher, the station's Foxglove server) runs in.

:meth:`SinkWorker.offer` never blocks and never raises: a full queue drops the record and
counts it; a sink that fails is unhealthy, its records dropped and counted, until a call
succeeds again (``runtime.recording`` says why: a full disk is a warning, not the end of a
mission).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pydantic import BaseModel

log = logging.getLogger("runtime.recording")

DEFAULT_QUEUE_ITEMS = 50_000
DEFAULT_QUEUE_BYTES = 64 * 2**20
DEFAULT_LINGER_S = 0.05
"""How long a record may wait in the queue before the writer thread takes it (with every
record that came after it): a robot makes four to six records per step, and one wake-up
serves them all. A live view (the station's Foxglove server) keeps this short."""
BATCH_LINGER_S = 0.5
"""The linger of a sink that nothing waits on sooner: a process's MCAP file (flushed every
second) and its telemetry (sent at most every second). Its writer then wakes about twice a
second, not at every step: on this project's test machine each sleep and wake of a thread
costs about 0.2 ms of CPU, which with two sinks and a step every 60-80 ms was a fifth of a
simulated robot's CPU (docs/PERFORMANCE.md, "Wake-ups")."""
BURST_ITEMS = 256
BURST_BYTES = 256 * 1024
"""A queue this long (or this large) is taken at once, whatever the linger: a process that
records in bulk (a review export, a synthetic log) keeps a short queue, as a field process
does that makes a few records a step."""


class RecordingError(RuntimeError):
    """The recorder cannot do what was asked (closed, unwritable directory ...)."""


class RecordsLost(OSError):
    """A sink's I/O failed and took with it ``records`` records it had taken before (an MCAP
    chunk not yet on disk), besides the one being written: all are counted as dropped."""

    def __init__(self, records: int, cause: OSError) -> None:
        super().__init__(cause.errno, cause.strerror)
        self.records = records
        self.cause = cause

    def __str__(self) -> str:
        return str(self.cause)


@dataclass(frozen=True, slots=True)
class Entry:
    """One record as every sink receives it: the model and its JSON, serialised once."""

    topic: str
    message: BaseModel
    data: bytes
    log_time_ns: int
    derived: bool = False
    """Made by the recorder from the entry before it (a LocationFix beside a FixRecord,
    ``protocol.foxglove_records.map_panel_records``): written into the same file as that entry."""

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
    is reached first) and its one writer thread. :meth:`offer` never blocks. The thread takes
    the queue in bursts: at most ``linger_s`` after the first record of a burst arrived
    (:data:`DEFAULT_LINGER_S`), or at the sink's tick if that comes sooner, and a record wakes
    it only if it would sleep past that; a flush, the stop, a burst (:data:`BURST_ITEMS`) or
    a queue half full wake it at once."""

    def __init__(self, sink: Sink, *, max_items: int = DEFAULT_QUEUE_ITEMS,
                 max_bytes: int = DEFAULT_QUEUE_BYTES, linger_s: float = DEFAULT_LINGER_S
                 ) -> None:
        self.sink = sink
        self._linger_s = linger_s
        self._urgent = False  # a barrier, the stop, a burst or a queue half full: take it now
        self._due = math.inf  # when the queue's oldest record must be taken
        self._sleeping_until = math.inf  # the writer's next wake-up (-inf while it is awake)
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
            if len(self._queue) == 1:
                self._due = time.monotonic() + self._linger_s
                if self._due < self._sleeping_until:  # else it wakes in time by itself
                    self._cond.notify()
            elif not self._urgent and (
                    len(self._queue) >= min(BURST_ITEMS, self._max_items // 2)
                    or self._bytes >= min(BURST_BYTES, self._max_bytes // 2)):
                self._urgent = True  # a burst, or half full: take it now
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

    @property
    def thread(self) -> threading.Thread:
        """The writer thread (a process supervises it as one of its stages)."""
        return self._thread

    def health(self) -> SinkHealth:
        with self._cond:
            queued = len(self._queue)
        return SinkHealth(self.sink.name, self.healthy, self.dropped, self.error, queued)

    # -- the writer thread -----------------------------------------------------------------

    def _run(self) -> None:
        tick_s = self.sink.tick_s
        next_tick = math.inf if tick_s is None else time.monotonic() + tick_s
        while True:
            with self._cond:
                while not self._urgent:
                    until = min(next_tick, self._due if self._queue else math.inf)
                    left = until - time.monotonic()
                    if left <= 0:
                        break
                    self._sleeping_until = until
                    self._cond.wait(None if until == math.inf else left)
                self._sleeping_until = -math.inf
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
                else:
                    self._call(self.sink.write, item)
            if tick_s is not None and time.monotonic() >= next_tick:
                self._call(self.sink.tick)
                next_tick = time.monotonic() + tick_s

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        """Run one sink call; a failure counts what it lost as dropped: the record being
        written (``args``), and the ones a :class:`RecordsLost` names."""
        try:
            fn(*args)
        except Exception as exc:  # I/O or a bug in a sink: never the caller's problem
            lost = len(args) + (exc.records if isinstance(exc, RecordsLost) else 0)
            with self._cond:
                self.dropped += lost
            message = f"{type(exc.cause if isinstance(exc, RecordsLost) else exc).__name__}: {exc}"
            if self.healthy or message != self.error:
                log.warning("recording sink %s failing (records are dropped): %s",
                            self.sink.name, message)
            self.healthy, self.error = False, message
            return
        if not self.healthy:
            log.warning("recording sink %s works again (%d records dropped so far)",
                        self.sink.name, self.dropped)
            self.healthy = True

    def _log_drop(self, why: str) -> None:
        now = time.monotonic()
        if now - self._last_drop_log >= 10.0:  # a warning per 10 s, not one per record
            self._last_drop_log = now
            log.warning("recording sink %s: %s, %d records dropped so far", self.sink.name, why,
                        self.dropped)
