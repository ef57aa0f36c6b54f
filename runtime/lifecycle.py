"""One owner per process: explicit lifecycle states, the parts it opened, the stages it runs.

The shape is rclpy's LifecycleNode, in plain Python. A process (robot-agent, node-server,
swarm-station, the mission runner) is one :class:`Lifecycle` subclass, its composition root:

- :meth:`Lifecycle.on_configure` builds what the process needs (Zenoh session, recorder,
  publishers) and enters each into ``self.parts`` (an :class:`contextlib.ExitStack`), so that
  :meth:`Lifecycle.shutdown` closes them in reverse order of opening, whatever failed;
- :meth:`Lifecycle.on_activate` starts the work: stage threads through ``self.stages``
  (:class:`Stages`), declared queryables;
- :meth:`Lifecycle.on_deactivate` stops taking new work (the stop event is set already);
- :meth:`Lifecycle.run` drives configure, activate, the supervision loop and shutdown, and
  returns the process's exit status.

Constructors only store what they are given: nothing is published, opened or started as a side
effect of building an object.

A process is healthy only while every stage is alive: :meth:`Lifecycle.run` feeds systemd's
watchdog from :meth:`Stages.check` and :meth:`Lifecycle.healthy`, never from its own loop's
heartbeat, and a stage that ends while the process is not stopping ends the process with
:data:`EXIT_STAGE_DIED` and one journal line naming the stage, so systemd restarts it.

That a process dies of each of its stages is tested by killing one (:class:`StageFaults`,
the settings key ``debug_kill_stage``): once the process has fed its watchdog the first time,
:meth:`Stages.kill` raises :class:`InjectedFault` in that stage's thread, wherever it is, as
an unforeseen exception would; the stage's code carries no test branch.
"""

from __future__ import annotations

import contextlib
import ctypes
import enum
import logging
import threading
from collections.abc import Callable

from pydantic import Field

from protocol.config import Frozen
from runtime.systemd import Watchdog, notify_ready, notify_status, notify_stopping

log = logging.getLogger(__name__)

STAGE_POLL_S = 0.5
"""How often an idle stage, and the supervision loop, wake to look at the stop event: a
stage blocked in a timed wait wakes at least this often, so a stop (or an injected fault)
reaches it within this. Every wake-up costs CPU (docs/PERFORMANCE.md, "Wake-ups"), so idle
waits are not shorter; what must be acted on at once wakes the loop itself
(:meth:`Stages.wake`)."""

EXIT_OK = 0
EXIT_STAGE_DIED = 70
"""Exit status of a process one of whose stages died (sysexits' EX_SOFTWARE): not 2, which the
units keep from restarting (a configuration error), so ``Restart=on-failure`` restarts it."""


class State(enum.Enum):
    """rclpy's primary lifecycle states."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


class LifecycleError(RuntimeError):
    """A transition asked for in the wrong state (a programming error, not a field one)."""


class StageDied(RuntimeError):
    """A stage thread ended while the process was not stopping."""

    def __init__(self, stage: str, reason: str) -> None:
        super().__init__(f"stage {stage!r} died: {reason}")
        self.stage = stage
        self.reason = reason


class InjectedFault(BaseException):
    """Raised into a stage's thread by :meth:`Stages.kill`. A BaseException, so that no
    ``except Exception`` of the stage (one that answers a query ``internal``) takes it for a
    bug of one query: it ends the thread."""


class StageFaults(Frozen):
    """The settings key of fault injection, in every process's settings (tests only)."""

    debug_kill_stage: str | None = Field(default=None, min_length=1)
    """Tests only: the stage to kill once the process has fed its watchdog the first time
    (the process must then exit :data:`EXIT_STAGE_DIED`). None in the field."""


class Stages:
    """The threads that do a process's work, each under a name.

    A stage is a callable that runs until ``stop`` is set. If it returns or raises before
    that, the stage is dead: the first death is kept (:meth:`check` raises it), logged once
    at error level with its traceback, and wakes :meth:`wait`. Threads are daemons so that a
    stage stuck in a blocking call cannot keep a dying process alive; :meth:`join` waits for
    them on the way out.
    """

    def __init__(self, stop: threading.Event) -> None:
        self._stop = stop
        self._threads: dict[str, threading.Thread] = {}
        self._watched: set[str] = set()
        self._lock = threading.Lock()
        self._died: StageDied | None = None
        self._changed = threading.Event()

    def start(self, name: str, target: Callable[[], object]) -> threading.Thread:
        """Run ``target`` on a thread named ``name``; a name is used once per process."""
        thread = threading.Thread(target=self._run, args=(name, target), name=name, daemon=True)
        with self._lock:
            if name in self._threads:
                raise LifecycleError(f"stage {name!r} started twice")
            thread.start()  # under the lock: check() never sees a stage not yet started
            self._threads[name] = thread
        return thread

    def watch(self, name: str, thread: threading.Thread) -> None:
        """Supervise, as a stage, a running thread that a part of the process started and ends
        when it is closed (a recorder's writer, a vehicle link's reader): its end while the
        process is not stopping is a stage's death. :meth:`join` leaves it to its owner."""
        with self._lock:
            if name in self._threads:
                raise LifecycleError(f"stage {name!r} started twice")
            self._threads[name] = thread
            self._watched.add(name)

    def _run(self, name: str, target: Callable[[], object]) -> None:
        reason = "returned"
        try:
            target()
        except BaseException as exc:  # noqa: BLE001 - every way a stage ends is reported
            reason = f"{type(exc).__name__}: {exc}"
            if not self._stop.is_set():
                log.error("stage %s died", name, exc_info=True)
        if self._stop.is_set():
            return
        with self._lock:
            if self._died is None:
                self._died = StageDied(name, reason)
                log.error("%s", self._died)
        self._changed.set()

    def kill(self, name: str) -> None:
        """Raise :class:`InjectedFault` in stage ``name``'s thread (fault injection): it is
        delivered when the thread next runs Python code: within a stage's wait period (every
        stage waits with a timeout; one blocked in an untimed wait would get it only on waking)."""
        with self._lock:
            thread = self._threads.get(name)
        if thread is None or thread.ident is None:
            raise LifecycleError(f"no stage {name!r} to kill; the stages are {self.names()}")
        ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread.ident),
                                                   ctypes.py_object(InjectedFault))

    def names(self) -> list[str]:
        with self._lock:
            return list(self._threads)

    def alive(self) -> bool:
        """Every stage started so far is running (and none died)."""
        with self._lock:
            return self._died is None and all(t.is_alive() for t in self._threads.values())

    def check(self) -> None:
        """Raise :class:`StageDied` for the first stage that died, if any."""
        with self._lock:
            died = self._died
            if died is None:
                for name, thread in self._threads.items():
                    if not thread.is_alive() and not self._stop.is_set():
                        died = self._died = StageDied(name, "ended")
                        break
        if died is not None:
            raise died

    def wait(self, timeout_s: float) -> None:
        """Sleep up to ``timeout_s``, waking early when a stage dies or :meth:`wake` is called."""
        self._changed.wait(timeout_s)
        with self._lock:
            if self._died is None:
                self._changed.clear()

    def wake(self) -> None:
        """Wake the supervision loop now: a stage saw something the main thread acts on (a
        node's stall), so that the loop need not wake often to look."""
        self._changed.set()

    def join(self, timeout_s: float = 5.0) -> list[str]:
        """Wait for every stage to end (``stop`` must be set); returns the names still running."""
        with self._lock:
            threads = [(n, t) for n, t in self._threads.items() if n not in self._watched]
        stuck = []
        for name, thread in threads:
            if thread is not threading.current_thread():
                thread.join(timeout_s)
            if thread.is_alive():
                stuck.append(name)
        if stuck:
            log.warning("stages still running at shutdown: %s", ", ".join(stuck))
        return stuck


class Lifecycle:
    """The composition root of one process (see the module docstring).

    Subclasses override the ``on_*`` callbacks and, where the process has a health of its
    own beyond its stages (a vehicle link, a stalled router), :meth:`healthy`. The supervision
    loop wakes every ``period_s`` (and at once when a stage dies) and calls :meth:`tick`, where
    a process with main-thread work does it.
    """

    name = "process"

    def __init__(self, stop: threading.Event, *, watchdog: Watchdog | None = None,
                 period_s: float = STAGE_POLL_S, kill_stage: str | None = None) -> None:
        self.stop = stop
        self.kill_stage = kill_stage
        """Fault injection (``StageFaults.debug_kill_stage``): the stage to kill."""
        self.state = State.UNCONFIGURED
        self.parts = contextlib.ExitStack()
        self.stages = Stages(stop)
        self.watchdog = watchdog if watchdog is not None else Watchdog.from_env()
        self.period_s = period_s

    # -- callbacks ------------------------------------------------------------------------
    def on_configure(self) -> None:
        """Open what the process needs; enter each part into ``self.parts``."""

    def on_activate(self) -> None:
        """Start the work (stage threads, queryables)."""

    def on_deactivate(self) -> None:
        """Stop taking work; ``self.stop`` is set already."""

    def healthy(self) -> bool:
        """The process's own health beyond its stages (the watchdog is fed only while True)."""
        return True

    def tick(self) -> None:
        """Main-thread work, once per supervision period."""

    def ready_status(self) -> str:
        """The STATUS= sent with READY=1."""
        return f"{self.name} active"

    # -- transitions ----------------------------------------------------------------------
    def _move(self, want: State, to: State) -> None:
        if self.state is not want:
            raise LifecycleError(f"{self.name}: cannot go from {self.state.value} to {to.value}")
        self.state = to

    def configure(self) -> None:
        self._move(State.UNCONFIGURED, State.INACTIVE)
        self.on_configure()

    def activate(self) -> None:
        self._move(State.INACTIVE, State.ACTIVE)
        self.on_activate()

    def deactivate(self) -> None:
        self._move(State.ACTIVE, State.INACTIVE)
        self.stop.set()
        self.on_deactivate()

    def shutdown(self) -> None:
        """From any state: stop, join the stages, close the parts in reverse order."""
        if self.state is State.FINALIZED:
            return
        if self.state is State.ACTIVE:
            self.deactivate()
        self.stop.set()
        self.state = State.FINALIZED
        try:
            self.stages.join()
        finally:
            self.parts.close()

    def __enter__(self) -> Lifecycle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # -- the process ----------------------------------------------------------------------
    def run(self) -> int:
        """configure, activate, supervise until ``stop`` or a stage dies, shut down.

        Returns :data:`EXIT_OK`, or :data:`EXIT_STAGE_DIED` after a line naming the stage.
        Exceptions of ``on_configure``/``on_activate`` propagate (after the parts opened so far
        are closed): the process's ``main`` maps its own error types to exit codes.
        """
        try:
            self.configure()
            self.activate()
            notify_ready(self.ready_status())
            while not self.stop.is_set():
                self.stages.check()
                self.tick()
                if self.stages.alive() and self.healthy():
                    self.watchdog.ping()
                    if self.kill_stage is not None:
                        self.stages.kill(self.kill_stage)
                        self.kill_stage = None
                self.stages.wait(self.period_s)
            return EXIT_OK
        except StageDied as exc:
            log.critical("%s: %s; stopping so that the service manager restarts it",
                         self.name, exc)
            notify_status(f"{self.name}: {exc}")
            return EXIT_STAGE_DIED
        finally:
            notify_stopping(f"{self.name} stopping")
            self.shutdown()
