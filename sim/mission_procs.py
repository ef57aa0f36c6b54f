"""Process and Zenoh plumbing for simulated missions and their tests: free loopback ports,
real child processes in their own sessions stopped with SIGTERM (SIGKILL after a grace
period), optionally restarted when they die (as systemd's ``Restart=on-failure``), and a
Zenoh client that waits for liveliness tokens and queries node servers.

No child outlives the runner: each is started with ``PR_SET_PDEATHSIG`` = SIGKILL, so the
kernel ends it when the runner dies, even of SIGKILL or the OOM killer. SIGKILL, not SIGTERM:
a runner that stops normally stops its children with SIGTERM itself; one that died hard
leaves nobody to wait for a graceful stop, and a child whose stop hangs (seen once: a node
server still alive 14 minutes after its runner was SIGKILLed) must not be left running.
What the children must keep is durable already (SQLite, ledgers, flushed MCAP chunks). The
signal follows the death of the thread that started the child: children are started from
threads that outlive them, the main thread or the child's own supervisor."""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import json
import math
import os
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zenoh

from protocol import keys
from protocol.messages import StatusReply, StatusRequest, decode, encode
from runtime.settings import open_session, zenoh_config


class MissionError(RuntimeError):
    """A simulated mission could not start, run or stop; the message says which process."""


_LIBC = ctypes.CDLL(None, use_errno=True)
PR_SET_PDEATHSIG = 1
PR_SET_CHILD_SUBREAPER = 36
CLONE_NEWNET = 0x40000000

_hosts = itertools.count()


def mission_host() -> str:
    """A loopback address of this mission's own (127.x.y.z, from the runner's pid and a
    counter): its routers' ports cannot collide with another mission's, nor with the
    ephemeral ports of outgoing connections, which take 127.0.0.1 as their source."""
    n = os.getpid() * 4 + next(_hosts) % 4
    return f"127.{1 + (n // 65024) % 254}.{(n // 254) % 256}.{1 + n % 254}"


def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


_handed_out: set[tuple[str, int, int]] = set()
"""(host, kind, port) that :func:`free_port` returned in this process."""
_handed_out_lock = threading.Lock()


def free_port(kind: int = socket.SOCK_STREAM, host: str = "127.0.0.1") -> int:
    """A TCP (or UDP) port on ``host`` that nothing uses right now, outside the ephemeral
    range, so that no outgoing connection takes it before the child listens on it. Never the
    same one twice in a process: a port handed out stays bindable until its child listens,
    so two nodes of a mission, or a mission on a host an earlier one used (``mission_host``
    repeats every fourth), would otherwise get it both."""
    lo, _hi = _ephemeral_range()
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(max(1024, lo - 16384), lo)
        with _handed_out_lock:
            if (host, kind, port) in _handed_out:
                continue
            with socket.socket(socket.AF_INET, kind) as s:
                try:
                    s.bind((host, port))
                except OSError:
                    continue
            _handed_out.add((host, kind, port))
            return port
    raise MissionError(f"no free port on {host} below {lo}")


def endpoint(port: int, proto: str = "tcp", host: str = "127.0.0.1") -> str:
    return f"{proto}/{host}:{port}"


def child_setup(runner_pid: int, netns: Path | None):
    """What a child does between fork and exec: die with the runner, enter its network
    namespace (``netns``, a /run/netns file), if any."""
    def setup() -> None:
        _LIBC.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != runner_pid:  # the runner died before prctl took effect
            os._exit(1)
        if netns is not None:
            fd = os.open(netns, os.O_RDONLY)
            if _LIBC.setns(fd, CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), f"setns {netns}")
            os.close(fd)
    return setup


class ForkedProcess:
    """A child forked by the warmed parent (:mod:`sim.prefork`) and adopted by this process
    (a child subreaper): what :class:`ProcessGroup` uses of a :class:`subprocess.Popen`,
    through a pidfd (no signal ever reaches a recycled pid)."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid, self.args = pid, args
        self.returncode: Any = None  # typed as Popen's: None until reaped, then the code
        self._lock = threading.Lock()
        self._pidfd = os.pidfd_open(pid)
        weakref.finalize(self, os.close, self._pidfd)

    def poll(self) -> int | None:
        with self._lock:
            if self.returncode is None:
                try:
                    pid, status = os.waitpid(self.pid, os.WNOHANG)
                except ChildProcessError:  # not ours (never adopted): gone, its code unknown
                    pid, status = self.pid, 255 << 8
                if pid:
                    self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while (rc := self.poll()) is None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            select.select([self._pidfd], [], [], left)  # readable once it exited
        return rc

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            signal.pidfd_send_signal(self._pidfd, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Prefork:
    """This process's warmed parent (:mod:`sim.prefork`), started at the first child: it
    forks ``python -m MODULE ARGS`` children with their imports done (a second of CPU each,
    otherwise). This process becomes a child subreaper, so that they are its own children."""

    def __init__(self, log_path: Path) -> None:
        _LIBC.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
        with open(log_path, "ab") as err:
            self.popen = subprocess.Popen(
                [sys.executable, "-m", "sim.prefork", str(os.getpid())], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=err, start_new_session=True,
                preexec_fn=child_setup(os.getpid(), None))
        assert self.popen.stdin is not None and self.popen.stdout is not None
        self._in: IO[bytes] = self.popen.stdin
        self._out: IO[bytes] = self.popen.stdout
        self._lock = threading.Lock()

    def fork(self, module: str, args: list[str], log_path: Path, netns: Path | None,
             argv: list[str]) -> ForkedProcess:
        req = {"module": module, "args": args, "log": str(log_path),
               "netns": None if netns is None else str(netns), "title": " ".join(argv)}
        with self._lock:
            try:
                self._in.write(json.dumps(req).encode() + b"\n")
                self._in.flush()
                line = self._out.readline()
            except OSError as exc:
                raise MissionError(f"the warmed parent (sim.prefork) is gone: {exc}") from None
        if not line:
            raise MissionError(f"the warmed parent (sim.prefork) exited with code "
                               f"{self.popen.wait()}")
        reply = json.loads(line)
        if "pid" not in reply:
            raise MissionError(f"the warmed parent (sim.prefork) could not start {module}: "
                               f"{reply.get('error')}")
        return ForkedProcess(int(reply["pid"]), argv)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def close(self) -> None:
        with self._lock:
            with contextlib.suppress(OSError):
                self._in.close()
            try:
                self.popen.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
            self._out.close()


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen | ForkedProcess
    netns: Path | None = None
    module: str | None = None
    """Started as ``python -m module`` (:meth:`ProcessGroup.start`): forked again so."""

    def tail(self, lines: int = 5) -> str:
        try:
            return "\n".join(self.log_path.read_text().splitlines()[-lines:])
        except OSError:
            return ""


def _thread_states(task: Path) -> list[str]:
    """The state letter of each thread under ``/proc/PID/task`` (one that ended is left out)."""
    states = []
    for t in os.listdir(task):
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):
            states.append((task / t / "stat").read_text().rsplit(")", 1)[1].split()[0])
    return states


RESTART_PREVENT = (0, 2)
"""Exit codes after which a supervised child is not restarted: a clean stop, a bad config
(the units' ``RestartPreventExitStatus=2``)."""


@dataclass
class ProcessGroup:
    """Child processes of a mission, each in its own session, its output in ``log_dir``."""

    log_dir: Path
    prefork: bool = True
    """Fork ``python -m`` children from a warmed parent (:class:`Prefork`) rather than exec
    a fresh interpreter for each."""
    children: dict[str, Child] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)
    """Supervised children (see :meth:`supervise`) and how often each was restarted."""
    exited: dict[str, int] = field(default_factory=dict)
    """Children that died on their own and were taken out by :meth:`reap`: their exit codes."""
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _prefork: Prefork | None = field(default=None, init=False, repr=False)

    def start(self, name: str, module: str, args: Iterable[str], netns: Path | None = None
              ) -> Child:
        """``python -m module args`` in a new session (in network namespace ``netns``),
        forked from the warmed parent unless ``prefork`` is off."""
        argv = [sys.executable, "-m", module, *args]
        if not self.prefork:
            return self.spawn(name, argv, netns)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if self._prefork is None or not self._prefork.alive():
            self._prefork = Prefork(self.log_dir / "prefork.log")
        log_path = self.log_dir / f"{name}.log"
        popen = self._prefork.fork(module, argv[3:], log_path, netns, argv)
        child = Child(name, argv, log_path, popen, netns, module)
        self.children[name] = child
        return child

    def spawn(self, name: str, argv: list[str], netns: Path | None = None) -> Child:
        """``argv`` as child ``name``, as :meth:`start` runs a module."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "ab") as out:
            popen = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=child_setup(os.getpid(), netns))
        child = Child(name, argv, log_path, popen, netns)
        self.children[name] = child
        return child

    def supervise(self, name: str, restart_s: float = 0.5) -> None:
        """Restart child ``name`` with the same arguments ``restart_s`` after it dies of a
        signal or a failing exit code, until :meth:`stop`: systemd's ``Restart=on-failure``
        and ``RestartSec`` (the field units, deploy/systemd)."""
        self.restarts.setdefault(name, 0)
        threading.Thread(target=self._supervise, args=(name, restart_s), daemon=True,
                         name=f"supervise-{name}").start()

    def _supervise(self, name: str, restart_s: float) -> None:
        while (child := self.children.get(name)) is not None:
            if child.popen.wait() in RESTART_PREVENT:
                return
            time.sleep(restart_s)  # RestartSec: the delay systemd keeps, not a readiness wait
            with self._lock:
                if name not in self.restarts or self.children.get(name) is not child:
                    return  # stopped, or replaced by hand meanwhile
                if child.module is not None:
                    self.start(name, child.module, child.argv[3:], child.netns)
                else:
                    self.spawn(name, child.argv, child.netns)
                self.restarts[name] += 1

    def check_running(self) -> None:
        """Raise if a child already exited (it failed: it only stops on SIGTERM); a supervised
        child that died is not a failure while its supervisor restarts it."""
        for c in list(self.children.values()):
            rc = c.popen.poll()
            if rc is not None and not (c.name in self.restarts and rc not in RESTART_PREVENT):
                raise MissionError(f"{c.name} exited with code {rc}: {c.tail()}")

    def reap(self) -> list[Child]:
        """Take out the children that died on their own (supervised ones excepted, while
        their supervisor restarts them); their codes go to :attr:`exited`."""
        dead = []
        with self._lock:
            for c in list(self.children.values()):
                rc = c.popen.poll()
                if rc is not None and not (c.name in self.restarts and rc not in RESTART_PREVENT):
                    self.children.pop(c.name)
                    self.restarts.pop(c.name, None)
                    self.exited[c.name] = rc
                    dead.append(c)
        return dead

    def kill(self, name: str) -> None:
        """SIGKILL one child (tests of crash recovery) and reap it; a supervised child is then
        restarted by its supervisor, any other one is forgotten."""
        c = self.children[name] if name in self.restarts else self.children.pop(name)
        c.popen.kill()
        c.popen.wait()

    def signal(self, name: str, sig: int) -> None:
        self.children[name].popen.send_signal(sig)

    def freeze(self, name: str, timeout_s: float = 10.0) -> None:
        """SIGSTOP child ``name`` (a hung host) and return once every thread of it has
        stopped: the signal takes effect thread by thread, and a thread still running can
        read a query and serve it (measured under load: up to 20 ms after the signal)."""
        self.signal(name, signal.SIGSTOP)
        task = Path(f"/proc/{self.children[name].popen.pid}/task")
        deadline = time.monotonic() + timeout_s
        while not all(state in "tT" for state in _thread_states(task)):
            if time.monotonic() > deadline:
                raise MissionError(f"{name}: not every thread stopped {timeout_s:g} s after "
                                   "SIGSTOP")
            time.sleep(0.001)  # polling the threads' states: the readiness signal itself

    def stop(self, names: Iterable[str] | None = None, grace_s: float = 10.0) -> dict[str, int]:
        """SIGTERM the children (all by default), wait up to ``grace_s``, SIGKILL the rest.
        Returns each one's exit code (negative: killed by that signal); all of them: with
        those of the children that died before (:attr:`exited`)."""
        names_given = names
        with self._lock:  # no supervisor restarts what is being stopped
            names = list(names) if names is not None else list(self.children)
            for n in names:
                self.restarts.pop(n, None)
            chosen = [self.children[n] for n in names]
        for c in chosen:
            if c.popen.poll() is None:
                c.popen.send_signal(signal.SIGCONT)
                c.popen.terminate()
        deadline = time.monotonic() + grace_s
        codes = {}
        for c in chosen:
            try:
                codes[c.name] = c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(c.popen.pid, signal.SIGKILL)
                codes[c.name] = c.popen.wait()
            self.children.pop(c.name, None)
        if names_given is None:
            codes.update(self.exited)
            if self._prefork is not None:
                self._prefork.close()
                self._prefork = None
        return codes


class SwarmClient:
    """A Zenoh client of the node routers for the runner and the tests."""

    def __init__(self, mission: str, connect: list[str], base_file: Path | None = None, *,
                 mode: str = "client", listen: list[str] | None = None) -> None:
        self.mission = mission
        self.session = open_session(zenoh_config(mode, listen or [], connect, base_file),
                                    "the mission runner")
        self._alive: set[str] = set()
        self._gone_at: dict[str, float] = {}
        """Token key -> when it last went (monotonic s): a process restarted at once holds
        its token again before a waiter may have looked (see :meth:`wait_gone`)."""
        self._cond = threading.Condition()
        self._sub = self.session.liveliness().declare_subscriber(
            f"{keys.ROOT}/{mission}/**", self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
                self._gone_at[key] = time.monotonic()
            self._cond.notify_all()

    def alive(self, kind: str) -> set[str]:
        with self._cond:
            return set(self._held_keys(kind))

    def _held_keys(self, kind: str) -> dict[str, str]:
        """Id -> token key of each ``kind`` whose token is held (the caller holds the lock)."""
        return {keys.id_in(k, kind): k for k in self._alive if f"/{kind}/" in k}

    def wait_alive(self, kind: str, ids: Iterable[str], timeout_s: float,
                   procs: ProcessGroup | None = None) -> None:
        """Block until every ``kind`` ("node" or "robot") in ``ids`` holds its liveliness
        token; raise MissionError naming the missing ones after ``timeout_s``."""
        want = set(ids)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not want <= self.alive(kind):
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(want - self.alive(kind))
                    raise MissionError(f"{kind}s not ready after {timeout_s:g} s: {missing}")
                self._cond.wait(timeout=min(left, 0.5))
                if procs is not None:
                    procs.check_running()

    def wait_gone(self, kind: str, ids: Iterable[str], timeout_s: float,
                  since: float | None = None) -> None:
        """Block until none of ``ids`` holds its liveliness token any more (the process died,
        or its link to this client's router was cut); raise MissionError after ``timeout_s``.

        ``since`` (a ``time.monotonic()`` taken before the kill): a token that went after it
        counts as gone though it is back, for a supervised process restarts its ``RestartSec``
        after dying, maybe before this call looks."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while held := self._held(kind, set(ids), since):
                left = deadline - time.monotonic()
                if left <= 0:
                    went = "" if since is None else ", their tokens never went since"
                    raise MissionError(f"{kind}s still alive after {timeout_s:g} s{went}: "
                                       f"{sorted(held)}")
                self._cond.wait(timeout=left)

    def _held(self, kind: str, ids: set[str], since: float | None) -> set[str]:
        """Those of ``ids`` whose token is held and has not gone since ``since``."""
        return {i for i, k in self._held_keys(kind).items() if i in ids
                and (since is None or self._gone_at.get(k, -math.inf) < since)}

    def query(self, key: str, payload: bytes, timeout_s: float) -> bytes | None:
        """One reply's payload, or None if none came in time."""
        for reply in self.session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def status(self, node_id: str, include_map: bool = False, timeout_s: float = 5.0
               ) -> StatusReply:
        """The node's status, asked again until ``timeout_s``: a query without a route (this
        client reconnecting, the node's session just reopened) ends at once, unanswered."""
        payload = encode(StatusRequest(mission=self.mission, include_map=include_map))
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            raw = self.query(keys.status(self.mission, node_id), payload, left)
            if raw is not None:
                return decode(raw, StatusReply)
            time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
        raise MissionError(f"node {node_id} did not answer a status query in {timeout_s:g} s")

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def write_settings(path: Path, doc: dict) -> Path:
    """A process's settings as the TOML file a deployment installs (deploy/examples)."""
    import tomli_w

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(tomli_w.dumps(doc))
    return path
