"""The wire is strict (pydantic's strict mode): a wrong type is ``invalid``, never taken at a
guess; and every message kind still reads what our own processes send, both as JSON
(``decode``) and as the JSON object the node's admission parsed first (``model_validate``)."""

from __future__ import annotations

import json

import pydantic_core
import pytest

from protocol.messages import (
    Code,
    Download,
    ExchangeReply,
    ExchangeRequest,
    Fix,
    Message,
    PayloadDetection,
    Replica,
    Sighting,
    StatusReply,
    StatusRequest,
    StepDone,
    SwarmReport,
    SwarmWindow,
    SyncRequest,
    TargetEntry,
    TargetReport,
    Tick,
    WireDelta,
    WireError,
    decode,
    encode,
)

DELTA = WireDelta(robot_id="r1", seq=3, first_step=4, last_step=6, cells=[5, 9], values=[1, 2.5])
SENT: list[Message] = [
    ExchangeRequest(mission="m", robot_id="r1", exchange_id="r1-3",
                    fix=Fix(x_m=1, y_m=2.5, age_s=0), have={"r1": [(1, 2)], "r2": [(1, 1)]},
                    deltas=[DELTA], targets=[TargetReport(target_id="t1", x_m=3, y_m=4, step=5)],
                    t_back=12, timeout_s=2),
    ExchangeReply(node_id="n1", exchange_id="r1-3", outcome="ok", acked=[3],
                  version={"r1": [(1, 3)]}, download=Download(mode="deltas", deltas=[DELTA]),
                  map_version=3, swarm=SwarmWindow(gain=0.5, t_backs=[12], gains=[0.5])),
    ExchangeReply(node_id="n1", outcome="refused", reason="busy", code=Code.SUPERSEDED.value),
    StatusRequest(mission="m", include_map=True),
    StatusReply(node_id="n1", mission="m", map_version=1, version={"r1": [(1, 1)]},
                targets=[TargetEntry(target_id="t1", x_m=1, y_m=2, reported_by=["r1"],
                                     first_step=3)],
                map=Download(mode="full", cells=[1], values=[2])),
    SyncRequest(mission="m", node_id="n1", version={"r1": [(1, 3)]}, sightings=["r1/t1"]),
    Replica(mission="m", node_id="n1", deltas=[DELTA],
            sightings=[Sighting(robot_id="r1", target_id="t1", x_m=1, y_m=2, step=3)],
            reports=[SwarmReport(robot_id="r1", seq=3, t_back=12, gain=0.25)], more=True),
    Tick(step=7),
    StepDone(robot_id="r1", step=7),
    PayloadDetection(target_id="t1", x_m=1, y_m=2, time_unix_s=1.7e9),
]


@pytest.mark.parametrize("message", SENT, ids=lambda m: type(m).__name__)
def test_every_kind_reads_what_our_processes_send(message: Message) -> None:
    raw = encode(message)
    kind = type(message)
    assert decode(raw, kind) == message
    assert kind.model_validate(pydantic_core.from_json(raw)) == message  # admission's path


@pytest.mark.parametrize(("kind", "doc"), [
    (StatusRequest, {"kind": "status", "mission": "m", "include_map": "yes"}),
    (StatusRequest, {"kind": "status", "mission": "m", "include_map": 1}),
    (Tick, {"kind": "tick", "step": "7"}),
    (Tick, {"kind": "tick", "step": 7.0}),
    (SyncRequest, {"kind": "sync", "mission": "m", "node_id": "n1", "version": {"r1": [["1", 2]]}}),
    (WireDelta, {"robot_id": "r1", "seq": 1, "first_step": 1, "last_step": 1, "cells": [1],
                 "values": ["1.0"]}),
])
def test_a_wrong_type_is_invalid(kind: type[Message], doc: dict) -> None:
    with pytest.raises(WireError) as err:
        decode(json.dumps(doc).encode(), kind)
    assert err.value.code == Code.INVALID
