"""A warmed parent for a simulated mission's processes: ``python -m sim.prefork RUNNER_PID``.

Each robot agent or node server started as ``python -m MODULE`` spends about a second of CPU
importing numpy, pydantic, shapely, zenoh and pheronet before it does anything; a paper-scale
mission starts 66 of them on two cores. This process imports a module once and forks each
child from itself, so that the child starts with every import done and shares the imported
pages with its siblings until it writes them.

Fork is safe here only because this process is single-threaded: it opens no Zenoh session
(importing zenoh starts no thread; a session does) and runs numpy's OpenBLAS with one thread
(``OPENBLAS_NUM_THREADS=1`` before numpy loads: its pool is a thread). Each child is then as
if exec'd: ``python -m MODULE ARGS`` in a new session, output to its log, its process title
that command line, run by :func:`runpy.run_module` as ``-m`` runs it, ended by the
interpreter's normal exit.

Each child is the runner's own (``mission_procs.ProcessGroup`` waits for it, signals it,
restarts it): the runner is a child subreaper (``PR_SET_CHILD_SUBREAPER``), and a short-lived
intermediate forks the child and exits, so that the kernel hands the child to the runner.
The child then dies with the runner (``PR_SET_PDEATHSIG``), as an exec'd one does.

Requests come on stdin, one JSON object a line: ``module``, ``args``, ``log`` (a file),
``netns`` (a /run/netns file or null), ``title``; each is answered on stdout with
``{"pid": N}`` or ``{"error": "..."}``. The process ends when stdin closes, or with the runner.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before anything imports numpy

import atexit  # noqa: E402
import contextlib  # noqa: E402
import ctypes  # noqa: E402
import gc  # noqa: E402
import importlib  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import runpy  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from typing import NoReturn  # noqa: E402

_LIBC = ctypes.CDLL(None, use_errno=True)
PR_SET_PDEATHSIG = 1
CLONE_NEWNET = 0x40000000
ADOPTION_TIMEOUT_S = 5.0
"""How long a child waits to become the runner's (its intermediate exits at once)."""


def _read_line(fd: int, buffer: bytearray) -> bytes | None:
    """One line from ``fd`` (unbuffered reads: a forked child must not inherit buffered input)."""
    while b"\n" not in buffer:
        chunk = os.read(fd, 65536)
        if not chunk:
            return None
        buffer.extend(chunk)
    line, _, rest = bytes(buffer).partition(b"\n")
    buffer[:] = rest
    return line


def _main_of(module: str) -> str:
    """The module ``python -m module`` runs: a package's ``__main__``, or ``module``."""
    spec = importlib.util.find_spec(module)
    package = spec is not None and spec.submodule_search_locations is not None
    return f"{module}.__main__" if package else module


def _preload(module: str) -> None:
    """Import what ``python -m module`` runs, without running it."""
    importlib.import_module(_main_of(module))


def _adopted(runner: int) -> None:
    """In the child: wait until the kernel made it the runner's, then die with the runner."""
    deadline = time.monotonic() + ADOPTION_TIMEOUT_S
    while os.getppid() != runner:
        if time.monotonic() > deadline:
            os._exit(1)
        time.sleep(0.0005)
    _LIBC.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != runner:  # the runner died before prctl took effect
        os._exit(1)


def _become(req: dict, runner: int) -> None:
    """In the child (in its own session already, :func:`_fork`): its log, network namespace,
    title and ``sys.argv``."""
    _adopted(runner)
    out = os.open(req["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(out, 1)
    os.dup2(out, 2)
    os.close(null)
    os.close(out)
    sys.stdin = open(0, closefd=False)  # noqa: SIM115 - fd 0 is /dev/null now
    if req.get("netns"):
        fd = os.open(req["netns"], os.O_RDONLY)
        if _LIBC.setns(fd, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), f"setns {req['netns']}")
        os.close(fd)
    import setproctitle

    setproctitle.setproctitle(req["title"])
    sys.argv = [req["module"], *req["args"]]


def _fork(req: dict, runner: int) -> tuple[int, bool]:
    """Fork the child of ``req`` through an intermediate; (its pid, whether we are it)."""
    r, w = os.pipe()
    mid = os.fork()
    if mid == 0:
        os.close(r)
        child = os.fork()
        if child == 0:
            os.setsid()  # before its pid is reported: the runner may look at it at once
            os.write(w, str(os.getpid()).encode())
            os.close(w)
            return 0, True
        os.close(w)
        os._exit(0)
    os.close(w)
    pid = int(os.read(r, 32) or b"0")
    os.close(r)
    os.waitpid(mid, 0)
    return pid, False


def _warm() -> None:
    """Work every child would repeat: the Foxglove records' JSON Schemas, derived by a child
    process of its own in each (about 0.1 s of CPU, 66 times in a paper-scale mission, all
    as the fleet first comes back to its nodes), derived here once instead."""
    from protocol.foxglove_schemas import preload_records

    preload_records()


def _exit_without_teardown(code: object) -> NoReturn:
    """End a child as the interpreter's exit would, less the teardown of every object.

    What the exit does for a program comes first: its threads are joined, its ``atexit``
    functions run (logging's flush among them), its output is flushed. Then the process
    ends, where the interpreter would free every module, function and dict one by one: in a
    forked child, most of them the parent's pages, each written (copied) before it is freed.
    66 children doing that at a mission's end took about a second of two cores' time."""
    threading_shutdown = getattr(threading, "_shutdown", None)  # what the interpreter calls
    if threading_shutdown is not None:
        threading_shutdown()
    atexit._run_exitfuncs()
    if code is not None and not isinstance(code, int):
        print(code, file=sys.stderr)  # as sys.exit("message") does
        code = 1
    with contextlib.suppress(Exception):
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code or 0)


def main(argv: list[str]) -> int:
    runner = int(argv[0])
    buffer = bytearray()
    with contextlib.suppress(Exception):  # else each child derives them, as when exec'd
        _warm()
    while (line := _read_line(0, buffer)) is not None:
        req = json.loads(line)
        with contextlib.suppress(Exception):  # the child fails the same way, into its log
            _preload(req["module"])
        gc.freeze()  # what the imports made stays untouched by the children's collections
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            pid, child = _fork(req, runner)
        except OSError as exc:
            os.write(1, json.dumps({"error": f"fork: {exc}"}).encode() + b"\n")
            continue
        if child:
            try:
                _become(req, runner)
            except BaseException:  # noqa: BLE001 - into the child's log, if it got that far
                import traceback

                traceback.print_exc()
                os._exit(1)
            # run afresh as __main__, as -m does (the preloaded copy only warmed the imports)
            sys.modules.pop(_main_of(req["module"]), None)
            code: object = 0
            try:
                runpy.run_module(req["module"], run_name="__main__", alter_sys=True)
            except SystemExit as exc:
                code = exc.code
            _exit_without_teardown(code)
        os.write(1, json.dumps({"pid": pid}).encode() + b"\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
