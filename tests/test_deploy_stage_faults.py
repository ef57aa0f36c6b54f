"""A process whose stage dies is dead: each stage thread of the node server and of the station
killed in turn (the settings key ``debug_kill_stage``, ``runtime.lifecycle.StageFaults``), the
real process under a fake systemd. It has said READY=1 and fed its watchdog; after the kill
it feeds it no more, says which stage died, and exits 70 within the watchdog period, so
systemd restarts it (``Restart=on-failure``) even before the watchdog would."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers_procs import dies_with_us
from helpers_systemd import FakeSystemd

from runtime.lifecycle import EXIT_STAGE_DIED

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_S = 10.0
"""A third of the units' 30 s, so that a dying process is checked well inside it."""
NODE_STAGES = ["stall-watch", "admission", "state", "egress"]
STATION_STAGES = ["picture", "poll"]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(argv: list[str], fake: FakeSystemd | None) -> subprocess.Popen:
    env = {**os.environ, **(fake.env if fake else {}),
           "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    env.pop("WATCHDOG_PID", None)
    if fake is None:
        env.pop("NOTIFY_SOCKET", None)
    return subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=dies_with_us())


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@pytest.fixture
def mission(tmp_path: Path) -> Path:
    path = tmp_path / "mission.toml"
    path.write_text('mission = "sd"\naoi = [[0, 0], [100, 0], [100, 100], [0, 100]]\n'
                    'cell_m = 10\nnodes = [{ id = "n1", x_m = 50, y_m = 50 }]\n')
    return path


def _node(tmp_path: Path, port: int, fake: FakeSystemd | None, extra: str = ""
          ) -> subprocess.Popen:
    config = tmp_path / f"node-{port}.toml"
    config.write_text(f'node_id = "n1"\nmission_file = "mission.toml"\nfleet = ["r1"]\n'
                      f'listen = ["tcp/127.0.0.1:{port}"]\nstate_dir = "state-{port}"\n{extra}')
    return _start(["-m", "node_server", "--config", str(config)], fake)


def _dies_of(proc: subprocess.Popen, fake: FakeSystemd, stage: str) -> None:
    """READY=1 and a first WATCHDOG=1, then no other: the death named, exit 70 in time."""
    fake.until("READY=1", timeout_s=60.0)  # a process starting on a loaded machine
    fake.until("WATCHDOG=1")
    fed_s = time.monotonic()
    after = fake.until("STOPPING=1")
    assert "WATCHDOG=1" not in after, after
    assert any(a.startswith("STATUS=") and f"stage '{stage}' died" in a for a in after), after
    code = proc.wait(timeout=max(0.0, WATCHDOG_S - (time.monotonic() - fed_s)))
    err = proc.stderr.read() if proc.stderr else ""
    assert code == EXIT_STAGE_DIED, err[-2000:]
    assert f"stage '{stage}' died" in err


@pytest.mark.parametrize("stage", NODE_STAGES)
def test_a_node_server_whose_stage_dies_exits_70_within_the_watchdog_period(tmp_path, mission,
                                                                            stage):
    fake = FakeSystemd(str(tmp_path / "notify.sock"))
    proc = _node(tmp_path, _port(), fake, f'debug_kill_stage = "{stage}"\n')
    try:
        _dies_of(proc, fake, stage)
    finally:
        _stop(proc)
        fake.close()


@pytest.mark.parametrize("stage", STATION_STAGES)
def test_a_station_whose_stage_dies_exits_70_within_the_watchdog_period(tmp_path, mission,
                                                                        stage):
    port = _port()
    router = _node(tmp_path, port, None)
    fake = FakeSystemd(str(tmp_path / "notify.sock"))
    config = tmp_path / "station.toml"
    config.write_text(f'mission_file = "mission.toml"\nconnect = ["tcp/127.0.0.1:{port}"]\n'
                      f'port = 0\nrecord = "station.mcap"\ndebug_kill_stage = "{stage}"\n')
    proc = _start(["-m", "station", "--config", str(config)], fake)
    try:
        _dies_of(proc, fake, stage)
    finally:
        _stop(proc)
        _stop(router)
        fake.close()
