"""``robot-payload`` as a real process: a sensor's JSON lines on stdin, UDP and TCP reach the
detections key of a real Zenoh router on 127.0.0.1, a bad line is one warning and the bridge
goes on; a rehearsal detects the mission's targets along the track of a MAVLink vehicle (the
simulator, behind a mavlink-router-like UDP relay that the agent's adapter shares)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from helpers_mavlink import (
    ORIGIN,
    REPO,
    UdpRouter,
    adapter_config,
    adapters,
    vehicles,
    wait_until,
)
from helpers_procs import dies_with_us

from adapters.base import Waypoint
from protocol.config import load_mission
from protocol.keys import robot_detections
from runtime.settings import zenoh_config
from sim.mission_procs import free_port

__all__ = ["adapters", "vehicles"]  # fixtures

MISSION = {"mission": "lake", "origin": ORIGIN, "cell_m": 30.0,
           "aoi": [(-75, -75), (75, -75), (75, 75), (-75, 75)],
           "nodes": [{"id": "n1", "x_m": 0.0, "y_m": 0.0}],
           "targets": [{"id": "near", "x_m": 30.0, "y_m": 6.0},
                       {"id": "far", "x_m": -60.0, "y_m": 60.0}]}


class Router:
    """A Zenoh router on a free port of 127.0.0.1 that collects the robot's detections."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(zenoh_config("router", [self.endpoint], []))
        self.seen: list[dict] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(robot_detections("lake", "usv1"), self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.seen.append(json.loads(sample.payload.to_bytes()))

    def targets(self) -> dict[str, dict]:
        with self._lock:
            return {d["target_id"]: d for d in self.seen}

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def router():
    r = Router()
    yield r
    r.close()


@pytest.fixture
def payload(tmp_path, router):
    """A factory of ``robot-payload`` processes on the lake mission, stopped at teardown."""
    mission_file = tmp_path / "mission.json"
    mission_file.write_text(json.dumps(MISSION))
    started: list[subprocess.Popen] = []

    def start(*args: str) -> tuple[subprocess.Popen, list[str]]:
        proc = subprocess.Popen(
            [sys.executable, "-m", "robot_agent.payload_cli", "--robot-id", "usv1",
             "--mission-file", str(mission_file), "--connect", router.endpoint, "-v", *args],
            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=open(tmp_path / f"payload{len(started)}.log", "w"),  # noqa: SIM115
            start_new_session=True, preexec_fn=dies_with_us(), env=os.environ | {"PYTHONUNBUFFERED": "1"})
        started.append(proc)
        assert proc.stdout is not None
        ready = proc.stdout.readline().decode()  # its readiness line, once its inputs listen
        assert ready.startswith("READY "), (ready, (tmp_path / "payload0.log").read_text())
        return proc, ready.split()[1:]

    yield start
    for proc in started:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _stderr(tmp_path, n: int = 0) -> str:
    return (tmp_path / f"payload{n}.log").read_text()


def test_lines_from_stdin_udp_and_tcp_reach_the_detections_key(payload, router, tmp_path):
    proc, sources = payload("--input", "-", "--input", "udp:127.0.0.1:0",
                            "--input", "tcp:127.0.0.1:0")
    assert sources[0] == "stdin"
    udp_port, tcp_port = (int(s.rsplit(":", 1)[1]) for s in sources[1:])
    assert proc.stdin is not None
    proc.stdin.write(b'{"target_id": "t01", "x_m": 1.5, "y_m": 2.0, "time_unix_s": 1718000000.5}\n'
                     b'{"target_id": "t 02", "x_m": 1.0, "y_m": 2.0}\n'
                     b'{"target_id": "t02", "x_m": -3.0, "y_m": 4.0}\n')
    proc.stdin.flush()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        udp.sendto(b'{"target_id": "t03", "x_m": 5, "y_m": 6}\nnot json\n', ("127.0.0.1", udp_port))
    with socket.create_connection(("127.0.0.1", tcp_port)) as tcp:
        tcp.sendall(b'[1, 2]\n{"target_id": "t04", "x_m": 7,')
        tcp.sendall(b' "y_m": 8, "kind": "detection"}\n')
    before = time.time()
    got = wait_until(lambda: len(router.targets()) == 4 and router.targets(), 20.0,
                     "four detections on the key")
    assert got["t01"]["time_unix_s"] == 1718000000.5  # the sensor's own time is kept
    assert (got["t02"]["x_m"], got["t02"]["y_m"]) == (-3.0, 4.0)
    assert got["t04"]["time_unix_s"] <= before + 1  # stamped on arrival when it has none
    log = _stderr(tmp_path)
    bad = [line for line in log.splitlines() if "ignored" in line]
    assert len(bad) == 3, log
    assert "stdin line 2: ignored (invalid: target_id: String should match pattern" in bad[0]
    assert "udp from 127.0.0.1:" in bad[1] and "line 2: ignored (malformed: not JSON" in bad[1]
    assert "tcp from 127.0.0.1:" in bad[2] and "want a JSON object, got list" in bad[2]
    # it repeats what it saw (an agent that subscribes later still hears it)
    n = len(router.seen)
    wait_until(lambda: len(router.seen) >= n + 4, 5.0, "the repeats")
    proc.stdin.close()  # stdin ends; the sockets keep it running
    time.sleep(0.3)
    assert proc.poll() is None
    os.killpg(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=20) == 0


def test_stdin_alone_ends_with_its_input(payload, router):
    proc, _ = payload("--input", "-")
    assert proc.stdin is not None
    proc.stdin.write(b'{"target_id": "t09", "x_m": 0, "y_m": 0}\n')
    proc.stdin.close()
    assert proc.wait(timeout=20) == 0
    wait_until(lambda: "t09" in router.targets(), 5.0, "t09")


@pytest.mark.parametrize("args, says", [
    ([], "nothing to bridge: give --input and/or --rehearse"),
    (["--input", "udp:nowhere"], "--input udp:nowhere: want '-', udp:HOST:PORT or tcp:HOST:PORT"),
    (["--rehearse", "udpout:127.0.0.1:9", "--mission-file", "MISSIONLESS"],
     "has no [[targets]] (id, x_m, y_m) to rehearse with"),
])
def test_bad_settings_are_one_line_and_exit_2(args, says, tmp_path):
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({k: v for k, v in MISSION.items() if k != "targets"}))
    full = tmp_path / "mission.json"
    full.write_text(json.dumps(MISSION))
    args = [str(bare) if a == "MISSIONLESS" else a for a in args]
    r = subprocess.run([sys.executable, "-m", "robot_agent.payload_cli", "--robot-id", "usv1",
                        "--mission-file", str(full), "--connect", "tcp/127.0.0.1:9", *args],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert says in lines[0]


def test_rehearsal_detects_the_missions_targets_along_the_vehicles_track(
        payload, router, vehicles, adapters, tmp_path):
    vehicle = vehicles()
    relay = UdpRouter(vehicle.port)
    try:
        mission = load_mission(MISSION)
        adapter = adapters(adapter_config(f"udpout:127.0.0.1:{relay.port}"), mission)
        adapter.start()
        assert adapter.take_control().commandable
        proc, sources = payload("--rehearse", f"udpout:127.0.0.1:{relay.port}",
                                "--sensor-range-m", "10")
        assert sources == [f"rehearsal-on-udpout:127.0.0.1:{relay.port}"]
        time.sleep(1.0)  # the vehicle sits at the origin: nothing within 10 m yet
        assert router.targets() == {}
        adapter.goto(Waypoint(x_m=60.0, y_m=0.0, depth_m=0.0, accept_radius_m=2.5))
        wait_until(lambda: (fix := adapter.position()) and fix.x_m > 55.0, 30.0,
                   "the vehicle past the near target")
        got = wait_until(lambda: router.targets(), 5.0, "a detection")
        assert set(got) == {"near"}
        assert (got["near"]["x_m"], got["near"]["y_m"]) == (30.0, 6.0)
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        relay.close()
