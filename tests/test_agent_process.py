"""The robot-agent process driving the MAVLink vehicle simulator: what it tells systemd (READY=1
once up, STATUS= with what it waits for), what its journal says at the default level, the
start it refuses (the vehicle left as it was found), and stages that cannot die unseen."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from helpers_mavlink import REPO, mission, vehicles
from helpers_procs import dies_with_us

from runtime.lifecycle import EXIT_STAGE_DIED
from runtime.settings import zenoh_config
from sim.mission_procs import endpoint, free_port

__all__ = ["vehicles"]  # fixtures

WATCHDOG_S = 10.0
"""The watchdog period the agents are given (WATCHDOG_USEC): a dead stage ends the process
within it (1.3-5 s measured at load average 65-90 on two cores)."""


@pytest.fixture
def router():
    """A Zenoh peer listening where the agent looks for its nodes' routers."""
    where = endpoint(free_port())
    with zenoh.open(zenoh_config("peer", [where], [])) as session:
        yield where, session


class Notify:
    """A NOTIFY_SOCKET as systemd listens on it."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.heard: list[str] = []

    def until(self, predicate, timeout_s: float = 60.0) -> str:
        """Read messages until one satisfies ``predicate``; return it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                message = self.sock.recv(4096).decode()
            except TimeoutError:
                break
            self.heard.append(message)
            if predicate(message):
                return message
        raise AssertionError(f"no such notification in {timeout_s:.0f} s; heard {self.heard}")

    def close(self) -> None:
        self.sock.close()


def _toml(value) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    return json.dumps(value)


def agent_config(tmp_path: Path, router_at: str, vehicle_port: int, mission_doc=None,
                 kill_stage: str | None = None, **mavlink) -> Path:
    doc = mission_doc or mission()
    (tmp_path / "mission.json").write_text(json.dumps(doc.model_dump(mode="json")))
    settings = {"connection": f"udpout:127.0.0.1:{vehicle_port}", "allow_arming": True,
                "connect_timeout_s": 20.0, "gcs_heartbeat_hz": 20.0, "vehicle_speedup": 20.0,
                "heartbeat_timeout_s": 2.0, "command_timeout_s": 1.0, "ekf_timeout_s": 30.0,
                "rates_hz": {"GLOBAL_POSITION_INT": 10.0, "EKF_STATUS_REPORT": 5.0,
                             "POSITION_TARGET_GLOBAL_INT": 5.0, "FENCE_STATUS": 5.0}} | mavlink
    toml = tmp_path / "agent.toml"
    toml.write_text(
        f'robot_id = "r1"\nmission_file = "{tmp_path / "mission.json"}"\n'
        f'connect = ["{router_at}"]\nstate_dir = "{tmp_path / "r1"}"\n'
        'adapter = "mavlink"\nmax_fix_age_s = 40.0\nexchange_timeout_s = 0.5\n'
        'telemetry_period_s = 0.5\n'
        + (f'debug_kill_stage = "{kill_stage}"\n' if kill_stage else "") + '[mavlink]\n'
        + "".join(f"{k} = {_toml(v)}\n" for k, v in settings.items()))
    return toml


def start_agent(toml: Path, tmp_path: Path, notify: Notify | None = None,
                verbose: bool = False) -> subprocess.Popen:
    env = os.environ | {"PYTHONUNBUFFERED": "1", "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    env.pop("WATCHDOG_PID", None)
    if notify is not None:
        env["NOTIFY_SOCKET"] = notify.path
    command = [sys.executable, "-m", "robot_agent", "--config", str(toml)]
    if verbose:
        command.append("-v")
    return subprocess.Popen(command, cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL,
                            stderr=open(tmp_path / "agent.err", "w"),  # noqa: SIM115
                            start_new_session=True, preexec_fn=dies_with_us())


def stopped(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise


def test_ready_while_it_waits_for_the_operators_arm(vehicles, router, tmp_path):
    """READY=1 once up, though the vehicle waits for an operator; STATUS= says for whom and
    changes once the operator armed; a slow EKF extends the start timeout meanwhile. The
    journal at the default level shows the start's milestones."""
    vehicle = vehicles()
    vehicle.control("ekf lost")  # a cold vehicle: no position until "ekf ok"
    notify = Notify(tmp_path / "notify.sock")
    proc = start_agent(agent_config(tmp_path, router[0], vehicle.port, allow_arming=False),
                       tmp_path, notify)
    try:
        notify.until(lambda m: m.startswith("EXTEND_TIMEOUT_USEC=") and "waiting for the EKF"
                     in m)
        vehicle.control("ekf ok")
        ready = notify.until(lambda m: m.startswith("READY=1"))
        assert "STATUS=robot r1 waiting for an operator to arm the vehicle" in ready
        notify.until(lambda m: m == "WATCHDOG=1")  # waiting is healthy
        vehicle.control("arm")  # the operator
        notify.until(lambda m: m == "STATUS=robot r1 monitoring")
        assert stopped(proc) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        notify.close()
    journal = (tmp_path / "agent.err").read_text()
    for milestone in ("vehicle 1 found on", "vehicle 1 parameters: WP_RADIUS 2",
                      "waiting for the EKF of vehicle 1", "EKF of vehicle 1 has an absolute",
                      "verified by read-back, enabled", "took control from MANUAL",
                      "is disarmed and allow_arming is off: waiting for an operator to arm it",
                      "holding (disarmed)", "robot r1 monitoring"):
        assert milestone in journal, milestone
    assert "discarded" not in journal and " DEBUG " not in journal


def _l_shaped():
    """The lake mission with its north-east quarter cut off: grid cells outside the AOI."""
    return mission(aoi=[(-75, -75), (75, -75), (75, 0), (0, 0), (0, 75), (-75, 75)],
                   nodes=[{"id": "n1", "x_m": -30.0, "y_m": -30.0}])


@pytest.mark.parametrize(("where", "sim_args", "doc", "error"), [
    ((200.0, 0.0), (), None, "start position (200.0, 0.0) m is outside the grid of the AOI"),
    ((45.0, 45.0), (), _l_shaped, "start position (45.0, 45.0) m is outside the area of interest"),
    ((0.0, 0.0), ("--prearm-failure", "Battery below minimum"), None,
     "vehicle refused arming: MAV_RESULT_FAILED (vehicle says: PreArm: Battery below minimum)"),
], ids=["outside-the-grid", "outside-the-aoi", "refused-arming"])
def test_a_refused_start_leaves_the_vehicle_as_found(vehicles, router, tmp_path, where,
                                                     sim_args, doc, error):
    doc = doc() if doc else mission()
    lon, lat = doc.frame.to_wgs84(*where)
    vehicle = vehicles("--lat", repr(lat), "--lon", repr(lon), *sim_args)
    proc = start_agent(agent_config(tmp_path, router[0], vehicle.port, doc), tmp_path)
    assert proc.wait(timeout=60) == 2
    last = (tmp_path / "agent.err").read_text().strip().splitlines()[-1]
    assert last.startswith("robot-agent: ") and error in last, last
    vehicle.stop()
    simulated = (tmp_path / "vehicle0.log").read_text()
    assert "-> GUIDED" not in simulated  # the mode it was found in: MANUAL
    assert "armed\n" not in simulated.replace("disarmed\n", "")


@pytest.mark.parametrize("stage", ["agent", "mavlink reader", "sink-telemetry", "sink-mcap"])
def test_a_stage_that_dies_ends_the_process_within_the_watchdog_period(vehicles, router,
                                                                       tmp_path, stage):
    """Each stage of the agent killed in turn (``debug_kill_stage``: the mission loop, the
    MAVLink reader, the recorder's writers) once it is up and supervised: it feeds the
    watchdog no more, says which stage died and exits 70 within the watchdog period."""
    vehicle = vehicles()
    notify = Notify(tmp_path / "notify.sock")
    proc = start_agent(agent_config(tmp_path, router[0], vehicle.port, kill_stage=stage),
                       tmp_path, notify)
    try:
        notify.until(lambda m: "READY=1" in m.split("\n"), 90.0)
        ready_s, ready = time.monotonic(), len(notify.heard)
        notify.until(lambda m: f"stage '{stage}' died" in m)
        after = notify.heard[ready:]
        code = proc.wait(timeout=max(0.0, WATCHDOG_S - (time.monotonic() - ready_s)))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        notify.close()
    journal = (tmp_path / "agent.err").read_text()
    assert code == EXIT_STAGE_DIED, journal[-2000:]
    assert f"stage {stage!r} died" in journal
    assert after.count("WATCHDOG=1") <= 1, after  # the feed the kill follows (the start fed
    # the watchdog last, so the supervision's first feed may be due only later), then no more
