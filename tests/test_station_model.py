"""The station's pure core (station.model.Picture): health rules, positions, targets, map;
and the swarm-station command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from protocol.config import load_mission
from protocol.messages import StatusReply, TargetEntry
from protocol.records import (
    AlertKind,
    AlertRecord,
    HoldKind,
    NodeTelemetry,
    RobotSeen,
    RobotTelemetry,
    StationStatus,
)
from runtime.recording import json_schema
from sim.mission_scenario import Scenario
from station.__main__ import main as station_main
from station.model import LOG_TOPIC, MAP_VERSION_TOPIC, STATUS_TOPIC, HealthRules, Picture

T0 = 1_800_000_000.0


def _mission(georeferenced: bool = False):
    doc = Scenario(mission="m", width_cells=10, height_cells=10, nodes=4).mission_document()
    if georeferenced:
        doc["origin"] = {"lat_deg": 41.9, "lon_deg": 123.6}
    return load_mission(doc)


def _by_topic(out) -> dict[str, Any]:
    return dict(out)


def _logs(out) -> list[str]:
    return [m.message for t, m in out if t == LOG_TOPIC]


def _row(picture: Picture, ident: str, now: float):
    (status,) = [m for t, m in picture.tick(now) if t == STATUS_TOPIC]
    assert isinstance(status, StationStatus)
    return {r.id: r for r in status.rows}[ident]


def _telemetry(**kw) -> RobotTelemetry:
    return RobotTelemetry(**{"robot_id": "r01", "time_unix_s": T0, **kw})


def test_a_node_is_down_when_its_token_goes_and_up_when_it_returns() -> None:
    p = Picture(_mission())
    assert _row(p, "n01", T0).status == "unknown"  # never seen: not "down"
    assert _logs(p.node_alive("n01", True, T0)) == []
    assert _row(p, "n01", T0 + 1).status == "ok"
    assert _logs(p.node_alive("n01", False, T0 + 2)) == ["node n01: down"]
    assert _row(p, "n01", T0 + 2).status == "down"
    assert _logs(p.node_alive("n01", True, T0 + 3)) == ["node n01: up, map version 0"]


def test_a_node_behind_the_others_for_long_is_lagging_and_a_silent_one_says_so() -> None:
    p = Picture(_mission(), HealthRules(lag_grace_s=5.0, node_silent_s=3.0))
    for n in ("n01", "n02"):
        p.node_alive(n, True, T0)
    p.node_telemetry(NodeTelemetry(node_id="n01", time_unix_s=T0, map_version=10), T0)
    p.node_telemetry(NodeTelemetry(node_id="n02", time_unix_s=T0, map_version=4), T0)
    assert _row(p, "n02", T0 + 1).lag == 6 and _row(p, "n02", T0 + 1).status == "ok"
    p.node_telemetry(NodeTelemetry(node_id="n01", time_unix_s=T0, map_version=10), T0 + 6)
    p.node_telemetry(NodeTelemetry(node_id="n02", time_unix_s=T0, map_version=4), T0 + 6)
    row = _row(p, "n02", T0 + 7)
    assert row.status == "warn" and row.problems.startswith("lagging 6 deltas")
    assert "silent" in _row(p, "n01", T0 + 10).problems


def test_robot_overdue_by_steps_when_live_and_by_its_pace_when_heard_only_at_nodes() -> None:
    p = Picture(_mission())
    p.robot_telemetry(_telemetry(step=10, t_back=20.0, last_ok_step=10), T0)
    p.robot_telemetry(_telemetry(step=50, t_back=20.0, last_ok_step=10, time_unix_s=T0 + 4),
                      T0 + 4)
    assert _row(p, "r01", T0 + 4).status == "ok"  # 40 steps = 2 x t_back: not past it
    p.robot_telemetry(_telemetry(step=51, t_back=20.0, last_ok_step=10, time_unix_s=T0 + 5),
                      T0 + 5)
    assert any("overdue: 41 steps" in line for line in _logs(p.tick(T0 + 5)))
    # Not heard for long (an AUV away from the nodes): 0.1 s per step, so 2 x 20 steps = 4 s
    # after its last ok exchange.
    q = Picture(_mission())
    q.robot_telemetry(_telemetry(step=0, t_back=20.0, last_ok_unix_s=T0), T0)
    q.robot_telemetry(_telemetry(step=10, t_back=20.0, last_ok_unix_s=T0, time_unix_s=T0 + 1),
                      T0 + 1)
    assert _row(q, "r01", T0 + 4.5).status == "ok"
    assert "overdue: no exchange for 10 s" in _row(q, "r01", T0 + 10).problems


def test_robot_refusals_stale_fix_and_vehicle_alerts() -> None:
    p = Picture(_mission())
    breach = AlertRecord(robot_id="r01", step=3, kind=AlertKind.VEHICLE_FAILSAFE,
                         reason="the vehicle's failsafe took it over (not in GUIDED: RTL)")
    out = p.robot_telemetry(_telemetry(refusals_in_row=3, last_exchange_outcome="refused",
                                       last_exchange_reason="outside the gate",
                                       fix_age_s=9.0, holding="stale fix (9.0 s old)",
                                       hold=HoldKind.STALE_FIX, alerts=[breach],
                                       recording_ok=False, recording_dropped=12), T0)
    assert _logs(out) == ["robot r01: ALERT (vehicle_failsafe): the vehicle's failsafe took it "
                          "over (not in GUIDED: RTL)"]
    problems = _row(p, "r01", T0).problems
    assert "3 exchanges refused in a row (outside the gate)" in problems
    assert "stale fix" in problems
    assert "recording failing (12 records dropped)" in problems
    out = p.robot_telemetry(_telemetry(time_unix_s=T0 + 1), T0 + 1)
    assert _logs(p.tick(T0 + 1)) == ["robot r01: ok again"]
    p.robot_telemetry(_telemetry(time_unix_s=T0 + 2, hold=HoldKind.FAILSAFE,
                                 holding="vehicle not commandable: not in GUIDED: RTL",
                                 waiting_for=HoldKind.FAILSAFE.waits_for), T0 + 2)
    assert _logs(p.tick(T0 + 2)) == [
        "robot r01: failsafe hold: vehicle not commandable: not in GUIDED: RTL; waiting for an "
        "operator to hand the vehicle back after its failsafe"]


def test_positions_live_or_last_seen_at_a_node_as_fix_and_location_fix() -> None:
    p = Picture(_mission(georeferenced=True))
    out = _by_topic(p.robot_telemetry(_telemetry(x_m=10.0, y_m=20.0), T0))
    assert out["/robot/r01/fix"].x_m == 10.0 and out["/robot/r01/fix"].source == "live"
    fix = out["/robot/r01/location"]
    assert fix.latitude == pytest.approx(41.9, abs=0.01)
    jsonschema.validate(json.loads(fix.model_dump_json()), json_schema(type(fix)))
    seen = RobotSeen(robot_id="r02", x_m=45.0, y_m=45.0, unix_s=T0 + 2, outcome="ok")
    out = _by_topic(p.node_telemetry(NodeTelemetry(node_id="n01", time_unix_s=T0 + 2,
                                              last_seen=[seen]), T0 + 2))
    assert out["/robot/r02/fix"].source == "seen at n01"
    row = _row(p, "r02", T0 + 12)
    assert row.seen == "at n01 10 s ago" and (row.x_m, row.y_m) == (45.0, 45.0)


def test_targets_appear_once_with_their_reporters_and_news_only() -> None:
    p = Picture(_mission())
    t = TargetEntry(target_id="t1", x_m=5.0, y_m=6.0, reported_by=["r02"], first_step=40)
    reply = StatusReply(node_id="n02", mission="m", map_version=3, targets=[t])
    out = p.node_status(reply, T0)
    assert _by_topic(out)["/node/n02/target"].reported_by == ["r02"]
    assert _logs(out) == ["target t1 found at (5, 6) m by r02 (first at step 40), in n02's "
                          "registry"]
    assert _logs(p.node_status(reply, T0 + 1)) == []
    more = t.model_copy(update={"reported_by": ["r01", "r02"]})
    out = p.node_status(reply.model_copy(update={"targets": [more]}), T0 + 2)
    assert _logs(out) == ["target t1 also reported by r01"]


def test_network_map_coverage_only_for_a_newer_version() -> None:
    mission = _mission()
    p = Picture(mission)
    values = mission.grid.initial_map()
    values[1:6, 1:3] = 1.0
    version = _by_topic(p.node_map("n01", 5, values, T0))[MAP_VERSION_TOPIC]
    assert version.coverage == pytest.approx(10 / 100) and version.version == 5
    assert p.node_map("n02", 5, values, T0 + 1) == []  # the same version: nothing new
    assert _by_topic(p.node_map("n02", 6, np.where(values == 0, 1.0, values), T0 + 2))[
        MAP_VERSION_TOPIC].coverage == 1.0


@pytest.mark.parametrize("args, message", [
    (["--port", "x"], "argument --port: invalid int value: 'x'"),
    (["--mission-file", "/nonexistent.toml", "--connect", "tcp/127.0.0.1:7447"],
     "/nonexistent.toml: cannot read"),
    (["--connect", "tcp/127.0.0.1:7447"], "mission_file"),
    (["--mission-file", "MISSION", "--connect", "tcp/127.0.0.1:7447", "--port", "70000"],
     "port"),
])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path: Path, args: list[str], message: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    mission = tmp_path / "mission.json"
    mission.write_text(json.dumps(Scenario().mission_document()))
    args = [str(mission) if a == "MISSION" else a for a in args]
    try:
        code: object = station_main(args)
    except SystemExit as exc:  # argparse
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm-station: "), err
    assert message in lines[0]
