"""How a signal stops a mission: the runner's processes are stopped as at its end, whatever
the main thread was doing when it came."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager


class MissionStopped(BaseException):
    """SIGTERM, SIGHUP or SIGINT reached the runner: the mission stops as at its end.

    A BaseException, as KeyboardInterrupt is: raised wherever the main thread happens to be,
    it must not be swallowed by a library's ``except Exception`` (tqdm's, around starting its
    monitor thread, turned a SIGHUP into a warning and the mission ran on)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def stop_signals() -> Iterator[None]:
    """Turn the first SIGTERM, SIGHUP or SIGINT into :class:`MissionStopped` (the run's
    ``finally`` then stops every process); later ones are ignored, so that nothing interrupts
    the stopping. Main thread only (Python delivers signals there)."""
    caught = (signal.SIGTERM, signal.SIGHUP, signal.SIGINT)

    def handler(signum: int, _frame: object) -> None:
        for s in caught:
            signal.signal(s, signal.SIG_IGN)
        raise MissionStopped(signum)

    previous = {s: signal.signal(s, handler) for s in caught}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
