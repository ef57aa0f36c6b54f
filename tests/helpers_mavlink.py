"""Run ``sim.mavlink_vehicle`` as a real process for the MAVLink adapter tests."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers_procs import dies_with_us

from adapters.mavlink import MavlinkAdapter
from adapters.mavlink_config import MavlinkConfig
from protocol.config import MissionConfig

REPO = Path(__file__).resolve().parents[1]
ORIGIN = {"lat_deg": 41.934899, "lon_deg": 123.653555}  # the paper's lake trial node

FAST_SIM = ("--heartbeat-hz", "5", "--speedup", "20", "--param", "FS_GCS_TIMEOUT=20")
"""Heartbeats at 5 Hz make mode and arming confirmations quick; the vehicle's clock 20 times
real time, with a GCS failsafe timeout of 1 wall second (a loaded machine stalls threads)."""


def mission(**overrides) -> MissionConfig:
    """The paper's 150 m x 150 m lake AOI, 30 m cells, one node at the centre."""
    doc = {"mission": "lake", "origin": ORIGIN, "cell_m": 30.0,
           "aoi": [(-75, -75), (75, -75), (75, 75), (-75, 75)],
           "nodes": [{"id": "n1", "x_m": 0.0, "y_m": 0.0}]}
    return MissionConfig.model_validate(doc | overrides)


def adapter_config(connection: str, **overrides) -> MavlinkConfig:
    """Short timeouts for tests; heartbeats often enough for FAST_SIM's speed-up."""
    doc = {"connection": connection, "allow_arming": True, "connect_timeout_s": 10.0,
           "gcs_heartbeat_hz": 20.0, "vehicle_speedup": 20.0,
           "heartbeat_timeout_s": 1.0, "command_timeout_s": 0.5, "retries": 4,
           "ekf_timeout_s": 10.0, "rates_hz": {"GLOBAL_POSITION_INT": 10.0, "GPS_RAW_INT": 2.0,
                                               "EKF_STATUS_REPORT": 5.0,
                                               "POSITION_TARGET_GLOBAL_INT": 5.0,
                                               "SYSTEM_TIME": 2.0, "FENCE_STATUS": 5.0,
                                               "SYS_STATUS": 5.0}}
    return MavlinkConfig.model_validate(doc | overrides)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(condition: Callable[[], object], timeout_s: float, what: str):
    """Poll ``condition`` until it is truthy; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}")


class VehicleProcess:
    """``python -m sim.mavlink_vehicle`` in its own session; stdin is its control channel.

    :param listen: the simulator's ``--listen`` connection (port 0: it picks one).
    :param log_path: where its stderr goes, for post-mortems.
    """

    def __init__(self, listen: str, *args: str, log_path: Path) -> None:
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.mavlink_vehicle", "--listen", listen, *args],
            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True,
            start_new_session=True, preexec_fn=dies_with_us(), env=os.environ | {"PYTHONUNBUFFERED": "1"})
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        try:
            ready = self.expect("READY ", timeout_s=30.0)  # a ceiling: slow when loaded
        except BaseException:
            self.stop()  # never leave it running
            raise
        self.connection = ready.removeprefix("READY ")
        self.port = int(self.connection.rsplit(":", 1)[1])

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line.rstrip("\n"))

    def expect(self, prefix: str, timeout_s: float = 5.0) -> str:
        """The next stdout line starting with ``prefix``."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.proc.poll() is not None and self._lines.empty():
                raise AssertionError(f"simulator printed no {prefix!r} line "
                                     f"(exit code {self.proc.poll()})")
            try:
                line = self._lines.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                continue
            if line.startswith(prefix):
                return line
            if line.startswith("ERR "):
                raise AssertionError(f"simulator: {line}")

    def control(self, command: str) -> None:
        """Send a control command and wait for its OK."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        self.expect(f"OK {command}")

    def stop(self) -> int:
        """SIGTERM, then SIGKILL if it lingers; returns the exit code."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                stream.close()
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def vehicles(tmp_path):
    """A factory of simulator processes, all stopped at teardown."""
    started: list[VehicleProcess] = []

    def start(*args: str, listen: str = "udpin:127.0.0.1:0") -> VehicleProcess:
        vehicle = VehicleProcess(listen, *FAST_SIM, *args,
                                 log_path=tmp_path / f"vehicle{len(started)}.log")
        started.append(vehicle)
        return vehicle

    yield start
    for vehicle in started:
        vehicle.stop()


@pytest.fixture
def adapters():
    """A factory of MAVLink adapters (not started), all closed at teardown."""
    made: list[MavlinkAdapter] = []

    def make(config: MavlinkConfig, mission_config: MissionConfig | None = None,
             **kwargs) -> MavlinkAdapter:
        adapter = MavlinkAdapter(config, mission_config or mission(), **kwargs)
        made.append(adapter)
        return adapter

    yield make
    for adapter in made:
        adapter.close()


class UdpRouter:
    """What mavlink-router does on a companion computer, over real UDP on 127.0.0.1: every
    datagram from the vehicle goes to every client heard from, and every client's to the
    vehicle. Clients connect with ``udpout:127.0.0.1:<port>``."""

    def __init__(self, vehicle_port: int) -> None:
        self._vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle.connect(("127.0.0.1", vehicle_port))
        self._server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._server.bind(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._clients: set[tuple[str, int]] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self._vehicle, self._server], [], [], 0.05)
            for sock in ready:
                try:
                    data, peer = sock.recvfrom(65535)
                except OSError:
                    continue  # the vehicle not listening yet (ICMP port unreachable)
                if sock is self._server:
                    self._clients.add(peer)
                    with contextlib.suppress(OSError):
                        self._vehicle.send(data)
                else:
                    for client in self._clients:
                        self._server.sendto(data, client)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._vehicle.close()
        self._server.close()


def run_agent(config, mission: MissionConfig, make_adapter: Callable[[object], MavlinkAdapter],
              timeout_s: float):
    """The agent's FSM (robot_agent.agent.Agent, in a thread) on a real Zenoh session to the
    config's nodes, driving ``make_adapter(session)`` until it took ``config.max_steps``
    steps; raises what the agent raised. Returns the agent; its recording is closed."""
    from robot_agent.agent import Agent
    from robot_agent.link import Link, RealTimeClock
    from runtime.settings import open_session, zenoh_config

    steps = config.max_steps
    stop = threading.Event()
    recorder = config.open_recorder(mission.mission)
    failure: list[Exception] = []
    try:
        with open_session(zenoh_config("client", [], config.connect), "test") as session:
            adapter = make_adapter(session)
            link = Link(session, mission.mission, config.robot_id).open()
            agent = Agent(config, mission, adapter, link, RealTimeClock(link, 0.02, stop),
                          recorder)

            def run() -> None:
                try:
                    agent.run(stop)
                except Exception as exc:  # handed to the test thread below
                    failure.append(exc)

            runner = threading.Thread(target=run)
            runner.start()
            try:
                wait_until(lambda: agent.step >= steps or failure, timeout_s, f"{steps} steps")
            finally:
                stop.set()
                runner.join(timeout=10)
                adapter.close()
                link.close()
    finally:
        recorder.close()
    assert not failure, failure
    return agent
