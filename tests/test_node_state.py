"""The node's pure parts without processes: the incremental target registry agrees with the
batch merge in any arrival order, status answers whatever the map holds, admission refuses
before it decodes, and the limits come from the mission file."""

from __future__ import annotations

import math
import random

import pytest

from node_server.admission import Admission, AdmittedExchange, AdmittedReplica, Refusal
from node_server.registry import TargetRegistry
from node_server.state import NodeState
from node_server.store import Store
from protocol.config import ConfigError, load_mission
from protocol.messages import Code, Replica, Sighting, StatusRequest, WireDelta, WireError
from sim.mission_scenario import Scenario

NOW = 1.8e9  # the node's clock (UNIX s) in the admission checks

SC = Scenario(mission="t-state", width_cells=10, height_cells=10, nodes=1, robots=2)


def batch_registry(sightings: list[Sighting], radius_m: float) -> list[tuple]:
    """The merge as the node did it before (O(n^2), recomputed): the reference."""
    entries: list[dict] = []
    for s in sorted(sightings, key=lambda s: (s.step, s.robot_id, s.target_id)):
        for e in entries:
            if s.target_id in e["ids"] or math.hypot(e["x"] - s.x_m, e["y"] - s.y_m) <= radius_m:
                n = len(e["reports"])
                e["x"] = (e["x"] * n + s.x_m) / (n + 1)
                e["y"] = (e["y"] * n + s.y_m) / (n + 1)
                e["reports"].append(s)
                e["ids"].add(s.target_id)
                break
        else:
            entries.append({"x": s.x_m, "y": s.y_m, "reports": [s], "ids": {s.target_id}})
    return [(e["reports"][0].target_id, e["x"], e["y"], sorted({s.robot_id for s in e["reports"]}),
             min(s.step for s in e["reports"])) for e in entries]


@pytest.mark.parametrize("seed", range(5))
def test_incremental_registry_equals_the_batch_merge_in_any_order(seed):
    rng = random.Random(seed)
    sightings = [Sighting(robot_id=f"r{rng.randrange(4)}", target_id=f"t{rng.randrange(30)}",
                          x_m=rng.uniform(0, 300), y_m=rng.uniform(0, 300), step=rng.randrange(500))
                 for _ in range(300)]
    sightings = list({s.key: s for s in sightings}.values())
    reg = TargetRegistry(10.0)
    mostly_in_order = sorted(sightings, key=lambda s: s.step)
    for k in range(0, len(mostly_in_order) - 1, 7):  # some arrive late
        mostly_in_order[k], mostly_in_order[k + 1] = mostly_in_order[k + 1], mostly_in_order[k]
    for i, s in enumerate(mostly_in_order):
        reg.add(s)
        if i % 50 == 0:
            assert len(reg) == len(batch_registry(mostly_in_order[:i + 1], 10.0))
    got = [(e.target_id, e.x_m, e.y_m, e.reported_by, e.first_step) for e in reg.entries()]
    assert got == batch_registry(sightings, 10.0)


@pytest.fixture
def state(tmp_path):
    mission = load_mission(SC.mission_document())
    store = Store(tmp_path / "n01", "fp")
    try:
        yield NodeState(mission, "n01", ["r01", "r02"], store)
    finally:
        store.close()


def test_status_answers_even_when_the_map_is_not_finite(state):
    state.map.ravel()[[13, 14]] = [math.inf, 1.7e308]
    state.map.ravel()[15] = 1.7e308
    reply = state.status(StatusRequest(mission=SC.mission, include_map=True))
    assert reply.outcome == "ok" and math.isfinite(reply.map_total) and reply.nonfinite_cells >= 1


def test_admission_refuses_before_decoding_the_deltas():
    mission = load_mission(SC.mission_document())
    adm = Admission(mission, "n01", ["r01", "r02"])
    key = "pheronet/t-state/node/n01/exchange/r01"
    far = (b'{"kind": "exchange", "mission": "t-state", "robot_id": "r01", "exchange_id": "x", '
           b'"fix": {"x_m": 900, "y_m": 900, "age_s": 0}, "deltas": [' + b'"not a delta", ' * 1000
           + b'"x"]}')
    got = adm.exchange(key, far, 0.0, NOW)
    assert isinstance(got, Refusal) and got.code == Code.OUTSIDE_GATE and got.outcome == "refused"
    node = mission.nodes[0]
    stale = far.replace(b'"x_m": 900, "y_m": 900, "age_s": 0',
                        f'"x_m": {node.x_m}, "y_m": {node.y_m}, "age_s": 9.5'.encode())
    got = adm.exchange(key, stale, 1.0, NOW)  # 9.5 s old + 1 s queued > 10 s
    assert isinstance(got, Refusal) and got.code == Code.STALE_FIX and "queued" in got.reason
    ok = stale.replace(b'"age_s": 9.5', b'"age_s": 0.1').replace(
        b'"deltas": [' + b'"not a delta", ' * 1000 + b'"x"]', b'"deltas": []')
    assert isinstance(adm.exchange(key, ok, 0.0, NOW), AdmittedExchange)
    assert adm.exchange(key.replace("r01", "r02"), ok, 0.0, NOW).code == Code.IDENTITY


def test_limits_are_read_from_the_mission_file():
    doc = {**SC.mission_document(), "limits": {"max_fix_age_s": 2.0, "max_depth_m": 300.0}}
    mission = load_mission(doc)
    assert mission.limits.max_fix_age_s == 2.0 and mission.limits.max_depth_m == 300.0
    with pytest.raises(ConfigError, match="limits.max_fix_age_s"):
        load_mission({**doc, "limits": {"max_fix_age_s": -1}})
    with pytest.raises(ConfigError, match="limits.no_such_bound"):
        load_mission({**doc, "limits": {"no_such_bound": 1}})


def test_a_large_request_is_refused_on_its_head_alone():
    mission = load_mission(SC.mission_document())
    adm = Admission(mission, "n01", ["r01", "r02"])
    key = "pheronet/t-state/node/n01/exchange/r01"
    head = (b'{"kind": "exchange", "mission": "t-state", "robot_id": "r01", "exchange_id": "x", '
            b'"fix": {"x_m": 900, "y_m": 900, "age_s": 0}, "deltas": [')
    # the rest never ends (read whole, it is malformed): refused by its head, it is not read
    delta = b'{"robot_id": "r01", "seq": 1, "cells": [65], "values": [1.0]}, '
    got = adm.exchange(key, head + delta * 2000, 0.0, NOW)
    assert isinstance(got, Refusal) and got.code == Code.OUTSIDE_GATE
    # a head cut inside the fix is not trusted: the whole request is read (and is malformed)
    got = adm.exchange(key, head[:120] + b" " * 100_000, 0.0, NOW)
    assert isinstance(got, Refusal) and got.code == Code.MALFORMED


def _delta(seq: int, first: int, last: int, values: list[float]) -> WireDelta:
    return WireDelta(robot_id="r01", seq=seq, first_step=first, last_step=last,
                     cells=[13 + i for i in range(len(values))], values=values)


def test_a_delta_carries_at_most_deposit_k_per_step_of_its_range():
    doc = SC.mission_document()
    adm = Admission(load_mission({**doc, "deposit_k": 2.0}), "n01", ["r01", "r02"])
    assert len(adm.check_deltas([_delta(1, 1, 3, [4.0, 2.0])], NOW)) == 1  # 3 steps, 3 deposits
    for bad, why in [(_delta(1, 1, 2, [4.0, 2.0]), "total 6 is more than deposit_k=2 per step in "
                                                   "its 2 steps 1-2"),
                     (_delta(1, 5, 5, [4.0]), "4 at cell 13 is more than deposit_k=2 per step"),
                     (_delta(1, 1, 10**8, [2.0]), "last_step 100000000 is beyond "
                                                  "limits.max_step=10000000")]:
        with pytest.raises(WireError, match=why) as got:
            adm.check_deltas([bad], NOW)
        assert got.value.code == Code.IMPLAUSIBLE


def test_where_the_mission_states_its_clock_a_range_cannot_run_ahead_of_it():
    doc = {**SC.mission_document(), "limits": {"step_min_s": 2.0,
                                               "mission_start_unix_s": NOW - 100.0,
                                               "step_slack": 10}}
    adm = Admission(load_mission(doc), "n01", ["r01", "r02"])
    assert adm.steps_allowed(NOW)[0] == 60  # 100 s at 2 s a step, plus 10
    assert len(adm.check_deltas([_delta(1, 1, 60, [1.0])], NOW)) == 1
    with pytest.raises(WireError, match="last_step 61 is beyond the 60 steps the mission clock"):
        adm.check_deltas([_delta(1, 1, 61, [1.0])], NOW)
    assert adm.steps_allowed(NOW - 1000.0)[0] == 10  # before the start: only the slack


def test_one_robots_step_ranges_follow_its_seqs_whatever_order_they_come_in(state):
    mission = load_mission(SC.mission_document())
    adm = Admission(mission, "n01", ["r01", "r02"])

    def offer(*deltas: WireDelta) -> list[str]:
        checked = adm.check_deltas(list(deltas), NOW)
        return state._out_of_order([(c, b"") for c in checked])

    state._apply("r01", 5, (50, 59), _delta(5, 50, 59, [1.0]).to_delta(), b"d5")
    assert offer(_delta(4, 40, 49, [1.0]), _delta(6, 60, 60, [1.0])) == []  # either side
    assert offer(_delta(9, 100, 100, [1.0])) == []  # gaps are fine (steps lost in a crash)
    assert "r01/5 covers steps 50-59, but r01/4 covers 45-50" in offer(_delta(4, 45, 50, [1.0]))[0]
    assert "r01/6 covers steps 55-60" in offer(_delta(6, 55, 60, [1.0]))[0]
    assert offer(_delta(1, 1, 10, [1.0]), _delta(2, 5, 20, [1.0]))  # within one exchange
    assert offer(_delta(7, 70, 79, [1.0]), _delta(8, 75, 75, [1.0]))


def test_a_peers_replica_out_of_step_order_is_applied_and_logged(state, caplog):
    """The peer admitted it (the robot raced two nodes): refusing it here would keep the two
    nodes' maps apart for ever; the node says so at warning."""
    mission = load_mission(SC.mission_document())
    adm = Admission(mission, "n01", ["r01", "r02"])
    state._apply("r01", 5, (50, 59), _delta(5, 50, 59, [1.0]).to_delta(), b"d5")
    overlapping = _delta(6, 55, 60, [1.0])
    replica = Replica(mission=SC.mission, node_id="n02", deltas=[overlapping])
    with caplog.at_level("WARNING", logger="node_server"):
        applied, _, _ = state.take_replica(AdmittedReplica("n02", replica,
                                                        adm.check_deltas([overlapping], NOW)))
    assert [d.seq for d in applied] == [6] and state.steps[("r01", 6)] == (55, 60)
    assert "from node n02: delta r01/6 covers steps 55-60" in caplog.text
