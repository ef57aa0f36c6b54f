"""A robot agent restarted mid-mission carries on its step count (its ledger on disk), and
swarm-review takes a target's first detection by time, so the detection-to-registry lag of a
mission with two sessions of one robot is never negative."""

from __future__ import annotations

import json
import signal
import time
from typing import Literal

from helpers_agent import sim_agent_toml
from helpers_review import run_review
from helpers_synthetic import EPOCH_NS, mission_doc
from mcap.reader import make_reader

from protocol.records import DetectionRecord, MissionRecord, TargetRecord, topic
from robot_agent.ledger import Ledger
from runtime.recording import Recorder
from sim.mission_scenario import Scenario


def _wait_for_step(path, step: int, timeout_s: float = 60.0) -> None:
    """The agent's ledger on disk names its latest step (written at every deposit)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and Ledger("r01", path).last_step >= step:  # replaced atomically
            return
        time.sleep(0.05)
    raise AssertionError(f"the agent did not reach step {step} within {timeout_s:.0f} s")


def _deposit_steps(recording) -> list[int]:
    with open(recording, "rb") as f:
        return [json.loads(m.data)["step"] for _s, c, m in make_reader(f).iter_messages()
                if c.topic.endswith("/deposit")]


def test_a_restarted_agent_carries_on_its_steps(one_node, tmp_path):
    sc = Scenario(mission="t-restart", width_cells=8, height_cells=8, nodes=1, robots=1,
                  targets=0)
    fleet, _swarm, _node = one_node(sc)
    x, y = sc.start_xy_m()
    state = tmp_path / "r01"
    toml = sim_agent_toml(tmp_path / "agent.toml", fleet, "r01", x, y, state)
    for session, steps in enumerate((4, 9)):
        child = fleet.procs.start(f"r01-{session}", "robot_agent",
                                  ["--config", str(toml), "--max-steps", str(steps)])
        _wait_for_step(state / "ledger.json", steps)
        child.popen.send_signal(signal.SIGTERM)
        assert child.popen.wait(timeout=20) == 0
    first, second = sorted(state.glob("*_robot-r01_*.mcap"))
    assert _deposit_steps(first) == [1, 2, 3, 4]
    assert _deposit_steps(second) == [5, 6, 7, 8, 9]
    assert Ledger("r01", state / "ledger.json").last_step == 9


def test_review_of_two_sessions_of_one_robot_has_a_non_negative_lag(tmp_path):
    """A log whose second session restarted its steps at 0 (its state directory lost): the
    target's first detection is the first session's, before the node registered it."""
    doc = mission_doc(nodes=1)

    def record(kind: Literal["robot", "node"], pid: str, start_s: float, *entries) -> None:
        rec = Recorder.for_process(tmp_path, doc["mission"], kind, pid,
                                   start_unix_s=EPOCH_NS / 1e9 + start_s, fsync=False)
        rec.record(topic(kind, pid, "mission"),
                   MissionRecord(process=kind, process_id=pid, mission=doc["mission"],
                                 mission_config=doc, started_unix_s=EPOCH_NS / 1e9 + start_s),
                   log_time_ns=EPOCH_NS + int(start_s * 1e9))
        for at_s, kind_name, message in entries:
            rec.record(topic(kind, pid, kind_name), message, log_time_ns=EPOCH_NS + int(at_s * 1e9))
        rec.close()

    def seen(step: int) -> DetectionRecord:
        return DetectionRecord(robot_id="r1", target_id="t1", x_m=5.0, y_m=5.0, step=step)

    record("robot", "r1", 0.0, (10.0, "detection", seen(50)))
    record("node", "n1", 0.0, (20.0, "target", TargetRecord(
        node_id="n1", target_id="t1", x_m=5.0, y_m=5.0, reported_by=["r1"])))
    record("robot", "r1", 100.0, (280.0, "detection", seen(3)))
    proc = run_review("summary", "--json", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    (run,) = json.loads(proc.stdout)["runs"]
    (target,) = run["targets"]
    assert target["detected_s"] == 10.0 and target["detection_to_registry_s"] == 10.0
