"""TRN position source: estimates on Zenoh, with their age and accuracy, through the adapter."""

from __future__ import annotations

import json
import logging
import time

import pytest
import zenoh
from helpers_mavlink import adapter_config, adapters, vehicles, wait_until

from adapters.base import AdapterError
from adapters.trn import TrnSource
from protocol.keys import robot_trn

__all__ = ["adapters", "vehicles"]  # fixtures


@pytest.fixture
def session():
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([]))
    with zenoh.open(conf) as s:
        yield s


def publish(session, key: str, **fields) -> None:
    session.put(key, json.dumps(fields), congestion_control=zenoh.CongestionControl.BLOCK)


def test_trn_fix_carries_its_age_and_accuracy(session, caplog):
    key = robot_trn("lake", "usv1")
    assert key == "pheronet/lake/robot/usv1/trn"
    source = TrnSource(session, key)
    try:
        assert source.latest() is None
        publish(session, key, x_m=12.5, y_m=-40.0, depth_m=8.0, accuracy_m=3.0,
                time_unix_s=time.time() - 2.0)
        fix = wait_until(source.latest, 2.0, "the TRN fix")
        assert (fix.x_m, fix.y_m, fix.depth_m, fix.accuracy_m, fix.source) == \
            (12.5, -40.0, 8.0, 3.0, "trn")
        assert time.monotonic() - fix.time_s == pytest.approx(2.0, abs=0.2)
        publish(session, key, x_m=0.0, y_m=0.0, accuracy_m=1.0, time_unix_s=time.time() - 10)
        publish(session, key, x_m=1.0, y_m=2.0, accuracy_m=-1.0, time_unix_s=time.time())
        session.put(key, b"not json")
        wait_until(lambda: "ignoring TRN estimate #1" in caplog.text, 2.0, "a rejection log")
        assert "accuracy_m: Input should be greater than 0" in caplog.text
        assert source.latest().x_m == 12.5  # an older estimate does not replace a newer one
    finally:
        source.close()
        source.close()


def test_adapter_positions_from_trn(session, vehicles, adapters, caplog):
    caplog.set_level(logging.INFO)
    vehicle = vehicles()
    adapter = adapters(adapter_config(f"udpout:127.0.0.1:{vehicle.port}", position_source="trn",
                                      max_fix_age_s=1.0), robot_id="usv1", zenoh_session=session)
    adapter.start()
    assert adapter.position() is None  # no estimate yet: the GPS is not used
    key = robot_trn("lake", "usv1")
    publish(session, key, x_m=5.0, y_m=6.0, accuracy_m=4.0, time_unix_s=time.time())
    fix = wait_until(adapter.position, 2.0, "a TRN fix through the adapter")
    assert (fix.source, fix.x_m, fix.y_m) == ("trn", 5.0, 6.0)
    assert "position from trn" in caplog.text
    wait_until(lambda: adapter.position() and "trn fix is" in caplog.text, 3.0,
               "the stale-fix warning once estimates stop")
    assert "no deposits or exchanges until a fresh one" in caplog.text


def test_trn_needs_the_agents_zenoh_session(adapters):
    with pytest.raises(AdapterError, match="position_source 'trn' needs the agent's Zenoh session and"):
        adapters(adapter_config("udpout:127.0.0.1:9", position_source="trn"))
