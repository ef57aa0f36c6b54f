"""Robot and node telemetry publishers (recorder sinks): rate-limited, congestion control DROP,
an AUV only right after an exchange; what they publish is what the station reads."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Literal

import pytest
import zenoh

from node_server.telemetry import NodeTelemetryPublisher
from protocol import keys
from protocol.records import (
    AlertKind,
    AlertRecord,
    ExchangeRecord,
    FixRecord,
    HoldKind,
    MapVersionRecord,
    NodeTelemetry,
    RobotTelemetry,
    StateRecord,
)
from robot_agent.telemetry import RobotTelemetryPublisher, declare_telemetry
from runtime.recording import Recorder
from runtime.settings import zenoh_config
from sim.mission_procs import endpoint, free_port


@pytest.fixture
def session():
    conf = zenoh_config("peer", [endpoint(free_port())], [])
    with zenoh.open(conf) as s:
        yield s


class _Heard:
    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.samples: list[tuple[float, bytes]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.samples.append((time.monotonic(), sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait(self, n: int, timeout_s: float = 10.0) -> list[bytes]:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while len(self.samples) < n and time.monotonic() < deadline:
                self.cond.wait(deadline - time.monotonic())
            return [p for _, p in self.samples]


def _fix(x: float) -> FixRecord:
    return FixRecord(robot_id="r01", x_m=x, y_m=2.0, depth_m=0.0, accuracy_m=1.0, age_s=0.1,
                     source="sim", trusted=True)


def _exchange(outcome: Literal["ok", "refused"]) -> ExchangeRecord:
    return ExchangeRecord(side="robot", robot_id="r01", node_id="n01", exchange_id="e",
                          outcome=outcome, reason="outside the gate" if outcome != "ok" else "",
                          request={"fix": {"x_m": 1.0, "y_m": 2.0}}, reply=None, bytes_up=1,
                          bytes_down=1)


def test_robot_telemetry_is_rate_limited_and_says_the_latest(session, tmp_path: Path) -> None:
    heard = _Heard(session, keys.robot_telemetry("m", "r01"))
    pub = RobotTelemetryPublisher(declare_telemetry(session, "m", "r01"), "r01", period_s=0.5)
    assert pub._pub.congestion_control == zenoh.CongestionControl.DROP
    with Recorder(tmp_path / "r.mcap") as rec:
        rec.add_sink(pub)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.6:  # a busy robot: hundreds of records a second
            rec.record("/robot/r01/fix", _fix(time.monotonic() - t0))
            time.sleep(0.002)
        rec.record("/robot/r01/exchange", _exchange("refused"))
        rec.record("/robot/r01/state", StateRecord(robot_id="r01", step=7, state_from="search",
                                                   state_to="search",
                                                   reason="holding: stale fix (9.0 s old)",
                                                   hold=HoldKind.STALE_FIX))
        payloads = heard.wait(5, timeout_s=5.0)
    assert 3 <= len(payloads) <= 6, len(payloads)  # 0.5 s period over ~2 s, not one per record
    # when each was made, by the publisher (when each arrived shifts with the machine's load)
    times = [RobotTelemetry.model_validate_json(p).time_unix_s for p in payloads]
    assert min(b - a for a, b in zip(times, times[1:], strict=False)) >= 0.45
    last = RobotTelemetry.model_validate_json(payloads[-1])
    assert last.refusals_in_row == 1 and last.last_exchange_outcome == "refused"
    assert last.holding == "stale fix (9.0 s old)" and last.step == 7
    assert last.hold is HoldKind.STALE_FIX and last.waiting_for == ""
    assert pub.sent == len(payloads) and pub.sent_bytes == sum(len(p) for p in payloads)



def test_a_robot_says_where_it_is_again_once_the_station_listens(session, tmp_path) -> None:
    """Its first telemetry went to no one (the station subscribes when it sees the robot's
    token); a robot that then waits (a stepped clock) says it again within a period or two
    of a subscriber appearing, not at its heartbeat, 10 periods later."""
    pub = RobotTelemetryPublisher(declare_telemetry(session, "m", "r01"), "r01", period_s=0.1)
    with Recorder(tmp_path / "r.mcap") as rec:
        rec.add_sink(pub)
        rec.record("/robot/r01/fix", _fix(7.0))
        rec.flush()  # the first put is out, to no one
        heard = _Heard(session, keys.robot_telemetry("m", "r01"))
        payloads = heard.wait(1, timeout_s=0.6)
    assert payloads, "not said again within 0.6 s of a subscriber appearing"
    assert RobotTelemetry.model_validate_json(payloads[0]).x_m == 7.0

def test_an_auv_publishes_only_after_an_exchange(session, tmp_path: Path) -> None:
    heard = _Heard(session, keys.robot_telemetry("m", "r01"))
    pub = RobotTelemetryPublisher(declare_telemetry(session, "m", "r01"), "r01", period_s=0.05,
                                  at_node_only=True)
    with Recorder(tmp_path / "r.mcap") as rec:
        rec.add_sink(pub)
        for k in range(50):
            rec.record("/robot/r01/fix", _fix(k))
        rec.flush()
        assert heard.wait(1, timeout_s=0.5) == []  # away from the nodes: nothing
        rec.record("/robot/r01/exchange", _exchange("ok"))
        (payload,) = heard.wait(1)
    msg = RobotTelemetry.model_validate_json(payload)
    assert msg.x_m == 49 and msg.last_exchange_outcome == "ok" and msg.last_ok_unix_s


def test_alerts_and_holds_reach_the_station_by_their_kinds(session, tmp_path: Path) -> None:
    """The alert records themselves, every kind (none found by words in a hold's text), and
    whom a hold waits for."""
    heard = _Heard(session, keys.robot_telemetry("m", "r01"))
    pub = RobotTelemetryPublisher(declare_telemetry(session, "m", "r01"), "r01", period_s=0.1)
    alerts = [AlertRecord(robot_id="r01", step=4, kind=kind, reason=f"reason {kind}")
              for kind in AlertKind]
    with Recorder(tmp_path / "r.mcap") as rec:
        rec.add_sink(pub)
        rec.record("/robot/r01/state", StateRecord(
            robot_id="r01", step=4, state_from="search", state_to="search",
            reason="holding: vehicle not commandable: disarmed", hold=HoldKind.DISARMED))
        for alert in alerts:
            rec.record("/robot/r01/alert", alert)
        rec.flush()
        deadline = time.monotonic() + 5.0
        got: list[RobotTelemetry] = []
        while time.monotonic() < deadline and sum(len(m.alerts) for m in got) < len(alerts):
            got = [RobotTelemetry.model_validate_json(p) for p in heard.wait(len(got) + 1, 1.0)]
    assert [a for m in got for a in m.alerts] == alerts
    assert got[-1].hold is HoldKind.DISARMED
    assert got[-1].waiting_for == "an operator to arm the vehicle"


def test_node_telemetry_heartbeat_with_versions_and_last_seen_robots(session, tmp_path) -> None:
    heard = _Heard(session, keys.node_telemetry("m", "n01"))
    pub = NodeTelemetryPublisher("m", "n01", period_s=0.2)
    pub.bind(session)
    with Recorder(tmp_path / "n.mcap") as rec:
        rec.add_sink(pub)
        rec.record("/node/n01/exchange", _exchange("ok").model_copy(update={"side": "node"}))
        rec.record("/node/n01/map_version", MapVersionRecord(
            node_id="n01", version=3, deltas_applied=3, robots_seen=["r01"], targets=1))
        payloads = heard.wait(3)
    msg = NodeTelemetry.model_validate_json(payloads[-1])
    assert msg.map_version == 3 and msg.exchanges == 1 and msg.targets == 1
    assert [(s.robot_id, s.x_m, s.y_m) for s in msg.last_seen] == [("r01", 1.0, 2.0)]
