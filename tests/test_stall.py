"""runtime.stall: a process notices that it did not run (its clock jumped past a threshold)."""

import threading

import pytest

from runtime.stall import StallWatch


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0
        self.read = threading.Event()

    def __call__(self) -> float:
        self.read.set()
        return self.now


def _reads(clock: FakeClock, n: int) -> None:
    for _ in range(n):
        clock.read.clear()
        assert clock.read.wait(5.0), "the watch stopped reading its clock"


def test_a_jump_past_the_threshold_is_a_stall_and_a_tick_is_not():
    clock = FakeClock()
    woken: list[float] = []
    with StallWatch(1.0, tick_s=0.01, clock=clock, on_stall=lambda: woken.append(clock.now)) as watch:
        for _ in range(5):
            clock.now += 0.5  # half the threshold at each read: running normally
            _reads(clock, 1)
        assert not watch.stalled.is_set()
        clock.now += 3.0  # stopped for 3 s
        assert woken == []
        assert watch.stalled_now()  # at once, before the thread has woken to its next tick
        _reads(clock, 2)
        assert watch.stalled.wait(5.0)
        assert woken == [clock.now]  # the owner was told, once
        assert watch.take() == pytest.approx(3.0, abs=0.6)
        assert not watch.stalled.is_set() and watch.gap_s == 0.0
        _reads(clock, 3)
        assert not watch.stalled.is_set() and not watch.stalled_now()


def test_a_threshold_under_the_tick_is_refused():
    with pytest.raises(ValueError, match="must exceed the tick"):
        StallWatch(0.05, tick_s=0.1)
