"""Noticing that this process did not run for a while: it was stopped (SIGSTOP, a paused VM,
a host that stalled on its storage) or starved of CPU.

Why a node must know: its peers and robots expire its links after the lease it announces
(``runtime.settings.LEASE_MS``), and a Zenoh 1.10.2 router that resumes after its links
expired is not reliably learnt again by the other routers. Reproduced with bare Zenoh
routers, without pheronet's code (nine in a ring, the fifth frozen 5 s at a time with a 2 s
lease): after 5 of 22 resumes the others never saw its token nor routed a query to it again,
for as long as watched (15-120 s), though every TCP link was up and it saw them; only the
next break of its links healed it. Its own stale transports, closed by its lease timers
as it wakes, race the new ones its peers open. A router that closes its session and opens a
new one (a new Zenoh id) is learnt at once, as after a restart: so a node that was stalled
longer than its lease reopens its session (``node_server.process``)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from types import TracebackType


class StallWatch:
    """Wakes every ``tick_s`` and sets :attr:`stalled` when it finds that more than
    ``threshold_s`` passed since it last woke (``clock``: monotonic time, which runs on while
    the process is stopped). :attr:`gap_s` is the longest such gap since :meth:`take`.

    It watches in :meth:`run`: a process's stage (``runtime.lifecycle``), or a daemon thread
    of its own between ``with`` and the end of the block. Building one starts nothing."""

    def __init__(self, threshold_s: float, tick_s: float = 0.1,
                 clock: Callable[[], float] = time.monotonic,
                 on_stall: Callable[[], None] | None = None) -> None:
        if not threshold_s > tick_s > 0:
            raise ValueError(f"stall threshold {threshold_s} s must exceed the tick {tick_s} s")
        self.threshold_s, self.tick_s, self._clock = threshold_s, tick_s, clock
        self._on_stall = on_stall
        """Called on the watching thread when a stall is found (the process's loop woken)."""
        self.stalled = threading.Event()
        self.gap_s = 0.0
        self._last = clock()
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None

    def run(self, stop: threading.Event | None = None) -> None:
        """Watch until ``stop`` (or :meth:`close`) is set."""
        until = stop or self._closed
        self._last = self._clock()
        while not until.wait(self.tick_s) and not self._closed.is_set():
            now = self._clock()
            if now - self._last > self.threshold_s:
                self.gap_s = max(self.gap_s, now - self._last)
                self.stalled.set()
                if self._on_stall is not None:
                    self._on_stall()
            self._last = now

    def stalled_now(self) -> bool:
        """Stalled, also in the moment after a resume before the thread has woken: its last
        tick is then older than the threshold (what a caller answering a query must know at
        once)."""
        return self.stalled.is_set() or self._clock() - self._last > self.threshold_s

    def take(self) -> float:
        """The longest gap since the last call, and watch afresh."""
        gap, self.gap_s = self.gap_s, 0.0
        self.stalled.clear()
        return gap

    def close(self) -> None:
        self._closed.set()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> StallWatch:
        self._thread = threading.Thread(target=self.run, daemon=True, name="stall-watch")
        self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
