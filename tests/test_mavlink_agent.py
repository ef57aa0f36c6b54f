"""The robot agent over the MAVLink adapter: its start-up (the stop event), the supervision of
motion (re-command, then hold and alert) and the alerts of a vehicle failsafe, against the
vehicle simulator."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh
from helpers_mavlink import adapter_config, adapters, free_udp_port, mission, vehicles, wait_until
from mcap.reader import make_reader
from shapely.geometry import box

from adapters.base import StartCancelled, Startup, Waypoint
from robot_agent.agent import Agent
from robot_agent.config import AgentConfig
from robot_agent.link import Link, RealTimeClock
from robot_agent.supervision import Leg, LegSlack

__all__ = ["adapters", "vehicles"]  # fixtures

AOI = box(-75, -75, 75, 75)


def test_leg_passes_a_vehicle_on_its_way():
    leg = Leg((30.0, 0.0), 2.5, 1.5, AOI, LegSlack(window_s=10, grace_s=5))
    for t in range(0, 20):
        assert leg.check(float(t), 1.5 * t, 0.0) is None


def test_leg_names_no_progress():
    leg = Leg((30.0, 0.0), 2.5, 1.5, AOI, LegSlack(window_s=10, grace_s=100))
    assert leg.check(0.0, 0.0, 0.0) is None
    assert leg.check(5.0, 0.5, 0.0) is None
    why = leg.check(10.0, 1.0, 0.0)
    assert why is not None and why.startswith("no progress to the waypoint (30.0, 0.0): 30.0 m ->"
                                              " 29.0 m in 10 s, want at least 3.0 m closer")


def test_leg_names_a_missed_deadline_and_leaving_the_aoi():
    leg = Leg((30.0, 0.0), 2.5, 1.5, AOI, LegSlack(window_s=10, grace_s=5))
    assert leg.check(0.0, 0.0, 0.0) is None
    why = leg.check(46.0, 20.0, 0.0)  # deadline 2 * 30 / 1.5 + 5 = 45 s
    assert why is not None and why.startswith("not at the waypoint (30.0, 0.0) after 46 s")
    leg.restart(50.0, 20.0, 0.0)  # commanded again
    assert leg.check(51.0, 90.0, 0.0) is None  # a re-command gets one window to come back
    why = leg.check(60.0, 90.0, 0.0)  # beyond the AOI and its 5 m of slack
    assert why is not None and why.startswith("outside the AOI at (90.0, 0.0) m")
    edge = Leg((74.0, 0.0), 2.5, 1.5, AOI, LegSlack(window_s=10, grace_s=5))
    edge.restart(0.0, 64.0, 0.0)
    assert edge.check(10.0, 78.0, 0.0) is None  # within the slack: overshoot at an edge cell


@pytest.fixture
def zenoh_session():
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([]))
    with zenoh.open(conf) as s:
        yield s


class RunningAgent:
    """An agent on its own thread, stopped and joined by :meth:`stop`."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.stop_event = threading.Event()
        self.failure: list[BaseException] = []
        self.thread = threading.Thread(target=self._run)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.agent.run(self.stop_event)
        except BaseException as exc:  # handed to the test thread
            self.failure.append(exc)

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(timeout=15)
        assert not self.thread.is_alive()


@pytest.fixture
def agents(tmp_path, zenoh_session):
    """``make(adapter, **config) -> RunningAgent``, all stopped at teardown."""
    running: list[RunningAgent] = []
    recorders = []

    def make(adapter, **config) -> RunningAgent:
        doc = mission()
        (tmp_path / "mission.json").write_text(json.dumps(doc.model_dump(mode="json")))
        cfg = AgentConfig.model_validate({
            "robot_id": "r1", "mission_file": tmp_path / "mission.json",
            "connect": ["tcp/127.0.0.1:9"], "state_dir": tmp_path / "r1",
            "record": tmp_path / "r1.mcap", "exchange_timeout_s": 0.3,
            "max_fix_age_s": 40.0} | config)  # the vehicle's seconds: 2 s at FAST_SIM
        recorder = cfg.open_recorder(doc.mission)
        recorders.append(recorder)
        link = Link(zenoh_session, doc.mission, "r1")
        stop = threading.Event()
        agent = Agent(cfg, doc, adapter, link, RealTimeClock(link, 0.02, stop), recorder,
                      stop=stop)
        run = RunningAgent(agent)
        run.stop_event = stop
        running.append(run)
        return run

    yield make
    for run in running:
        run.stop()
    for recorder in recorders:
        recorder.close()


def test_start_honours_the_stop_event(adapters):
    adapter = adapters(adapter_config("udpout:127.0.0.1:9", connect_timeout_s=30.0))
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(StartCancelled, match="stopped while waiting for the HEARTBEAT"):
        adapter.start(Startup(stop=stop))
    assert time.monotonic() - t0 < 3.0


def test_supervision_recommands_then_holds_and_alerts(vehicles, adapters, agents, caplog,
                                                      tmp_path):
    """In the vehicle's seconds (a window of 20 s is 1 s of wall time at FAST_SIM's speed-up);
    a re-command gets a window's time before the hold, also outside the AOI."""
    vehicle = vehicles("--param", "FENCE_ACTION=0")  # a breach only reported: the agent acts
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    run = agents(adapter, supervision={"window_s": 20.0, "grace_s": 40.0})
    wait_until(lambda: run.agent.step >= 1 or run.failure, 20.0, "a first step")
    vehicle.control("drift -10 0")  # a wind no boat can make way against: it leaves the AOI
    wait_until(lambda: run.agent.alerts or run.failure, 30.0, "an alert")
    assert not run.failure, run.failure
    [again] = [r for r in caplog.records if "commanding the waypoint again" in r.getMessage()]
    [held] = [r for r in caplog.records if "ALERT (off_course): " in r.getMessage()]
    assert held.created - again.created >= 0.9  # a window (1 s of wall time), not one poll
    [alert] = run.agent.alerts
    assert alert.kind == "off_course"
    assert "holding the vehicle until an operator hands it back" in alert.reason
    assert any(word in alert.reason
               for word in ("outside the AOI", "no progress", "not at the waypoint"))
    wait_until(lambda: adapter.status().reason.startswith("not in GUIDED: HOLD"), 10.0, "HOLD")
    run.stop()
    run.agent.recorder.close()
    with open(tmp_path / "r1.mcap", "rb") as f:
        alerts = [json.loads(m.data) for _s, c, m in make_reader(f).iter_messages()
                  if c.topic == "/robot/r1/alert"]
    assert [(a["kind"], a["reason"]) for a in alerts] == [("off_course", alert.reason)]


def test_an_agent_whose_radius_is_below_wp_radius_does_not_start(vehicles, adapters, agents):
    vehicle = vehicles("--param", "WP_RADIUS=5")
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    run = agents(adapter, accept_radius_m=2.0)
    run.thread.join(timeout=20)
    [error] = run.failure
    assert "has WP_RADIUS = 5 m, more than the agent's accept radius 2 m" in str(error)


def test_detections_from_the_payload_process(vehicles, adapters, zenoh_session):
    """The simulator's payload process publishes on keys.robot_detections over a Zenoh router
    (here: a peer listening on a free port); the adapter reports each target once."""
    port = free_udp_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    with zenoh.open(conf) as router:
        vehicle = vehicles("--zenoh-connect", f"tcp/127.0.0.1:{port}", "--mission", "lake",
                           "--robot-id", "r1", "--target", "t1:5:0", "--target", "t2:60:60",
                           "--sensor-range-m", "10")
        adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"),
                           robot_id="r1", zenoh_session=router)
        adapter.start()
        adapter.take_control()
        [found] = wait_until(adapter.detections, 10.0, "a detection")
        assert (found.target_id, found.x_m, found.y_m) == ("t1", 5.0, 0.0)
        adapter.goto(Waypoint(x_m=60.0, y_m=55.0, depth_m=0.0, accept_radius_m=2.5))
        [second] = wait_until(adapter.detections, 10.0, "the second target")
        assert second.target_id == "t2"
        assert adapter.detections() == []  # repeats are not reported again


def test_a_leg_ended_by_the_vehicles_fence_rtl_is_an_alert(vehicles, adapters, agents, tmp_path):
    """Rover's breach says nothing but FENCE_STATUS: the leg it ends is an alert all the same,
    in the agent's alerts and its recording, of its own kind."""
    vehicle = vehicles()  # FENCE_ACTION 1: RTL
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}"))
    run = agents(adapter, supervision={"enabled": False})
    wait_until(lambda: run.agent.step >= 1 or run.failure, 20.0, "a first step")
    vehicle.control("drift 10 0")  # pushed east out of the fence
    wait_until(lambda: run.agent.alerts or run.failure, 20.0, "an alert")
    assert not run.failure, run.failure
    [alert] = run.agent.alerts
    assert alert.kind == "vehicle_failsafe"
    assert "not in GUIDED: RTL (a failsafe: fence breach" in alert.reason
    assert run.agent.waiting_for == "an operator to hand the vehicle back after its failsafe"
    run.stop()
    run.agent.recorder.close()
    with open(tmp_path / "r1.mcap", "rb") as f:
        kinds = [json.loads(m.data)["kind"] for _s, c, m in make_reader(f).iter_messages()
                 if c.topic == "/robot/r1/alert"]
    assert kinds == ["vehicle_failsafe"]
