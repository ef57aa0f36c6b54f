"""The node's egress stage: one thread that runs what the state stage produced for the
outside (replication puts, recordings, a heap trim), so that none of it blocks the state.

Jobs queue boundedly (a full queue drops the job and counts it: recordings and replica
pushes have their repair paths, the MCAP sink's own counters and anti-entropy). A failing job
is logged once per kind of failure (:class:`OnceLog`) and the stage goes on.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
from collections.abc import Callable

from runtime.lifecycle import STAGE_POLL_S

log = logging.getLogger("node_server")

EGRESS_QUEUE = 4096


class OnceLog:
    """Log the first failure of each kind with its traceback, then only count them."""

    def __init__(self) -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def failed(self, where: str, exc: BaseException) -> None:
        what = f"{where}: {type(exc).__name__}"
        with self._lock:
            self.counts[what] += 1
            first = self.counts[what] == 1
        if first:
            log.error("%s (logged once; later ones are counted)", what, exc_info=exc)


class Egress:
    """The bounded job queue and the stage that empties it."""

    def __init__(self, failures: OnceLog, max_jobs: int = EGRESS_QUEUE) -> None:
        self.failures = failures
        self._jobs: queue.Queue[Callable[[], None]] = queue.Queue(max_jobs)
        self.dropped = 0

    def emit(self, job: Callable[[], None]) -> None:
        """Queue ``job``; never blocks (a full queue drops it, counted)."""
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            self.dropped += 1

    def run(self, stop: threading.Event) -> None:
        """The stage: run jobs until ``stop``."""
        while not stop.is_set():
            try:
                job = self._jobs.get(timeout=STAGE_POLL_S)
            except queue.Empty:
                continue
            self._run(job)

    def drain(self) -> None:
        """Run what is queued (on the way out, once the stages have ended)."""
        while True:
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                return
            self._run(job)

    def _run(self, job: Callable[[], None]) -> None:
        try:
            job()
        except Exception as exc:
            self.failures.failed("egress", exc)
