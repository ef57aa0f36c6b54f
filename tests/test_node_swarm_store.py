"""The swarm t_back history in the node's store and on the wire, without processes: a store of
schema 2 is migrated, an older one refused; the new fields stay off the wire when empty, so
peers of the earlier version still read every message that has nothing new to say."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from node_server.admission import Admission, AdmittedReplica
from node_server.state import NodeState
from node_server.store import Store, StoredDelta, StoreError
from pheromone.maps import Delta
from protocol.config import load_mission
from protocol.messages import (
    ExchangeReply,
    ExchangeRequest,
    Fix,
    Replica,
    SwarmReport,
    SwarmWindow,
    SyncRequest,
    WireDelta,
    decode,
    encode,
)
from sim.mission_scenario import Scenario

SCHEMA_2 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE deltas (
    robot_id TEXT NOT NULL, seq INTEGER NOT NULL,
    first_step INTEGER NOT NULL, last_step INTEGER NOT NULL,
    cells BLOB NOT NULL, vals BLOB NOT NULL,
    via_node TEXT NOT NULL, applied_unix_s REAL NOT NULL, digest BLOB NOT NULL,
    PRIMARY KEY (robot_id, seq)) WITHOUT ROWID;
"""


def old_store(path, schema: str) -> None:
    """A store as node-server of schema ``schema`` left it, holding one delta."""
    path.mkdir(parents=True)
    db = sqlite3.connect(path / "deltas.sqlite")
    db.executescript(SCHEMA_2)
    db.execute("INSERT INTO meta VALUES ('mission', 'fp'), ('schema', ?)", (schema,))
    d = StoredDelta("r01", 1, 1, 2, Delta.from_cells(np.array([5, 6])))
    db.execute("INSERT INTO deltas VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
               ("r01", 1, 1, 2, d.delta.cells.astype("<i4").tobytes(),
                d.delta.values.astype("<f8").tobytes(), "n01", 0.0, d.digest))
    db.commit()
    db.close()


def test_a_schema_2_store_is_migrated_and_keeps_reports_once_in_order(tmp_path):
    old_store(tmp_path / "s", "2")
    store = Store(tmp_path / "s", "fp")
    assert [(d.robot_id, d.seq) for d in store.deltas()] == [("r01", 1)]
    assert store.reports() == []
    rep = [SwarmReport(robot_id="r02", seq=1, t_back=50.0, gain=0.5),
           SwarmReport(robot_id="r01", seq=2, t_back=100.0, gain=0.25)]
    store.add([], [], "n01", rep)
    store.add([], [], "n02", [rep[0]])  # the same report again (a replica): kept once
    store.close()
    again = Store(tmp_path / "s", "fp")
    assert again.reports() == rep
    again.close()
    db = sqlite3.connect(tmp_path / "s" / "deltas.sqlite")
    assert db.execute("SELECT value FROM meta WHERE key='schema'").fetchone() == ("3",)
    db.close()


def test_a_store_without_sync_commits_without_waiting_for_the_disk(tmp_path):
    """synchronous=FULL on a vehicle or buoy (a commit survives a power loss), NORMAL with
    ``durable_writes = false`` (a simulated mission: it survives the process's death)."""
    for sync, level in ((True, 2), (False, 1)):
        store = Store(tmp_path / str(sync), "fp", sync=sync)
        assert store._db.execute("PRAGMA synchronous").fetchone() == (level,)
        store.add([], [], "n01", [SwarmReport(robot_id="r01", seq=1, t_back=50.0, gain=0.5)])
        store.close()
        again = Store(tmp_path / str(sync), "fp", sync=sync)
        assert len(again.reports()) == 1
        again.close()


def test_a_schema_1_store_is_refused_in_one_sentence(tmp_path):
    old_store(tmp_path / "s", "1")
    with pytest.raises(StoreError, match=r"a store of schema 1, .*migrates schema 2\); give a "
                                         r"fresh state directory"):
        Store(tmp_path / "s", "fp")


def test_new_fields_are_left_off_the_wire_while_empty():
    fix = Fix(x_m=0, y_m=0, age_s=0)
    plain = json.loads(encode(ExchangeRequest(mission="m", robot_id="r01", exchange_id="x",
                                              fix=fix)))
    assert "t_back" not in plain
    assert "swarm" not in json.loads(encode(ExchangeReply(node_id="n01", outcome="ok")))
    assert "reports" not in json.loads(encode(Replica(mission="m", node_id="n01")))
    reply = ExchangeReply(node_id="n01", outcome="ok",
                          swarm=SwarmWindow(gain=0.5, t_backs=[50.0], gains=[0.5]))
    assert decode(encode(reply), ExchangeReply) == reply


@pytest.mark.parametrize("bad", [{"t_back": 0.0}, {"t_back": -5.0}, {"gain": 1.5},
                                 {"gain": -0.1}])
def test_a_report_out_of_bounds_is_invalid(bad):
    doc = {"robot_id": "r01", "seq": 1, "t_back": 50.0, "gain": 0.5, **bad}
    with pytest.raises(ValueError, match="t_back|gain"):
        SwarmReport.model_validate(doc)


def test_a_replica_brings_the_reports_of_its_new_deltas_only(tmp_path):
    """A peer's report comes with its delta, once; one naming no delta of the replica, or a
    delta already held, adds nothing (each node holds each report once)."""
    sc = Scenario(mission="t-swarm-state", width_cells=10, height_cells=10, nodes=1, robots=2,
                  t_back="swarm")
    mission = load_mission(sc.mission_document())
    adm = Admission(mission, "n01", sc.robot_ids)
    store = Store(tmp_path / "n01", "fp")
    try:
        state = NodeState(mission, "n01", sc.robot_ids, store)
        d1 = WireDelta(robot_id="r01", seq=1, first_step=1, last_step=2, cells=[13, 14],
                       values=[1.0, 1.0])
        mine = SwarmReport(robot_id="r01", seq=1, t_back=2.0, gain=1.0)
        stray = SwarmReport(robot_id="r02", seq=7, t_back=2.0, gain=1.0)
        replica = Replica(mission=sc.mission, node_id="n02", deltas=[d1], reports=[stray, mine])
        _, _, new = state.take_replica(AdmittedReplica("n02", replica,
                                                       adm.check_deltas([d1], 1.8e9)))
        assert new == [mine] and state.reports == [mine]
        _, _, new = state.take_replica(AdmittedReplica("n02", replica,
                                                       adm.check_deltas([d1], 1.8e9)))
        assert new == [] and store.reports() == [mine]
        assert state.sync_answer(SyncRequest(mission=sc.mission, node_id="n02", version={})
                                 ).reports == [mine]
    finally:
        store.close()
