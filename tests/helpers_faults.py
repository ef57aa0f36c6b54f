"""Run ``robot-agent`` and kill one of its threads once the agent is up, for fault injection.

    python tests/helpers_faults.py THREAD_NAME_PREFIX -- <robot-agent arguments>

Once a thread named ``agent`` (the mission loop) runs, and a thread whose name starts with the
prefix, it waits half a second and raises :class:`InjectedFault` in that thread (CPython's
``PyThreadState_SetAsyncExc``: the thread ends, whatever it was doing), after printing
``FAULT <thread name> <CLOCK_MONOTONIC s>`` on stderr.
"""

from __future__ import annotations

import ctypes
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_agent.__main__ import main  # noqa: E402


class InjectedFault(BaseException):
    """Raised in the victim thread: a BaseException, so that no ``except Exception`` of the
    thread's own (a sink's guarded write, the reader's last-words log) keeps it alive."""


def _kill_when_up(prefix: str) -> None:
    while True:
        threads = threading.enumerate()
        victims = [t for t in threads if t.name.startswith(prefix)]
        if victims and any(t.name == "agent" for t in threads):
            break
        time.sleep(0.05)
    time.sleep(0.5)
    victim = victims[0]
    print(f"FAULT {victim.name} {time.monotonic():.3f}", file=sys.stderr, flush=True)
    assert victim.ident is not None
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(victim.ident),
                                               ctypes.py_object(InjectedFault))


if __name__ == "__main__":
    prefix, sep, *argv = sys.argv[1:]
    assert sep == "--", "usage: helpers_faults.py PREFIX -- ARGS"
    threading.Thread(target=_kill_when_up, args=(prefix,), daemon=True).start()
    sys.exit(main(argv))
