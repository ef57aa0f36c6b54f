"""runtime.systemd against a real AF_UNIX datagram socket standing in for systemd's
``$NOTIFY_SOCKET``, and journal priority prefixes on a real journal-like stream."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from helpers_procs import dies_with_us
from helpers_systemd import FakeSystemd

from runtime.systemd import (
    JournalFormatter,
    Watchdog,
    notify,
    notify_ready,
    notify_status,
    notify_stopping,
    setup_logging,
    stream_is_journal,
    watchdog_interval_s,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(params=["path", "abstract"])
def systemd(request, tmp_path):
    address = (str(tmp_path / "notify.sock") if request.param == "path"
               else f"@pheronet-test-{os.getpid()}-{id(tmp_path)}")
    fake = FakeSystemd(address)
    try:
        yield fake
    finally:
        fake.close()


def test_ready_status_and_stopping_reach_the_socket(systemd):
    assert notify_ready("serving n1 on tls/127.0.0.1:7447", env=systemd.env)
    assert systemd.receive() == (["READY=1", "STATUS=serving n1 on tls/127.0.0.1:7447"], os.getpid())
    assert notify_status("3 robots\nseen", env=systemd.env)
    assert systemd.receive()[0] == ["STATUS=3 robots seen"]
    assert notify_stopping(env=systemd.env)
    assert systemd.receive()[0] == ["STOPPING=1"]


def test_outside_systemd_everything_is_a_quiet_no_op(tmp_path):
    assert notify("READY=1", env={}) is False
    assert notify("READY=1", env={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")}) is False
    assert notify("READY=1", env={"NOTIFY_SOCKET": "relative.sock"}) is False
    wd = Watchdog.from_env({})
    assert not wd.enabled and wd.ping() is False


def test_watchdog_pings_at_most_every_half_interval(systemd):
    now = [100.0]
    env = {**systemd.env, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    wd = Watchdog.from_env(env, clock=lambda: now[0])
    assert wd.interval_s == 2.0 and wd.period_s == 1.0
    assert wd.ping() is True
    assert systemd.receive()[0] == ["WATCHDOG=1"]
    now[0] = 100.9
    assert wd.ping() is False and not systemd.pending()
    now[0] = 101.0
    assert wd.ping() is True
    assert systemd.receive()[0] == ["WATCHDOG=1"]


def test_watchdog_for_another_pid_or_garbage_is_disabled():
    assert watchdog_interval_s({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "30000000"}) == 30.0


def journal_stream(path: Path):
    f = open(path, "w")  # noqa: SIM115 - closed by the caller
    st = os.fstat(f.fileno())
    return f, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}


def test_journal_lines_carry_syslog_priorities(tmp_path):
    f, env = journal_stream(tmp_path / "journal")
    root = logging.getLogger()
    saved = (root.handlers[:], root.level)
    try:
        assert stream_is_journal(f, env)
        handler = setup_logging(logging.DEBUG, stream=f, env=env)
        assert isinstance(handler.formatter, JournalFormatter)
        log = logging.getLogger("pheronet.test")
        log.debug("d")
        log.info("i")
        log.warning("w")
        log.error("e")
        log.critical("c")
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            log.exception("failed")
        handler.flush()
    finally:
        root.handlers[:], root.level = saved
        f.close()
    lines = (tmp_path / "journal").read_text().splitlines()
    assert lines[:5] == ["<7>pheronet.test: d", "<6>pheronet.test: i", "<4>pheronet.test: w",
                         "<3>pheronet.test: e", "<2>pheronet.test: c"]
    assert lines[5] == "<3>pheronet.test: failed"
    assert len(lines) > 7 and all(line.startswith("<3>") for line in lines[5:])
    assert lines[-1] == "<3>RuntimeError: boom"


def test_plain_timestamps_when_not_the_journal_stream(tmp_path):
    f, env = journal_stream(tmp_path / "journal")
    other = open(tmp_path / "redirected", "w")  # noqa: SIM115
    root = logging.getLogger()
    saved = (root.handlers[:], root.level)
    try:
        assert not stream_is_journal(other, env)  # JOURNAL_STREAM names another file
        handler = setup_logging(logging.INFO, stream=other, env=env)
        logging.getLogger("pheronet.test").warning("w")
        handler.flush()
    finally:
        root.handlers[:], root.level = saved
        f.close()
        other.close()
    line = (tmp_path / "redirected").read_text().strip()
    assert not line.startswith("<") and line.endswith("WARNING pheronet.test: w")
    assert line[:4].isdigit()  # 2026-...


CHILD = """
import logging, sys
from runtime.systemd import Watchdog, notify_ready, notify_stopping, setup_logging
setup_logging(logging.INFO)
log = logging.getLogger("child")
wd = Watchdog.from_env()
log.info("starting")
notify_ready("up")
assert wd.ping()
log.warning("stopping")
notify_stopping()
"""


def test_a_real_process_notifies_and_logs_for_the_journal(systemd, tmp_path):
    """A child process as systemd starts it: NOTIFY_SOCKET, WATCHDOG_USEC and a stderr that is
    the journal stream; its messages come from its own pid (NotifyAccess=main)."""
    err_path = tmp_path / "stderr"
    with open(err_path, "w") as err:
        st = os.fstat(err.fileno())
        env = {**os.environ, **systemd.env, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}",
               "WATCHDOG_USEC": "10000000", "PYTHONPATH": str(ROOT)}
        env.pop("WATCHDOG_PID", None)
        child = subprocess.Popen([sys.executable, "-c", CHILD], stderr=err, env=env,
                                 start_new_session=True, preexec_fn=dies_with_us())
        try:
            got = [systemd.receive() for _ in range(3)]
            assert child.wait(timeout=30) == 0
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
    assert [m for m, _ in got] == [["READY=1", "STATUS=up"], ["WATCHDOG=1"], ["STOPPING=1"]]
    assert {pid for _, pid in got} == {child.pid}
    assert err_path.read_text().splitlines() == ["<6>child: starting", "<4>child: stopping"]


def test_node_server_tells_systemd_ready_feeds_the_watchdog_and_says_stopping(tmp_path):
    """The real node-server under a fake systemd: READY=1 once it serves, WATCHDOG=1 from its
    main loop, STOPPING=1 on SIGTERM, exit 0."""
    import signal
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "mission.toml").write_text(
        'mission = "sd"\naoi = [[0, 0], [100, 0], [100, 100], [0, 100]]\ncell_m = 10\n'
        'nodes = [{ id = "n1", x_m = 50, y_m = 50 }]\n')
    (tmp_path / "node.toml").write_text(
        f'node_id = "n1"\nmission_file = "mission.toml"\nfleet = ["r1"]\n'
        f'listen = ["tcp/127.0.0.1:{port}"]\nconnect = []\nstate_dir = "state"\n')
    fake = FakeSystemd(str(tmp_path / "notify.sock"))
    env = {**os.environ, **fake.env, "WATCHDOG_USEC": "400000"}
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([sys.executable, "-m", "node_server", "--config", str(tmp_path / "node.toml")],
                            cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True, preexec_fn=dies_with_us())
    try:
        seen: list[str] = []
        while "READY=1" not in seen:
            seen += fake.receive()[0]
        while "WATCHDOG=1" not in seen:
            seen += fake.receive()[0]
        proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in seen:
            seen += fake.receive()[0]
        assert proc.wait(timeout=30) == 0, proc.stderr.read().decode()[-500:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        fake.close()
