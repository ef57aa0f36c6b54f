"""Children forked from the warmed parent (sim.prefork) are the runner's own, as exec'd ones
are: waited for, signalled, restarted, with their output in their log, their command line as
their title, and no lingering process of the prefork's once the group stops."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest

from sim.mission_procs import ForkedProcess, ProcessGroup


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[1])


def _cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


@pytest.fixture
def group(tmp_path):
    procs = ProcessGroup(tmp_path / "logs")
    try:
        yield procs
    finally:
        procs.stop(grace_s=5.0)


def _wait_for(check, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_a_forked_child_runs_the_module_as_python_dash_m_and_is_the_runners(group):
    child = group.start("plat", "platform", [])
    assert isinstance(child.popen, ForkedProcess)
    assert child.popen.wait(timeout=20) == 0
    assert "Linux" in child.log_path.read_text()  # python -m platform's output, in its log


def test_a_long_running_child_is_signalled_stopped_and_titled_as_its_command(group, tmp_path):
    child = group.start("http", "http.server", ["0", "--bind", "127.0.0.1",
                                                "--directory", str(tmp_path)])
    pid = child.popen.pid
    assert _ppid(pid) == os.getpid()  # adopted: this process waits for it
    assert os.getsid(pid) == pid  # its own session, as start_new_session gives
    _wait_for(lambda: "-m http.server 0" in _cmdline(pid))
    assert _cmdline(pid).startswith(sys.executable)
    assert child.popen.poll() is None
    codes = group.stop(grace_s=10)
    assert codes["http"] == -signal.SIGTERM


def test_a_supervised_forked_child_is_forked_again_after_it_dies(group, tmp_path):
    child = group.start("http", "http.server", ["0", "--bind", "127.0.0.1",
                                                "--directory", str(tmp_path)])
    group.supervise("http", restart_s=0.05)
    first = child.popen.pid
    os.kill(first, signal.SIGKILL)
    _wait_for(lambda: group.restarts["http"] == 1)
    again = group.children["http"]
    assert isinstance(again.popen, ForkedProcess) and again.popen.pid != first
    assert again.popen.poll() is None


def test_exec_when_prefork_is_off(tmp_path):
    procs = ProcessGroup(tmp_path / "logs", prefork=False)
    try:
        child = procs.start("plat", "platform", [])
        assert not isinstance(child.popen, ForkedProcess)
        assert child.popen.wait(timeout=20) == 0
    finally:
        procs.stop(grace_s=5.0)


WARMED_CHILD = """
import os, subprocess, sys
runs = []
real_run = subprocess.run
subprocess.run = lambda *a, **k: runs.append(a[0]) or real_run(*a, **k)
from sim import prefork
prefork._warm()
assert len(runs) == 1, runs  # every schema in one child
assert "foxglove" not in sys.modules  # derived there, not in the warmed parent,
assert "pydantic" not in sys.modules and "_hashlib" not in sys.modules  # which stays lean
pid = os.fork()
if pid == 0:
    from protocol.foxglove_records import FoxgloveRecord
    kinds = FoxgloveRecord.__subclasses__()
    held = all(k.mcap_json_schema()["title"] == k.mcap_schema_name for k in kinds)
    os._exit(0 if held and len(kinds) >= 5 and len(runs) == 1 else 3)
sys.exit(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]))
"""


def test_a_child_of_the_warmed_parent_holds_every_foxglove_schema_without_a_child_of_its_own():
    """Each of a mission's processes derived the schema of its first map (foxglove.Grid) in
    a child process of its own, about 0.1 s of CPU each, all in the first way back; the
    warmed parent derives them all once, in one child, before it forks."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", WARMED_CHILD], cwd=root, capture_output=True,
                          text=True, timeout=120, env=os.environ | {"PYTHONPATH": str(root)})
    assert proc.returncode == 0, proc.stderr


_EXIT_WITHOUT_TEARDOWN = """
import atexit, sys, threading, time
from pathlib import Path
from sim.prefork import _exit_without_teardown
out = Path(sys.argv[1])
atexit.register(lambda: (out / "atexit").write_text("ran"))
def late():
    time.sleep(0.2)
    (out / "thread").write_text("joined")
threading.Thread(target=late).start()
print("buffered", end="")  # no newline: still in stdout's buffer
_exit_without_teardown(sys.argv[2] if sys.argv[2] != "int" else 3)
"""


@pytest.mark.parametrize(("code", "status", "stderr"), [("bye", 1, "bye\n"), ("int", 3, "")])
def test_a_child_ends_as_the_interpreter_would_without_its_teardown(tmp_path, code, status,
                                                                     stderr):
    """A forked child ends without freeing every object (sim.prefork._exit_without_teardown),
    but as a program's exit: threads joined, atexit functions run, output flushed, the
    exit status of sys.exit's argument."""
    import subprocess

    done = subprocess.run([sys.executable, "-c", _EXIT_WITHOUT_TEARDOWN, str(tmp_path), code],
                          capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).resolve().parents[1])
    assert (done.returncode, done.stdout, done.stderr) == (status, "buffered", stderr)
    assert (tmp_path / "atexit").read_text() == "ran"
    assert (tmp_path / "thread").read_text() == "joined"
