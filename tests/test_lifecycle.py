"""runtime.lifecycle: transitions, parts closed in reverse, a dead stage ends the process."""

from __future__ import annotations

import threading

import pytest

from runtime.lifecycle import EXIT_OK, EXIT_STAGE_DIED, Lifecycle, LifecycleError, Stages, State
from runtime.systemd import Watchdog


class Pings(Watchdog):
    def __init__(self) -> None:
        super().__init__(1.0)
        self.count = 0

    def ping(self) -> bool:
        self.count += 1
        return True


class Part:
    def __init__(self, name: str, closed: list[str]) -> None:
        self.name, self.closed = name, closed

    def close(self) -> None:
        self.closed.append(self.name)


class Proc(Lifecycle):
    name = "test-proc"

    def __init__(self, stop, stage, closed, ticks_to_stop=None):
        super().__init__(stop, watchdog=Pings(), period_s=0.01)
        self.stage, self.closed, self.ticks_to_stop, self.ticks = stage, closed, ticks_to_stop, 0

    def on_configure(self) -> None:
        for name in ("session", "recorder", "publisher"):
            self.parts.callback(Part(name, self.closed).close)

    def on_activate(self) -> None:
        self.stages.start("work", self.stage)

    def tick(self) -> None:
        self.ticks += 1
        if self.ticks_to_stop is not None and self.ticks >= self.ticks_to_stop:
            self.stop.set()


def test_a_clean_stop_closes_the_parts_in_reverse_and_exits_0():
    stop, closed = threading.Event(), []
    proc = Proc(stop, lambda: stop.wait(), closed, ticks_to_stop=3)
    assert proc.run() == EXIT_OK
    assert closed == ["publisher", "recorder", "session"]
    assert proc.state is State.FINALIZED
    assert proc.watchdog.count >= 2


def test_a_stage_that_raises_ends_the_process_with_its_name(caplog):
    stop, closed = threading.Event(), []

    def stage():
        raise RuntimeError("dictionary changed size during iteration")

    proc = Proc(stop, stage, closed)
    assert proc.run() == EXIT_STAGE_DIED
    assert "stage 'work' died: RuntimeError: dictionary changed size" in caplog.text
    assert closed == ["publisher", "recorder", "session"]


def test_a_stage_that_returns_early_is_dead_too():
    stop = threading.Event()
    proc = Proc(stop, lambda: None, [])
    assert proc.run() == EXIT_STAGE_DIED


def test_no_watchdog_ping_after_a_stage_died():
    stop = threading.Event()
    gate = threading.Event()
    stages = Stages(stop)
    stages.start("admit", gate.wait)
    assert stages.alive()
    gate.set()
    stages.wait(2.0)
    assert not stages.alive()
    with pytest.raises(Exception, match="admit"):
        stages.check()


def test_transitions_are_checked():
    proc = Proc(threading.Event(), lambda: None, [])
    with pytest.raises(LifecycleError):
        proc.activate()
    proc.configure()
    with pytest.raises(LifecycleError):
        proc.configure()
    proc.shutdown()
    assert proc.state is State.FINALIZED


def test_a_failing_configure_closes_what_it_opened():
    closed: list[str] = []

    class Bad(Proc):
        def on_configure(self) -> None:
            self.parts.callback(Part("session", self.closed).close)
            raise ValueError("no such mission")

    with pytest.raises(ValueError):
        Bad(threading.Event(), lambda: None, closed).run()
    assert closed == ["session"]


def test_a_killed_stage_ends_the_process_after_its_first_watchdog_ping(caplog):
    stop = threading.Event()
    def stage() -> None:
        while not stop.wait(0.01):  # a stage wakes: an exception is delivered between waits
            pass

    proc = Proc(stop, stage, [])
    proc.kill_stage = "work"
    assert proc.run() == EXIT_STAGE_DIED
    assert "stage 'work' died: InjectedFault" in caplog.text


def test_a_watched_thread_is_a_stage_its_owner_ends():
    stop, gate = threading.Event(), threading.Event()
    owned = threading.Thread(target=gate.wait, daemon=True)
    owned.start()
    stages = Stages(stop)
    stages.watch("sink-mcap", owned)
    assert stages.alive()
    gate.set()
    owned.join()
    assert not stages.alive()
    with pytest.raises(Exception, match="sink-mcap"):
        stages.check()
    stop.set()
    running = threading.Thread(target=threading.Event().wait, daemon=True)
    running.start()
    later = Stages(stop)
    later.watch("reader", running)
    assert later.join(timeout_s=0.01) == []  # left to its owner, not waited for


def test_wake_ends_a_supervision_wait_at_once_and_only_that_one():
    """A stage wakes the main loop (a node's stall watch); the next wait sleeps again."""
    stages = Stages(threading.Event())
    woken = threading.Event()

    def waiter() -> None:
        stages.wait(3600.0)
        woken.set()

    thread = threading.Thread(target=waiter, daemon=True)
    thread.start()
    assert not woken.wait(0.2)  # the control: an hour's wait does not end by itself
    stages.wake()
    assert woken.wait(10.0), "wake() did not end the wait"
    thread.join(10.0)
    ended = threading.Event()
    again = threading.Thread(target=lambda: (stages.wait(3600.0), ended.set()), daemon=True)
    again.start()
    assert not ended.wait(0.2), "the wake stayed set: every wait after it ends at once"
    stages.wake()
    assert ended.wait(10.0)
